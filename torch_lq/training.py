"""What a training run returns, shared by RPG, IPO and SB-RPG (one row per iteration)."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from torch_lq import exact
from torch_lq.system import LQSystem

__all__ = ["TrainResult", "progress_row", "log_metrics", "HISTORY_COLUMNS"]

#: The columns of every history row (and of the CSV files written from it).
HISTORY_COLUMNS = ("iteration", "env_steps", "cost", "abs_error", "rel_error", "K_error", "Sigma_error",
                   "lr_K", "lr_Sigma")


@dataclass
class TrainResult:
    """Final policy and per-iteration history of a training run.

    ``history[i]`` has the keys of :data:`HISTORY_COLUMNS`; row 0 is the initial policy.
    ``env_steps`` counts environment transitions (zero for the model-based methods).
    """

    K: torch.Tensor
    Sigma: torch.Tensor
    history: list[dict] = field(default_factory=list)
    env_steps: int = 0
    wall_s: float = 0.0
    optimum: exact.RiccatiSolution | None = None

    @property
    def cost(self) -> float:
        return self.history[-1]["cost"]

    @property
    def relative_error(self) -> float:
        return self.history[-1]["rel_error"]


def progress_row(system: LQSystem, optimum: exact.RiccatiSolution, K: torch.Tensor, Sigma: torch.Tensor, *,
                 iteration: int, env_steps: int = 0, lr_K: float = float("nan"),
                 lr_Sigma: float = float("nan")) -> dict:
    """One history row: exact cost f(K, Σ), |f − f*|, |f − f*| / |f*|, ‖K − K*‖²_F, ‖Σ − Σ*‖²_F."""
    with torch.no_grad():
        f = float(exact.cost(system, K, Sigma))
        gap = abs(f - optimum.cost)
        return dict(iteration=iteration, env_steps=env_steps, cost=f, abs_error=gap,
                    rel_error=gap / abs(optimum.cost) if optimum.cost != 0 else float("inf"),
                    K_error=float(((K - optimum.K) ** 2).sum()), Sigma_error=float(((Sigma - optimum.Sigma) ** 2).sum()),
                    lr_K=float(lr_K), lr_Sigma=float(lr_Sigma))


def log_metrics(logger, metrics: dict, step: int) -> None:
    """Send every metric but ``iteration`` to a ``torchrl.record.loggers`` logger (None: do nothing)."""
    if logger is None:
        return
    for key, value in metrics.items():
        if key != "iteration":
            logger.log_scalar(key, float(value), step=step)
