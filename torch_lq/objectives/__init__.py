"""TorchRL loss modules: exact RPG (paper §3) and IPO policy iteration (Guo, Li & Xu)."""
from torch_lq.objectives.ipo import IPOLoss
from torch_lq.objectives.rpg import ModelBasedLoss, RPGLoss

__all__ = ["ModelBasedLoss", "RPGLoss", "IPOLoss"]
