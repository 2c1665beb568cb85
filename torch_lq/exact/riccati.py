"""The generalised Riccati equation and its solvers: the optimum (K*, Σ*, f*) (docs/theory.md §5)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torch_lq.errors import ConvergenceError, UnstableGainError
from torch_lq.exact.evaluation import _q, _value, control_curvature
from torch_lq.exact.operator import as_gain, require_admissible, scaled_factors
from torch_lq import linalg
from torch_lq.linalg import effective_tol, is_stable_stack, radius_text, trace
from torch_lq.system import LQSystem

__all__ = ["METHODS", "RiccatiSolution", "optimal_gain", "riccati_map", "riccati_residual", "solve_riccati"]

#: The Riccati solvers of :func:`solve_riccati` ("auto" picks one of the others).
METHODS = ("auto", "policy_iteration", "value_iteration", "doubling")
#: An iteration has converged to rounding level when its relative change is this small and has
#: stopped decreasing (guards against a tolerance below what the arithmetic can reach).
_STALL = 1e-8


@dataclass(frozen=True)
class RiccatiSolution:
    """The optimum of DESIGN.md §2: P*, K* = γM⁻¹BᵀP*A, Σ* = (τ/2)M⁻¹ and f* = f(K*, Σ*).

    ``residual`` is ‖P − Ric(P)‖_F / ‖P‖_F and ``iterations`` counts the method's outer
    iterations (policy-iteration steps, value-iteration sweeps or doubling steps).
    """

    P: torch.Tensor
    K: torch.Tensor
    Sigma: torch.Tensor
    cost: float
    residual: float
    iterations: int
    method: str


def optimal_gain(system: LQSystem, P: torch.Tensor, BPA: torch.Tensor | None = None) -> torch.Tensor:
    """K(P) = γ M(P)⁻¹ BᵀPA, the greedy gain for a value matrix P (also the IPO update)."""
    BPA = system.B.mT @ P @ system.A if BPA is None else BPA
    return system.gamma * torch.linalg.solve(control_curvature(system, P), BPA)


def riccati_map(system: LQSystem, P: torch.Tensor) -> torch.Tensor:
    """Ric(P) = Q + γAᵀPA + γΣC_iᵀPC_i − γ²AᵀPB M(P)⁻¹ BᵀPA (DESIGN.md §2, theorem 2.1)."""
    BPA = system.B.mT @ P @ system.A
    return _riccati_from_gain(system, P, BPA, optimal_gain(system, P, BPA))


def _riccati_from_gain(system: LQSystem, P: torch.Tensor, BPA: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Ric(P) written with the greedy gain K = γM⁻¹BᵀPA: the last term is γ (BᵀPA)ᵀ K."""
    g, A, C = system.gamma, system.A, system.C
    out = system.Q + g * (A.mT @ P @ A - BPA.mT @ K)
    if C.shape[0]:
        out = out + g * (C.mT @ P.unsqueeze(-3) @ C).sum(-3)
    return (out + out.mT) / 2


def riccati_residual(system: LQSystem, P: torch.Tensor) -> float:
    """‖P − Ric(P)‖_F / ‖P‖_F (the absolute residual where P = 0)."""
    return _relative_change(P, riccati_map(system, P))


def _ratio(num: torch.Tensor, den: torch.Tensor) -> float:
    num, den = float(num), float(den)
    return num / den if den > 0 else num


def _relative_change(new: torch.Tensor, old: torch.Tensor) -> float:
    """‖new − old‖_F / ‖new‖_F (the absolute change where new = 0)."""
    return _ratio(torch.linalg.vector_norm(new - old), torch.linalg.vector_norm(new))


def _converged(change: float, previous: float, tol: float, what: str) -> bool:
    """At tolerance, or at rounding level: small and no longer decreasing.

    Raises:
        ConvergenceError: the iterate overflowed (a diverging iteration).
    """
    if not math.isfinite(change):
        raise ConvergenceError(f"{what} diverged (the iterate is no longer finite): is the system "
                               "mean-square stabilisable?")
    return change <= tol or (change <= _STALL and change >= previous)


def _value_iteration(system: LQSystem, tol: float, max_iter: int):
    P, previous = torch.zeros_like(system.Q), math.inf
    for it in range(1, max_iter + 1):
        P_new = riccati_map(system, P)
        change = _relative_change(P_new, P)
        P = P_new
        if _converged(change, previous, tol, "value iteration"):
            return P, it
        previous = change
    raise ConvergenceError(f"value iteration did not converge in {max_iter} iterations")


def _sda(A: torch.Tensor, G: torch.Tensor, H: torch.Tensor, tol: float, max_steps: int = 64):
    """Structure-preserving doubling (Chu, Fan & Lin 2005) for the DARE
    X = H + AᵀX(I + GX)⁻¹A, i.e. of (A, B, Q, R) with G = BR⁻¹Bᵀ, H = Q.  Returns (X, steps)."""
    m = A.shape[-1]
    eye = torch.eye(m, dtype=A.dtype, device=A.device)
    previous = math.inf
    for step in range(1, max_steps + 1):
        WAG = torch.linalg.solve(torch.addmm(eye, G, H), torch.cat([A, G], dim=-1))   # (I + GH)⁻¹ [A, G]
        WA, WG = WAG[:, :m], WAG[:, m:]
        dH = A.mT @ (H @ WA)
        H = H + dH
        G = torch.addmm(G, A @ WG, A.mT)
        A = A @ WA
        change = _ratio(torch.linalg.vector_norm(dH), torch.linalg.vector_norm(H))
        if _converged(change, previous, tol, "structure-preserving doubling"):
            return (H + H.mT) / 2, step
        previous = change
    raise ConvergenceError(f"structure-preserving doubling did not converge in {max_steps} steps "
                           "(is the system stabilisable and detectable?)")


def _doubling(system: LQSystem, tol: float, max_iter: int, Q: torch.Tensor | None = None):
    """Doubling for the DARE of (√γA, √γB, Q̃, R̃) inside a fixed point on the multiplicative
    noise terms Q̃ = Q + γΣC_iᵀPC_i, R̃ = R + γΣD_jᵀPD_j (monotone from P = 0; one doubling
    solve without noise).  ``Q`` replaces the system's state cost.  Returns (P, doubling steps in all)."""
    g, Q = system.gamma, system.Q if Q is None else Q
    A0, B0 = math.sqrt(g) * system.A, math.sqrt(g) * system.B
    noisy = system.C.shape[0] + system.D.shape[0] > 0
    P, steps, previous = torch.zeros_like(Q), 0, math.inf
    for _ in range(max_iter):
        Qt = Q + g * (system.C.mT @ P.unsqueeze(-3) @ system.C).sum(-3)
        Rt = system.R + g * (system.D.mT @ P.unsqueeze(-3) @ system.D).sum(-3)
        G = B0 @ torch.linalg.solve(Rt, B0.mT)
        H, k = _sda(A0, (G + G.mT) / 2, Qt, tol)
        steps += k
        if not noisy:
            return H, steps
        change = _relative_change(H, P)
        P = H
        if _converged(change, previous, tol, "the doubling fixed point on the noise terms"):
            return P, steps
        previous = change
    raise ConvergenceError(f"doubling fixed point on the noise terms did not converge in {max_iter} iterations")


def _policy_iteration(system: LQSystem, K: torch.Tensor, tol: float, max_iter: int):
    """Hewer/Kleinman policy iteration (= IPO): P ← P_K, K ← γM(P)⁻¹BᵀPA.

    From an admissible K every iterate stays admissible (Kleinman's monotonicity, P_{K'} ⪯ P_K),
    so the iterates are not re-checked; :func:`solve_riccati` checks the final gain.
    """
    P_old, previous = None, math.inf
    for it in range(1, max_iter + 1):
        P = _value(system, K, scaled_factors(system, K))
        K = optimal_gain(system, P)
        if P_old is not None:
            change = _relative_change(P, P_old)
            if _converged(change, previous, tol, "policy iteration"):
                return P, it
            previous = change
        P_old = P
    raise ConvergenceError(f"policy iteration did not converge in {max_iter} iterations")


def _initial_gain(system: LQSystem, K0, max_iter: int | None) -> torch.Tensor:
    """An admissible gain to start policy iteration: ``K0`` (checked), else 0 if admissible, else
    the gain of a loose doubling solve with Q + δI (δ = 1e-3 max(‖Q‖, ‖R‖)): a positive definite
    state cost makes that gain stabilising even where Q does not see an unstable mode."""
    if K0 is not None:
        K0 = as_gain(system, K0)
        require_admissible(scaled_factors(system, K0))
        return K0
    K0 = torch.zeros(system.action_dim, system.state_dim, dtype=system.dtype, device=system.device)
    if bool(is_stable_stack(scaled_factors(system, K0))):
        return K0
    delta = 1e-3 * max(float(system.Q.norm()), float(system.R.norm()))
    Q_reg = system.Q + delta * torch.eye(system.state_dim, dtype=system.dtype, device=system.device)
    K0 = optimal_gain(system, _doubling(system, 1e-8, max_iter or 10_000, Q=Q_reg)[0])
    if not bool(is_stable_stack(scaled_factors(system, K0))):
        raise UnstableGainError("found no admissible gain to start policy iteration from (the system may not be "
                                "mean-square stabilisable); pass an admissible K0")
    return K0


def _auto_method(system: LQSystem) -> str:
    """The fastest method measured (benchmarks/bench_exact.py): one doubling solve without
    multiplicative noise; with it, policy iteration on the dense path, doubling above."""
    noisy = system.C.shape[0] + system.D.shape[0] > 0
    return "policy_iteration" if noisy and system.state_dim <= linalg.KRONECKER_MAX_DIM else "doubling"


def solve_riccati(system: LQSystem, *, method: str = "auto", K0: torch.Tensor | None = None,
                  tol: float = 1e-13, max_iter: int | None = None) -> RiccatiSolution:
    """Solve the generalised Riccati equation P = Ric(P) and return the optimum (DESIGN.md §2).

    Args:
        system: the LQ system.
        method: ``"policy_iteration"`` (Hewer/Kleinman = IPO, quadratic convergence),
            ``"value_iteration"`` (P ← Ric(P) from P = 0, what the paper used),
            ``"doubling"`` (structure-preserving doubling, inside a fixed point on the noise
            terms when there are any) or ``"auto"`` (the default: doubling without
            multiplicative noise or for m > ``KRONECKER_MAX_DIM``, else policy iteration).
            The solution's ``method`` names the one that ran.
        K0: admissible initial gain for policy iteration ("auto" with a K0 runs policy iteration;
            the other methods ignore it).
            Default: K = 0 when admissible, else the gain of a loose doubling solve.
        tol: relative change of P at which an iteration stops (raised to 64 machine epsilons
            of the system's dtype; an iteration that stalls at rounding level below 1e-8 also stops).
        max_iter: iteration cap (defaults: 50, 100 000, 10 000 fixed-point sweeps).

    Raises:
        UnstableGainError: ``K0`` is not admissible, or the solution's gain is not (value
            iteration and doubling start from P = 0 and can end at a non-stabilising solution
            when Q does not see an unstable mode; "auto" then falls back to policy iteration).
        ConvergenceError: the method did not reach ``tol`` within ``max_iter``.

    Examples:
        >>> sol = solve_riccati(LQSystem.paper())
        >>> round(float(sol.P), 10), round(sol.cost, 10)
        (0.6535535113, 1.0082251176)
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(map(repr, METHODS))}, got {method!r}")
    tol = effective_tol(tol, system.dtype)
    if method != "auto":
        return _solution(system, *_run(system, method, K0, tol, max_iter), method)
    method = "policy_iteration" if K0 is not None else _auto_method(system)
    try:
        return _solution(system, *_run(system, method, K0, tol, max_iter), method)
    except UnstableGainError:
        if method == "policy_iteration":
            raise
    # doubling from P = 0 found a non-stabilising solution (Q blind to an unstable mode)
    return _solution(system, *_run(system, "policy_iteration", None, tol, max_iter), "policy_iteration")


def _run(system: LQSystem, method: str, K0, tol: float, max_iter: int | None) -> tuple[torch.Tensor, int]:
    if method == "value_iteration":
        return _value_iteration(system, tol, max_iter or 100_000)
    if method == "doubling":
        return _doubling(system, tol, max_iter or 10_000)
    return _policy_iteration(system, _initial_gain(system, K0, max_iter), tol, max_iter or 50)


def _solution(system: LQSystem, P: torch.Tensor, iterations: int, method: str) -> RiccatiSolution:
    """K*, Σ*, f* and the residual from P*, after checking that K* is admissible."""
    P = (P + P.mT) / 2
    M = control_curvature(system, P)
    BPA = system.B.mT @ P @ system.A
    K = system.gamma * torch.linalg.solve(M, BPA)
    F = scaled_factors(system, K)
    if not bool(is_stable_stack(F)):
        raise UnstableGainError(f"{method} converged to a P whose gain is not admissible (spectral radius "
                                f"{radius_text(F)} ≥ 1): from P = 0 it finds a non-stabilising solution "
                                "where Q does not see an unstable mode; policy iteration from an admissible "
                                "gain finds the stabilising one")
    if system.tau > 0:
        Sigma = 0.5 * system.tau * torch.linalg.inv(M)
        Sigma = (Sigma + Sigma.mT) / 2
    else:
        Sigma = torch.zeros_like(M)
    f = trace(P @ system.X0) + _q(system, Sigma, P, M)   # P = P_{K*} at the optimum
    residual = _relative_change(P, _riccati_from_gain(system, P, BPA, K))
    return RiccatiSolution(P=P, K=K, Sigma=Sigma, cost=float(f), residual=residual, iterations=iterations,
                           method=method)
