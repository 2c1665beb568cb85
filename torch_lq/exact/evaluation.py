"""Exact evaluation of a policy (K, Σ): P_K, M_K, S_{K,Σ}, the cost f and its gradients (docs/theory.md §3).

Every closed form is differentiable by autograd and batched over the leading dimensions of K
and Σ.  Where a finite answer is required for a gain that is not admissible,
:class:`~torch_lq.errors.UnstableGainError` is raised; :func:`cost` returns +inf instead.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torch_lq.exact.operator import as_covariance, as_gain, require_admissible, scaled_factors
from torch_lq.linalg import is_stable_stack, solve_stein, trace
from torch_lq.system import LQSystem

__all__ = ["value_matrix", "control_curvature", "noise_injection", "state_covariance", "entropy_cost", "q_value",
           "cost", "gradient_K", "gradient_Sigma", "natural_gradients", "PolicyEvaluation", "evaluate_policy"]


def _value(system: LQSystem, K: torch.Tensor, F: torch.Tensor, tol: float = 1e-14,
           max_iter: int = 10_000) -> torch.Tensor:
    return solve_stein(F.mT, system.Q + K.mT @ system.R @ K, tol=tol, max_iter=max_iter)


def value_matrix(system: LQSystem, K: torch.Tensor, *, tol: float = 1e-14, max_iter: int = 10_000) -> torch.Tensor:
    """P_K solving P = Q + KᵀRK + γ𝓛_K*(P) (the generalised Lyapunov equation, docs/theory.md §3).

    Raises:
        UnstableGainError: K is not admissible.
    """
    K = as_gain(system, K)
    F = scaled_factors(system, K)
    require_admissible(F)
    return _value(system, K, F, tol, max_iter)


def control_curvature(system: LQSystem, P: torch.Tensor) -> torch.Tensor:
    """M = R + γBᵀPB + γΣ_j D_jᵀ P D_j (n×n, ≻ 0): the Hessian of the cost in u."""
    B, D, g = system.B, system.D, system.gamma
    M = system.R + g * (B.mT @ P @ B)
    return M + g * (D.mT @ P.unsqueeze(-3) @ D).sum(-3) if D.shape[0] else M


def noise_injection(system: LQSystem, Sigma: torch.Tensor) -> torch.Tensor:
    """c_Σ = BΣBᵀ + Σ_j D_j Σ D_jᵀ + W: the state covariance the policy's noise adds per step."""
    B, D = system.B, system.D
    c = B @ Sigma @ B.mT + (D @ Sigma.unsqueeze(-3) @ D.mT).sum(-3)
    return c + system.W if system.W is not None else c


def _covariance_solve(system: LQSystem, Sigma: torch.Tensor, F: torch.Tensor, tol: float = 1e-14,
                      max_iter: int = 10_000) -> torch.Tensor:
    g = system.gamma
    Y = system.X0 + g / (1 - g) * noise_injection(system, Sigma)
    return solve_stein(F, Y, tol=tol, max_iter=max_iter)


def state_covariance(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor, *, tol: float = 1e-14,
                     max_iter: int = 10_000) -> torch.Tensor:
    """S_{K,Σ} = Σ_t γ^t E[x_t x_tᵀ], solving S = X0 + γ𝓛_K(S) + γ/(1−γ) c_Σ.

    Raises:
        UnstableGainError: K is not admissible.
    """
    K, Sigma = as_gain(system, K), as_covariance(system, Sigma)
    F = scaled_factors(system, K)
    require_admissible(F)
    return _covariance_solve(system, Sigma, F, tol, max_iter)


def entropy_cost(system: LQSystem, Sigma: torch.Tensor) -> torch.Tensor:
    """−τ·H(N(0, Σ)) = −(τ/2)(n + log det(2πΣ)) = E[τ log π(u|x)] (zero when τ = 0)."""
    n = system.action_dim
    if system.tau == 0:
        return torch.zeros(Sigma.shape[:-2], dtype=Sigma.dtype, device=Sigma.device)
    return -0.5 * system.tau * (n + n * math.log(2 * math.pi) + torch.logdet(Sigma))


def _q(system: LQSystem, Sigma: torch.Tensor, P: torch.Tensor, M: torch.Tensor | None = None) -> torch.Tensor:
    M = control_curvature(system, P) if M is None else M
    total = trace(Sigma @ M) + entropy_cost(system, Sigma)
    if system.W is not None:
        total = total + system.gamma * trace(P @ system.W)
    return total / (1 - system.gamma)


def q_value(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor, P: torch.Tensor | None = None) -> torch.Tensor:
    """q_{K,Σ} = (tr(Σ M_K) − (τ/2)(n + log det 2πΣ) + γ tr(P_K W)) / (1 − γ); pass P = P_K if known."""
    Sigma = as_covariance(system, Sigma)
    P = value_matrix(system, K) if P is None else P
    return _q(system, Sigma, P)


def cost(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor) -> torch.Tensor:
    """f(K, Σ) = tr(P_K X0) + q_{K,Σ}; +inf where K is not admissible (never NaN).

    Examples:
        >>> sys = LQSystem.paper()
        >>> round(float(cost(sys, torch.zeros(3, 1), 0.05 * torch.eye(3))), 6)
        1.017653
        >>> float(cost(sys, 10 * torch.ones(3, 1), 0.05 * torch.eye(3)))
        inf
    """
    K, Sigma = as_gain(system, K), as_covariance(system, Sigma)
    F = scaled_factors(system, K)
    ok = is_stable_stack(F)
    if ok.all():
        P = _value(system, K, F)
        return trace(P @ system.X0) + _q(system, Sigma, P)
    batch = torch.broadcast_shapes(K.shape[:-2], Sigma.shape[:-2])
    out = torch.full(batch, math.inf, dtype=system.dtype, device=system.device)
    if ok.any():
        ok_b = ok.expand(batch)
        K_b, S_b = K.expand(*batch, *K.shape[-2:])[ok_b], Sigma.expand(*batch, *Sigma.shape[-2:])[ok_b]
        P = _value(system, K_b, scaled_factors(system, K_b))
        out[ok_b] = trace(P @ system.X0) + _q(system, S_b, P)
    return out


def _advantage_gain(system: LQSystem, K: torch.Tensor, P: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """E_K = M_K K − γBᵀP_K A (n×m)."""
    return M @ K - system.gamma * system.B.mT @ P @ system.A


def gradient_K(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor) -> torch.Tensor:
    """∇_K f = 2 E_K S_{K,Σ}, E_K = M_K K − γBᵀP_K A (paper lemma 2.3; its E_K holds the 2).

    Raises:
        UnstableGainError: K is not admissible.
    """
    K, Sigma = as_gain(system, K), as_covariance(system, Sigma)
    F = scaled_factors(system, K)
    require_admissible(F)
    P = _value(system, K, F)
    E = _advantage_gain(system, K, P, control_curvature(system, P))
    return 2 * E @ _covariance_solve(system, Sigma, F)


def _sigma_gradient(system: LQSystem, Sigma: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    grad = M - 0.5 * system.tau * torch.linalg.inv(Sigma) if system.tau > 0 else M
    return grad / (1 - system.gamma)


def gradient_Sigma(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor) -> torch.Tensor:
    """∇_Σ f = (M_K − (τ/2) Σ⁻¹) / (1 − γ) (symmetric).

    Raises:
        UnstableGainError: K is not admissible.
    """
    Sigma = as_covariance(system, Sigma)
    return _sigma_gradient(system, Sigma, control_curvature(system, value_matrix(system, K)))


def natural_gradients(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The RPG directions of paper eqs. (4)–(5): (∇_K f · S⁻¹, Σ ∇_Σ f Σ) = (2E_K, Σ∇_Σ fΣ).

    Raises:
        UnstableGainError: K is not admissible.
    """
    K, Sigma = as_gain(system, K), as_covariance(system, Sigma)
    P = value_matrix(system, K)
    M = control_curvature(system, P)
    return 2 * _advantage_gain(system, K, P, M), Sigma @ _sigma_gradient(system, Sigma, M) @ Sigma


@dataclass(frozen=True)
class PolicyEvaluation:
    """Every closed form of docs/theory.md §3 at one policy (K, Σ), from one solve of each equation.

    ``P`` = P_K, ``M`` = M_K, ``S`` = S_{K,Σ}, ``E`` = E_K = M_K K − γBᵀP_K A, ``cost`` = f(K, Σ),
    ``grad_K`` = 2E_K S (∇_K f) and ``grad_Sigma`` = (M_K − (τ/2)Σ⁻¹)/(1 − γ) (∇_Σ f, symmetrised).
    """

    P: torch.Tensor
    M: torch.Tensor
    S: torch.Tensor
    E: torch.Tensor
    cost: torch.Tensor
    grad_K: torch.Tensor
    grad_Sigma: torch.Tensor


def evaluate_policy(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor) -> PolicyEvaluation:
    """All of :class:`PolicyEvaluation` with one admissibility check, one Lyapunov solve for P_K
    and one for S_{K,Σ} (calling :func:`cost`, :func:`gradient_K` and :func:`gradient_Sigma`
    separately solves for P_K three times).  Batched over the leading dimensions of K and Σ.

    Raises:
        UnstableGainError: K is not admissible.
    """
    K, Sigma = as_gain(system, K), as_covariance(system, Sigma)
    F = scaled_factors(system, K)
    require_admissible(F)
    P = _value(system, K, F)
    M = control_curvature(system, P)
    S = _covariance_solve(system, Sigma, F)
    E = _advantage_gain(system, K, P, M)
    grad_Sigma = _sigma_gradient(system, Sigma, M)
    return PolicyEvaluation(P=P, M=M, S=S, E=E, cost=trace(P @ system.X0) + _q(system, Sigma, P, M),
                            grad_K=2 * E @ S, grad_Sigma=(grad_Sigma + grad_Sigma.mT) / 2)
