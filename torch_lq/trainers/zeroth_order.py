"""Model-free training of a deterministic policy u = −Kx: SB-RPG's K-step with K perturbations only
(docs/theory.md §8, §11), the setting of Fazel et al. (2018) and Malik et al. (2019).

One iteration: the two-point estimate Ĝ of ∇_K f_T and Ŝ of S^{(T)} from the same rollouts
(:func:`~torch_lq.objectives.zeroth_order.two_point_gradient`), then the natural step of SB-RPG
(paper eq. (4) with Σ = 0)

    K ← K − η ½ Ĝ Ŝ⁻¹   (= K − η Ê_K, E_K = M_K K − γBᵀP_K A),

a descent step for η < 1/‖M_K‖ (docs/theory.md §6.1); η = 1/M_K would be policy iteration.  A batch
whose rollouts overflowed reverts the last step and halves η (nothing here uses the model; the
exact cost in the history rows is for reporting).
"""
from __future__ import annotations

import math
import time

import torch

from torch_lq import exact
from torch_lq.collectors.deterministic import DeterministicRollouts
from torch_lq.errors import DivergedRolloutError
from torch_lq.objectives.zeroth_order import INITIAL_STATES, block_size, two_point_gradient
from torch_lq.system import LQSystem
from torch_lq.trainers.common import TrainResult, check_seed, progress_row

__all__ = ["train_zeroth_order"]


def _positive(name: str, value, *, integer: bool = False):
    kind = int if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kind) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a {'positive integer' if integer else 'finite number > 0'}, got {value!r}")
    return value


def train_zeroth_order(system: LQSystem, *, budget: int, horizon: int, samples: int | None = None,
                       radius: float = 1e-3, lr: float = 0.1, K0=None, initial_state: str = "quadrature",
                       dtype: torch.dtype = torch.float64, seed: int = 0,
                       optimum: exact.RiccatiSolution | None = None) -> TrainResult:
    """Train u = −Kx from rollouts until ``budget`` environment steps allow no further iteration.

    Args:
        system: the LQ system; τ must be 0 (a deterministic policy has no entropy).
        budget: hard cap on environment steps (every transition of every rollout).
        horizon: rollout length T (f_T is what the rollouts estimate; take T where the truncation
            error γ^T‖X_T‖ of the stabilised system is negligible).
        samples: rollouts per iteration (default 32 blocks, :func:`~torch_lq.objectives.zeroth_order.block_size`).
        radius: r of the perturbations K ± rU.
        lr: η of the natural step.
        K0: initial gain (default 0); it must be stabilising for the rollouts to stay finite.
        initial_state: ``"quadrature"`` or ``"gaussian"`` (see :mod:`torch_lq.objectives.zeroth_order`).
        dtype: the simulation's dtype.
        seed: seeds every draw.
        optimum: the Riccati optimum for the history rows (default ``exact.solve_riccati(system)``).

    Returns:
        A :class:`~torch_lq.trainers.common.TrainResult` with Σ = 0, one row per iteration (row 0: K0).

    Raises:
        ValueError: τ > 0, or a bad argument.
    """
    if not isinstance(system, LQSystem):
        raise TypeError(f"system must be an LQSystem, got {type(system).__name__}")
    if system.tau != 0:
        raise ValueError(f"a deterministic policy (Sigma = 0) needs tau = 0, got tau = {system.tau}: "
                         "with tau > 0 the entropy term −tau·log det Sigma is +inf at Sigma = 0")
    check_seed(seed)
    if initial_state not in INITIAL_STATES:
        raise ValueError(f"initial_state must be one of {INITIAL_STATES}, got {initial_state!r}")
    n, m = system.action_dim, system.state_dim
    group = block_size(m, n, initial_state)
    samples = 32 * group if samples is None else _positive("samples", samples, integer=True)
    horizon = _positive("horizon", horizon, integer=True)
    lr, radius = float(_positive("lr", lr)), float(_positive("radius", radius))
    used = (samples // group) * group * horizon
    if _positive("budget", budget, integer=True) < used:
        raise ValueError(f"budget={budget} is below one iteration ({used} environment steps: "
                         f"{(samples // group) * group} rollouts of {horizon} steps)")
    start = time.perf_counter()
    K = torch.zeros(n, m, dtype=system.dtype) if K0 is None else torch.as_tensor(K0, dtype=system.dtype).clone()
    zero = torch.zeros(n, n, dtype=system.dtype)
    optimum = exact.solve_riccati(system) if optimum is None else optimum
    rollouts = DeterministicRollouts(system, dtype=dtype)
    generator = torch.Generator().manual_seed(seed)
    history = [progress_row(system, optimum, K, zero, iteration=0, lr_K=lr)]
    env_steps, previous, stopped = 0, None, None
    while env_steps + used <= budget:
        env_steps += used
        try:
            est = two_point_gradient(rollouts, K, samples=samples, horizon=horizon, radius=radius,
                                     generator=generator, initial_state=initial_state)
        except DivergedRolloutError:
            if previous is None:
                stopped = f"iteration {len(history)}: the rollouts of the initial gain overflowed"
                break
            K, previous, lr = previous, None, lr / 2
        else:
            previous = K
            K = K - lr * 0.5 * torch.linalg.solve(est.state_moment, est.grad.mT).mT
        history.append(progress_row(system, optimum, K, zero, iteration=len(history), env_steps=env_steps, lr_K=lr))
    return TrainResult(K=K, Sigma=zero, history=history, env_steps=env_steps, wall_s=time.perf_counter() - start,
                       optimum=optimum, admissible=bool(exact.is_admissible(system, K)), stopped=stopped)
