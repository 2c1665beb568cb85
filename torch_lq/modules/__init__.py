"""Policy modules: the Gaussian linear policy N(−Kx, Σ) and its Cholesky parameterisation of Σ."""
from torch_lq.modules.policy import GaussianLinearPolicy

__all__ = ["GaussianLinearPolicy"]
