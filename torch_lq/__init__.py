"""torch_lq: entropy-regularised LQ control with multiplicative noise, as TorchRL objects."""
from torch_lq.system import LQSystem

__version__ = "0.1.0"
__all__ = ["LQSystem", "__version__"]
