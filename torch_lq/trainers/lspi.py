"""Soft least-squares policy iteration (soft LSPI): LSTD-Q evaluation and the soft improvement
K' = H_uu⁻¹H_ux, Σ' = (τ/2)H_uu⁻¹, on transitions from LQEnv rollouts (docs/baselines.md §4–§7).

As in Lagoudakis & Parr's LSPI, the transitions are collected once, within the budget, by the
behaviour policy N(−K0 x, ``exploration``·Σ0) (see :mod:`torch_lq.trainers.ce` for the choice),
and policy iteration runs on that fixed data set: LSTD-Q takes the expectation over the next
action in closed form, so it evaluates any policy from off-policy data, and its sums do not depend
on the evaluated policy (:class:`~torch_lq.objectives.lstdq.LSTDQ`).  The learner sees only the
rollouts and the problem's constants γ, τ; the trainer builds the environment and scores exactly.
"""
from __future__ import annotations

import math
import time

import torch
from tensordict import TensorDictBase

from torch_lq import _validation as V, exact
from torch_lq.objectives.lstdq import LSTDQ, soft_improvement
from torch_lq.system import LQSystem
from torch_lq.trainers.ce import CE_DEFAULTS, behaviour_policy, check_ce, make_sampler
from torch_lq.trainers.common import TrainResult, initial_policy, progress_row

__all__ = ["soft_lspi", "train_lspi", "check_lspi", "LSPI_DEFAULTS"]

LSPI_DEFAULTS = dict(CE_DEFAULTS, max_iterations=30, tol=1e-12)
#: The default budget of ``train_lspi`` (the issue's target: ≤ 1e-5 on the paper's system, ≤ 1e-3 on a 3×2 one).
DEFAULT_BUDGET = 1_000_000


def soft_lspi(rollouts: TensorDictBase, K0: torch.Tensor, Sigma0: torch.Tensor, *, gamma: float, tau: float,
              max_iterations: int = LSPI_DEFAULTS["max_iterations"], tol: float = LSPI_DEFAULTS["tol"]
              ) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Policy iteration with LSTD-Q on a fixed set of transitions, from (K0, Σ0).

    Stops when the relative change ‖(K, Σ)_{k+1} − (K, Σ)_k‖_F / ‖(K, Σ)_{k+1}‖_F is ≤ ``tol``
    or has stopped decreasing below 1e-8 (rounding level), or after ``max_iterations``.

    Returns:
        The iterates [(K1, Σ1), ...] (the initial policy not included).

    Raises:
        torch_lq.errors.IdentificationError: a singular LSTD-Q matrix or an estimated H_uu that is not
            positive definite.
    """
    m, n = rollouts["observation"].shape[-1], rollouts["action"].shape[-1]
    critic = LSTDQ(m, n, gamma=gamma, tau=tau)
    stats = critic.statistics(rollouts)
    K, Sigma = K0.detach().double(), Sigma0.detach().double()
    iterates, previous = [], math.inf
    for _ in range(max_iterations):
        H, _ = critic.quadratic(critic.solve(stats, K, Sigma))
        K_new, Sigma_new = soft_improvement(H, m, tau)
        change = float(torch.sqrt(((K_new - K) ** 2).sum() + ((Sigma_new - Sigma) ** 2).sum())
                       / torch.sqrt((K_new ** 2).sum() + (Sigma_new ** 2).sum()))
        K, Sigma = K_new, Sigma_new
        iterates.append((K, Sigma))
        if change <= tol or (change <= 1e-8 and change >= previous):
            break
        previous = change
    return iterates


def check_lspi(system: LQSystem, *, budget: int = DEFAULT_BUDGET, seed: int = 0, K0=None, Sigma0=None,
               horizon: int = LSPI_DEFAULTS["horizon"], exploration: float = LSPI_DEFAULTS["exploration"],
               max_iterations: int = LSPI_DEFAULTS["max_iterations"], tol: float = LSPI_DEFAULTS["tol"]) -> None:
    """Every argument check of :func:`train_lspi` (ValueError/TypeError naming the argument), no work."""
    check_ce(system, budget=budget, seed=seed, horizon=horizon, exploration=exploration)
    if not system.tau > 0:
        raise V.InvalidValueError(f"soft LSPI needs tau > 0 (its covariance update Σ = (τ/2)H_uu⁻¹), "
                                  f"got tau={system.tau}")
    V.check_int("max_iterations", max_iterations)
    V.check_number("tol", tol, low=0.0)


def train_lspi(system: LQSystem, *, budget: int = DEFAULT_BUDGET, seed: int = 0, K0=None, Sigma0=None,
               progress: bool = False, horizon: int = LSPI_DEFAULTS["horizon"],
               exploration: float = LSPI_DEFAULTS["exploration"],
               max_iterations: int = LSPI_DEFAULTS["max_iterations"], tol: float = LSPI_DEFAULTS["tol"],
               optimum: exact.RiccatiSolution | None = None) -> TrainResult:
    """Soft LSPI within a budget of environment steps.

    Args:
        system: the LQ system (the trainer builds the environment and scores; needs τ > 0).
        budget: hard cap on environment steps, spent in one collection round
            (⌊budget/horizon⌋ trajectories of ``horizon`` steps, less one call's rounding).
        seed: seed of the environment's generator.
        K0, Sigma0: the initial policy (admissible; default K = 0, Σ = 0.5·I).
        progress: print one line per iteration.
        horizon, exploration: as in :func:`torch_lq.trainers.ce.train_ce`.
        max_iterations, tol: see :func:`soft_lspi`.
        optimum: the Riccati optimum for the rows (default ``exact.solve_riccati(system)``).

    Returns:
        A :class:`~torch_lq.trainers.common.TrainResult`, one row per policy-iteration step (row 0 the
        initial policy); every row after row 0 has ``env_steps`` = the transitions collected.

    Raises:
        ValueError: tau = 0, or a bad option.
        torch_lq.errors.UnstableGainError: K0 is not admissible.
        torch_lq.errors.IdentificationError: see :func:`soft_lspi`.

    Examples:
        >>> from torch_lq import LQSystem
        >>> result = train_lspi(LQSystem.paper(), budget=100_000)
        >>> result.relative_error < 1e-4, result.env_steps <= 100_000
        (True, True)
    """
    start = time.perf_counter()
    check_lspi(system, budget=budget, seed=seed, horizon=horizon, exploration=exploration,
               max_iterations=max_iterations, tol=tol)
    policy = initial_policy(system, K0, Sigma0)
    behaviour = behaviour_policy(policy, exploration)
    optimum = exact.solve_riccati(system) if optimum is None else optimum
    history = [progress_row(system, optimum, policy.K.detach(), policy.Sigma.detach(), iteration=0)]
    sampler, calls, steps = make_sampler(system, budget, horizon, seed)
    rollouts = sampler.collect(behaviour, steps, calls)
    iterates = soft_lspi(rollouts, policy.K, policy.Sigma, gamma=system.gamma, tau=system.tau,
                         max_iterations=max_iterations, tol=tol)
    for k, (K, Sigma) in enumerate(iterates, start=1):
        history.append(progress_row(system, optimum, K, Sigma, iteration=k, env_steps=sampler.used))
        if progress:
            print(f"lspi: iteration {k} env_steps={sampler.used} rel_error={history[-1]['rel_error']:.3e}")
    K, Sigma = iterates[-1]
    return TrainResult(K=K, Sigma=Sigma, history=history, env_steps=sampler.used,
                       wall_s=time.perf_counter() - start, optimum=optimum)
