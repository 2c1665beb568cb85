"""Truncated (l-step) cost and state covariance by the moment recursion (docs/theory.md §4).

What SB-RPG's rollouts of length l estimate; finite for any K (no admissibility needed).
"""
from __future__ import annotations

import torch

from torch_lq.exact.evaluation import entropy_cost, noise_injection
from torch_lq.exact.operator import as_covariance, as_gain, factors
from torch_lq.linalg import apply_factors, trace
from torch_lq.system import LQSystem

__all__ = ["truncated_cost", "truncated_state_covariance"]


def _moments(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor, horizon: int):
    """Yield (t, E[x_t x_tᵀ]) for t < horizon via E[x_{t+1}x_{t+1}ᵀ] = 𝓛_K(E[x_t x_tᵀ]) + c_Σ."""
    F = factors(system, K)
    c = noise_injection(system, Sigma)
    X = system.X0.expand(*torch.broadcast_shapes(K.shape[:-2], Sigma.shape[:-2]), *system.X0.shape)
    for t in range(horizon):
        yield t, X
        if t + 1 < horizon:
            X = apply_factors(F, X) + c


def _check_horizon(horizon: int) -> int:
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    return horizon


def truncated_cost(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor, horizon: int) -> torch.Tensor:
    """f^{(l)}(K, Σ) = E Σ_{t<l} γ^t (x_tᵀQx_t + u_tᵀRu_t + τ log π(u_t|x_t)), l = ``horizon``.

    Computed by the moment recursion; finite for any K (no admissibility needed).
    """
    K, Sigma, horizon = as_gain(system, K), as_covariance(system, Sigma), _check_horizon(horizon)
    Q_K = system.Q + K.mT @ system.R @ K
    stage = trace(Sigma @ system.R) + entropy_cost(system, Sigma)
    total = 0.0
    for t, X in _moments(system, K, Sigma, horizon):
        total = total + system.gamma ** t * (trace(Q_K @ X) + stage)
    return total


def truncated_state_covariance(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor, horizon: int) -> torch.Tensor:
    """S^{(l)} = Σ_{t<l} γ^t E[x_t x_tᵀ] (what SB-RPG's Ŝ estimates)."""
    K, Sigma, horizon = as_gain(system, K), as_covariance(system, Sigma), _check_horizon(horizon)
    total = 0.0
    for t, X in _moments(system, K, Sigma, horizon):
        total = total + system.gamma ** t * X
    return total
