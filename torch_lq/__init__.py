"""torch_lq: entropy-regularised LQ control with multiplicative noise, as TorchRL objects."""
from torch_lq.system import LQSystem
from torch_lq.policy import GaussianLinearPolicy
from torch_lq.env import LQEnv
from torch_lq.returns import discounted_cost, monte_carlo_cost
from torch_lq.evaluation import ExactEvaluator, linear_gaussian_parameters
from torch_lq.objectives import IPOLoss, RPGLoss
from torch_lq.optim import NonPositiveDefiniteError, PolicyOptimizer
from torch_lq.step_sizes import theoretical_step_sizes

__version__ = "0.1.0"
__all__ = ["LQSystem", "GaussianLinearPolicy", "LQEnv", "discounted_cost", "monte_carlo_cost",
           "ExactEvaluator", "linear_gaussian_parameters",
           "RPGLoss", "IPOLoss", "PolicyOptimizer", "NonPositiveDefiniteError", "theoretical_step_sizes",
           "__version__"]
