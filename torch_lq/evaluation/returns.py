"""Discounted, entropy-regularised costs of rollouts (docs/theory.md §1, §8: the f̂ of SB-RPG).

    Ĉ = Σ_{t<l} γ^t ( x_tᵀQx_t + u_tᵀRu_t + τ log π(u_t|x_t) ) = Σ_{t<l} γ^t ( −r_t + τ log π(u_t|x_t) )

with r_t the environment's reward (which never holds the entropy term).
"""
from __future__ import annotations

import math
import warnings

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torch_lq.envs import LQEnv
from torch_lq.modules import GaussianLinearPolicy
from torch_lq.system import LQSystem

__all__ = ["discounted_cost", "monte_carlo_cost"]


def discounted_cost(rollout: TensorDictBase, gamma: float, tau: float, *,
                    log_prob_key="action_log_prob") -> torch.Tensor:
    """Per-trajectory Σ_t γ^t (−reward_t + τ·log π(u_t|x_t)) over the last (time) dim of ``rollout``.

    Args:
        rollout: a TensorDict [*bs, T] as returned by ``env.rollout`` or a collector, holding
            ``("next", "reward")`` [*bs, T, 1] and, when ``tau > 0``, ``log_prob_key`` [*bs, T].
        gamma: discount factor; t counts from 0 at the rollout's first step.
        tau: entropy temperature (0 ignores the log-probabilities).
        log_prob_key: key of log π(u_t|x_t).

    Returns:
        A tensor [*bs]; +inf for a trajectory whose reward is −inf (a diverged one, see LQEnv).
    """
    if rollout.ndim < 1:
        raise ValueError("rollout must have a time dimension (its last batch dim), got batch_size=()")
    reward = rollout.get(("next", "reward"), None)
    if reward is None:
        raise KeyError("the key ('next', 'reward') was not found in the rollout; pass the output of env.rollout")
    stage = -reward.squeeze(-1)
    if tau:
        log_prob = rollout.get(log_prob_key, None)
        if log_prob is None:
            raise KeyError(f"the key {log_prob_key!r} was not found in the rollout; with tau > 0 the policy's "
                           f"log-probabilities of shape {tuple(stage.shape)} are needed")
        stage = stage + tau * log_prob
    T = stage.shape[-1]
    discount = gamma ** torch.arange(T, dtype=stage.dtype, device=stage.device)
    return (stage * discount).sum(-1)


def monte_carlo_cost(system: LQSystem, K, Sigma, *, rollouts: int, steps: int, seed: int,
                     device=None) -> tuple[float, float]:
    """Mean and standard error of the discounted ``steps``-step cost (τ·log π included) of π_{K,Σ}.

    Runs ``rollouts`` trajectories through :class:`LQEnv` (seeded with ``seed``) and
    :class:`GaussianLinearPolicy` in one ``env.rollout(steps, ..., break_when_any_done=False)``;
    the estimate targets ``exact.truncated_cost(system, K, Sigma, steps)``.  Memory grows as
    rollouts × steps × (2m + 4n + 2) numbers.

    Returns:
        (mean, stderr) as floats; (inf, inf) with a RuntimeWarning if any trajectory diverged.
    """
    for name, value, low in (("rollouts", rollouts, 2), ("steps", steps, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an integer ≥ {low}, got {value!r}")
    env = LQEnv(system, batch_size=(rollouts,), seed=seed, device=device)
    policy = GaussianLinearPolicy(K=K, Sigma=Sigma, dtype=env.dtype, device=env.device)
    if policy.K.ndim != 2:
        raise ValueError(f"K must be a single gain of shape (n, m), got {tuple(policy.K.shape)}")
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        rollout = env.rollout(steps, policy, break_when_any_done=False)
    costs = discounted_cost(rollout, system.gamma, system.tau, log_prob_key=policy.log_prob_key)
    diverged = int((~torch.isfinite(costs)).sum())
    if diverged:
        warnings.warn(f"{diverged} of {rollouts} trajectories diverged (state beyond "
                      f"{env.divergence_threshold:.3g}); the cost is infinite", RuntimeWarning, stacklevel=2)
        return math.inf, math.inf
    return float(costs.mean()), float(costs.std() / math.sqrt(rollouts))
