"""torch_lq: entropy-regularised LQ control with multiplicative noise, as TorchRL objects."""
from torch_lq.system import LQSystem
from torch_lq.policy import GaussianLinearPolicy

__version__ = "0.1.0"
__all__ = ["LQSystem", "GaussianLinearPolicy", "__version__"]
