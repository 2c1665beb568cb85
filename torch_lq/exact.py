"""Exact, model-based closed forms of the entropy-regularised LQ problem (DESIGN.md §2).

Conventions: the policy is u ~ N(−Kx, Σ) with K of shape [..., n, m] and Σ of shape
[..., n, n]; leading dimensions broadcast (a population of gains is one call).  The
closed-loop operator on symmetric m×m matrices is written with factor matrices

    𝓛_K(X) = Σ_k F_k X F_kᵀ,   F = (A − BK, C_1, …, C_p, D_1 K, …, D_q K),

and its adjoint 𝓛_K*(P) = Σ_k F_kᵀ P F_k.  Every closed form is differentiable by autograd.
A gain is admissible iff ρ(γ𝓛_K) < 1; where a finite answer is required for a gain that is
not, :class:`UnstableGainError` is raised, and :func:`cost` returns +inf instead.

Two numerical paths, chosen by the state dimension m:

- m ≤ ``KRONECKER_MAX_DIM``: 𝓛_K as a dense matrix on the m(m+1)/2 coordinates of a
  symmetric matrix; generalised Lyapunov equations are one dense solve, ρ is exact.
- larger m: Smith doubling for the A − BK term inside a fixed point on the noise terms (a
  regular splitting, convergent exactly when ρ(γ𝓛_K) < 1); admissibility is certified by
  Collatz–Wielandt bounds on the PSD cone and ρ itself comes from Arnoldi.  Without
  multiplicative noise ρ(γ𝓛_K) = γ ρ(A − BK)² at every m.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch

from torch_lq.system import LQSystem

__all__ = [
    "UnstableGainError", "ConvergenceError", "RiccatiSolution", "KRONECKER_MAX_DIM", "METHODS",
    "closed_loop_factors", "closed_loop_operator", "closed_loop_adjoint", "operator_radius",
    "spectral_radius", "is_admissible",
    "value_matrix", "control_curvature", "noise_injection", "state_covariance", "entropy_cost",
    "q_value", "cost", "gradient_K", "gradient_Sigma", "natural_gradients", "PolicyEvaluation", "evaluate_policy",
    "truncated_cost", "truncated_state_covariance", "riccati_map", "riccati_residual", "optimal_gain",
    "solve_riccati",
]

#: Largest state dimension solved with the dense (Kronecker) operator; above it, doubling.
KRONECKER_MAX_DIM = 16
#: The Riccati solvers of :func:`solve_riccati` ("auto" picks one of the others).
METHODS = ("auto", "policy_iteration", "value_iteration", "doubling")
#: An iteration has converged to rounding level when its relative change is this small and has
#: stopped decreasing (guards against a tolerance below what the arithmetic can reach).
_STALL = 1e-8


class UnstableGainError(ValueError):
    """The gain K is not admissible: ρ(γ𝓛_K) ≥ 1, so the discounted cost is infinite."""


class ConvergenceError(RuntimeError):
    """An iterative solve (doubling, value or policy iteration, Arnoldi) did not reach its tolerance."""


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


# ---------------------------------------------------------------------------------------------
# input checks
def _as_param(system: LQSystem, value, name: str, shape_tail: tuple[int, int]) -> torch.Tensor:
    if (isinstance(value, torch.Tensor) and value.is_complex()) or isinstance(value, complex):
        raise TypeError(f"{name} must be real, got complex input")
    try:
        tensor = torch.as_tensor(value, dtype=system.dtype, device=system.device)
    except (TypeError, ValueError, RuntimeError) as err:
        raise TypeError(f"{name} must be a real numeric array of shape [..., {shape_tail[0]}, {shape_tail[1]}]: "
                        f"{err}") from None
    if tensor.ndim < 2 or tuple(tensor.shape[-2:]) != shape_tail:
        raise ValueError(f"{name} must have shape [..., {shape_tail[0]}, {shape_tail[1]}], got {tuple(tensor.shape)}")
    if not torch.isfinite(tensor).all():
        raise ValueError(f"{name} must be finite, got NaN or Inf entries")
    return tensor


def _gain(system: LQSystem, K) -> torch.Tensor:
    return _as_param(system, K, "K", (system.action_dim, system.state_dim))


def _covariance(system: LQSystem, Sigma) -> torch.Tensor:
    """Σ: symmetric (relative tolerance), PSD, and PD when τ > 0 (its log-det enters f)."""
    n = system.action_dim
    Sigma = _as_param(system, Sigma, "Sigma", (n, n))
    scale = Sigma.detach().abs().amax(dim=(-2, -1)).clamp_min(torch.finfo(Sigma.dtype).tiny)
    if ((Sigma - Sigma.mT).detach().abs().amax(dim=(-2, -1)) > 1e-8 * scale).any():
        raise ValueError(f"Sigma must be symmetric (relative tolerance 1e-8), shape [..., {n}, {n}]")
    eig = torch.linalg.eigvalsh(Sigma.detach())
    floor = 1e3 * torch.finfo(Sigma.dtype).eps * eig.abs().amax(-1)
    if system.tau > 0 and not (eig.amin(-1) > floor).all():
        raise ValueError("Sigma must be positive definite when tau > 0 (its log-determinant enters the cost), "
                         f"got smallest eigenvalue {float(eig.amin()):.3g}")
    if not (eig.amin(-1) >= -floor).all():
        raise ValueError(f"Sigma must be positive semidefinite, got smallest eigenvalue {float(eig.amin()):.3g}")
    return Sigma


def _effective_tol(tol: float, dtype: torch.dtype) -> float:
    """A requested relative tolerance, raised to what the dtype can reach (64 machine epsilons)."""
    return max(float(tol), 64 * torch.finfo(dtype).eps)


# ---------------------------------------------------------------------------------------------
# the closed-loop operator
def _factors(system: LQSystem, K: torch.Tensor) -> torch.Tensor:
    A_K = (system.A - system.B @ K).unsqueeze(-3)
    if system.C.shape[0] + system.D.shape[0] == 0:
        return A_K
    C = system.C.expand(*K.shape[:-2], *system.C.shape)
    DK = system.D @ K.unsqueeze(-3)
    return torch.cat([A_K, C, DK], dim=-3)


def _scaled_factors(system: LQSystem, K: torch.Tensor) -> torch.Tensor:
    """√γ F, so that Σ_k (√γF_k) X (√γF_k)ᵀ = γ𝓛_K(X)."""
    return _factors(system, K) * math.sqrt(system.gamma)


def _apply(F: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Σ_k F_k X F_kᵀ for a stack F [..., k, m, m]."""
    return (F @ X.unsqueeze(-3) @ F.mT).sum(-3)


def closed_loop_factors(system: LQSystem, K: torch.Tensor) -> torch.Tensor:
    """The factors F = (A − BK, C_i, D_j K) of 𝓛_K, stacked as [..., 1 + p + q, m, m]."""
    return _factors(system, _gain(system, K))


def closed_loop_operator(system: LQSystem, K: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """𝓛_K(X) = (A−BK)X(A−BK)ᵀ + Σ_i C_i X C_iᵀ + Σ_j D_j K X Kᵀ D_jᵀ (DESIGN.md §2)."""
    return _apply(closed_loop_factors(system, K), X)


def closed_loop_adjoint(system: LQSystem, K: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """𝓛_K*(P) = (A−BK)ᵀP(A−BK) + Σ_i C_iᵀ P C_i + Σ_j Kᵀ D_jᵀ P D_j K."""
    return _apply(closed_loop_factors(system, K).mT, P)


@functools.lru_cache(maxsize=64)
def _sym_index(m: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(i, j) of the upper triangle (the coordinates of a symmetric matrix) and, for each of the
    m² row-major entries, the coordinate it belongs to."""
    i, j = torch.triu_indices(m, m, device=device)
    full = torch.empty(m * m, dtype=torch.long, device=device)
    coords = torch.arange(i.numel(), device=device)
    full[i * m + j] = coords
    full[j * m + i] = coords
    return i, j, full


def _sym_kronecker(F: torch.Tensor) -> torch.Tensor:
    """The matrix of X ↦ Σ_k F_k X F_kᵀ on symmetric X, in the coordinates (X_ij)_{i≤j}.

    Row (a, b) of the m²×m² Kronecker matrix Σ_k F_k⊗F_k is Σ_k F_k[a, :] ⊗ F_k[b, :]; its
    columns (c, d) and (d, c) both act on the coordinate X_cd.
    """
    m = F.shape[-1]
    i, j, full = _sym_index(m, F.device)
    rows = (F[..., i, :].movedim(-3, -1) @ F[..., j, :].movedim(-3, -2)).flatten(-2)   # [..., s, m²]
    out = rows.new_zeros(*rows.shape[:-1], i.numel())
    return out.index_add(-1, full, rows)


def _kron_solve(F: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """X = Y + Σ_k F_k X F_kᵀ as one dense solve on the symmetric coordinates (Y symmetric)."""
    m = F.shape[-1]
    i, j, full = _sym_index(m, F.device)
    T = _sym_kronecker(F)
    lhs = torch.eye(T.shape[-1], dtype=T.dtype, device=T.device) - T
    x = torch.linalg.solve(lhs, Y[..., i, j].unsqueeze(-1)).squeeze(-1)
    return x[..., full].unflatten(-1, (m, m))


# ---------------------------------------------------------------------------------------------
# spectral radius and admissibility
def operator_radius(F: torch.Tensor, *, tol: float = 1e-10, max_dim: int = 400) -> torch.Tensor:
    """ρ of X ↦ Σ_k F_k X F_kᵀ for a stack F [..., k, m, m], batched (no gradient).

    k = 1: ρ(F_0)² exactly.  m ≤ ``KRONECKER_MAX_DIM``: eigenvalues of the dense operator on
    symmetric matrices (its Perron root has a PSD eigenvector, so it lives there).  Otherwise
    Arnoldi on symmetric matrices until the Ritz residual of the dominant Ritz value is below
    ``tol`` times it (``max_dim`` Krylov vectors at most).
    """
    with torch.no_grad():
        k, m = F.shape[-3], F.shape[-1]
        if k == 1:
            return torch.linalg.eigvals(F[..., 0, :, :]).abs().amax(-1) ** 2
        if m <= KRONECKER_MAX_DIM:
            return torch.linalg.eigvals(_sym_kronecker(F)).abs().amax(-1)
        flat = F.reshape(-1, k, m, m)
        rho = [_arnoldi_radius(f, tol=tol, max_dim=max_dim) for f in flat]
        return torch.stack(rho).reshape(F.shape[:-3])


def _arnoldi_radius(F: torch.Tensor, *, tol: float, max_dim: int) -> torch.Tensor:
    """Largest |eigenvalue| of X ↦ Σ F_k X F_kᵀ on symmetric m×m matrices, by Arnoldi from I
    (classical Gram–Schmidt twice, no restarts; Ritz values checked at growing intervals)."""
    m = F.shape[-1]
    dim = min(max_dim, m * (m + 1) // 2)
    tol = _effective_tol(tol, F.dtype)
    V = F.new_zeros(dim + 1, m, m)
    H = F.new_zeros(dim + 1, dim)
    V[0] = torch.eye(m, dtype=F.dtype, device=F.device) / math.sqrt(m)
    next_check = 10
    for j in range(dim):
        w = _apply(F, V[j])
        w = (w + w.mT) / 2
        for _ in range(2):
            h = torch.tensordot(V[: j + 1], w, dims=([1, 2], [0, 1]))
            w = w - torch.tensordot(h, V[: j + 1], dims=1)
            H[: j + 1, j] += h
        beta = w.norm()
        H[j + 1, j] = beta
        breakdown = bool(beta <= 64 * torch.finfo(F.dtype).eps * H[: j + 2, : j + 1].norm())
        if breakdown or j + 1 >= next_check or j + 1 == dim:
            next_check += max(10, next_check // 4)
            ev, Y = torch.linalg.eig(H[: j + 1, : j + 1])
            top = int(ev.abs().argmax())
            theta, y = ev[top].abs(), Y[:, top]
            if breakdown or float(beta * y[-1].abs() / y.norm()) <= tol * float(theta):
                return theta
        V[j + 1] = w / beta
    raise ConvergenceError(f"Arnoldi for the spectral radius did not reach relative residual {tol:g} "
                           f"with {dim} Krylov vectors")


def _certify(F: torch.Tensor, *, max_iter: int = 200) -> bool | None:
    """Decide ρ(Σ F_k⊗F_k) < 1 for one stack F [k, m, m] from Collatz–Wielandt bounds.

    The regular splitting X_{i+1} = I + F_0 X_{i+1} F_0ᵀ + N(X_i) (N the noise factors, Smith
    doubling for the first) gives T(X_{i+1}) = X_{i+1} − I + N(X_{i+1} − X_i) for T = 𝓛 the
    whole operator.  N(ΔX) ⪯ I/2 certifies T(X) ⪯ (1 − 1/(2λ_max X)) X, so ρ < 1; N(ΔX) ⪰ I
    certifies T(X) ⪰ X, so ρ ≥ 1.  Returns None when neither happened in ``max_iter`` steps.
    """
    F0, N = F[0], F[1:]
    if float(torch.linalg.eigvals(F0).abs().max()) >= 1:
        return False
    eye = torch.eye(F.shape[-1], dtype=F.dtype, device=F.device)
    tol = _effective_tol(0.0, F.dtype)
    X = torch.zeros_like(eye)
    for _ in range(max_iter):
        X_new = _smith(F0, eye + _apply(N, X), tol=tol)
        step = torch.linalg.eigvalsh(_apply(N, X_new - X))
        X = X_new
        if float(X.norm()) * 1e3 * tol > 0.5:      # too close to the boundary for the bound
            return None
        if float(step.max()) <= 0.5:
            return True
        if float(step.min()) >= 1:
            return False
    return None


def _admissible(F: torch.Tensor) -> torch.Tensor:
    """ρ(Σ F_k⊗F_k) < 1 for a scaled stack F [..., k, m, m], batched (bool tensor)."""
    k, m = F.shape[-3], F.shape[-1]
    with torch.no_grad():
        if k == 1 or m <= KRONECKER_MAX_DIM:
            return operator_radius(F) < 1
        flat = F.reshape(-1, k, m, m)
        verdict = [_certify(f) for f in flat]
        verdict = [bool(operator_radius(f) < 1) if v is None else v for v, f in zip(verdict, flat)]
        return torch.tensor(verdict, device=F.device).reshape(F.shape[:-3])


def _require_admissible(F: torch.Tensor) -> None:
    ok = _admissible(F)
    if not ok.all():
        raise UnstableGainError(f"K is not admissible: the spectral radius of γ𝓛_K is "
                                f"{_radius_text(F.reshape(-1, *F.shape[-3:])[~ok.reshape(-1)][0])} ≥ 1 "
                                "(the discounted cost is infinite)")


def _radius_text(F: torch.Tensor) -> str:
    """ρ for an error message; Arnoldi may fail where the certificate already decided."""
    try:
        return f"{float(operator_radius(F)):.6g}"
    except ConvergenceError:
        return "(not computed)"


def spectral_radius(system: LQSystem, K: torch.Tensor, *, max_iter: int = 400, tol: float = 1e-10) -> torch.Tensor:
    """ρ(γ𝓛_K), batched over the leading dimensions of K (no gradient).

    Exact (eigenvalues) without multiplicative noise or for m ≤ ``KRONECKER_MAX_DIM``; else
    Arnoldi with at most ``max_iter`` Krylov vectors and Ritz residual ≤ ``tol``·ρ (about 0.3 s
    at m = 100).  See :func:`operator_radius`.
    """
    return operator_radius(_scaled_factors(system, _gain(system, K)), tol=tol, max_dim=max_iter)


def is_admissible(system: LQSystem, K: torch.Tensor) -> torch.Tensor:
    """True where ρ(γ𝓛_K) < 1 (mean-square stability with discount), batched over K."""
    return _admissible(_scaled_factors(system, _gain(system, K)))


# ---------------------------------------------------------------------------------------------
# generalised Lyapunov (Stein) equations
def _solve_stein(F: torch.Tensor, Y: torch.Tensor, *, tol: float, max_iter: int) -> torch.Tensor:
    """Solve X = Y + Σ_k F_k X F_kᵀ for X (F already scaled by √γ, Y symmetric).

    m ≤ ``KRONECKER_MAX_DIM``: one dense solve.  Larger m: Smith doubling for the k = 0 factor
    inside a fixed point on the others (a regular splitting, which converges whenever the whole
    operator has spectral radius below one), started from the k = 0 solution.
    """
    m, k = F.shape[-1], F.shape[-3]
    if m <= KRONECKER_MAX_DIM:
        return _kron_solve(F, Y)
    tol = _effective_tol(tol, F.dtype)
    F0, N = F[..., 0, :, :], F[..., 1:, :, :]
    X = _smith(F0, Y, tol=tol)
    if k == 1:
        return (X + X.mT) / 2
    for _ in range(max_iter):
        X_new = _smith(F0, Y + _apply(N, X), tol=tol)
        done = ((X_new - X).norm(dim=(-2, -1)) <= tol * X_new.norm(dim=(-2, -1))).all()
        X = X_new
        if done:
            return (X + X.mT) / 2
    raise ConvergenceError(f"generalised Lyapunov fixed point did not converge in {max_iter} iterations")


def _smith(F0: torch.Tensor, Y: torch.Tensor, *, tol: float, max_doublings: int = 64) -> torch.Tensor:
    """Smith doubling for X = Y + F0 X F0ᵀ: X ← X + G X Gᵀ, G ← G², from X = Y, G = F0."""
    X, G = Y, F0
    for _ in range(max_doublings):
        step = G @ X @ G.mT
        X = X + step
        if (step.norm(dim=(-2, -1)) <= tol * X.norm(dim=(-2, -1))).all():
            return X
        G = G @ G
    raise ConvergenceError(f"Smith doubling did not converge in {max_doublings} doublings (is ρ(√γ(A−BK)) < 1?)")


# ---------------------------------------------------------------------------------------------
# value, curvature and state covariance
def _value(system: LQSystem, K: torch.Tensor, F: torch.Tensor, tol: float = 1e-14,
           max_iter: int = 10_000) -> torch.Tensor:
    return _solve_stein(F.mT, system.Q + K.mT @ system.R @ K, tol=tol, max_iter=max_iter)


def value_matrix(system: LQSystem, K: torch.Tensor, *, tol: float = 1e-14, max_iter: int = 10_000) -> torch.Tensor:
    """P_K solving P = Q + KᵀRK + γ𝓛_K*(P) (the generalised Lyapunov equation of DESIGN.md §2).

    Raises:
        UnstableGainError: K is not admissible.
    """
    K = _gain(system, K)
    F = _scaled_factors(system, K)
    _require_admissible(F)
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
    return _solve_stein(F, Y, tol=tol, max_iter=max_iter)


def state_covariance(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor, *, tol: float = 1e-14,
                     max_iter: int = 10_000) -> torch.Tensor:
    """S_{K,Σ} = Σ_t γ^t E[x_t x_tᵀ], solving S = X0 + γ𝓛_K(S) + γ/(1−γ) c_Σ.

    Raises:
        UnstableGainError: K is not admissible.
    """
    K, Sigma = _gain(system, K), _covariance(system, Sigma)
    F = _scaled_factors(system, K)
    _require_admissible(F)
    return _covariance_solve(system, Sigma, F, tol, max_iter)


def entropy_cost(system: LQSystem, Sigma: torch.Tensor) -> torch.Tensor:
    """−τ·H(N(0, Σ)) = −(τ/2)(n + log det(2πΣ)) = E[τ log π(u|x)] (zero when τ = 0)."""
    n = system.action_dim
    if system.tau == 0:
        return torch.zeros(Sigma.shape[:-2], dtype=Sigma.dtype, device=Sigma.device)
    return -0.5 * system.tau * (n + n * math.log(2 * math.pi) + torch.logdet(Sigma))


def _q(system: LQSystem, Sigma: torch.Tensor, P: torch.Tensor, M: torch.Tensor | None = None) -> torch.Tensor:
    M = control_curvature(system, P) if M is None else M
    total = _trace(Sigma @ M) + entropy_cost(system, Sigma)
    if system.W is not None:
        total = total + system.gamma * _trace(P @ system.W)
    return total / (1 - system.gamma)


def q_value(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor, P: torch.Tensor | None = None) -> torch.Tensor:
    """q_{K,Σ} = (tr(Σ M_K) − (τ/2)(n + log det 2πΣ) + γ tr(P_K W)) / (1 − γ); pass P = P_K if known."""
    Sigma = _covariance(system, Sigma)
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
    K, Sigma = _gain(system, K), _covariance(system, Sigma)
    F = _scaled_factors(system, K)
    ok = _admissible(F)
    if ok.all():
        P = _value(system, K, F)
        return _trace(P @ system.X0) + _q(system, Sigma, P)
    batch = torch.broadcast_shapes(K.shape[:-2], Sigma.shape[:-2])
    out = torch.full(batch, math.inf, dtype=system.dtype, device=system.device)
    if ok.any():
        ok_b = ok.expand(batch)
        K_b, S_b = K.expand(*batch, *K.shape[-2:])[ok_b], Sigma.expand(*batch, *Sigma.shape[-2:])[ok_b]
        P = _value(system, K_b, _scaled_factors(system, K_b))
        out[ok_b] = _trace(P @ system.X0) + _q(system, S_b, P)
    return out


def _advantage_gain(system: LQSystem, K: torch.Tensor, P: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """E_K = M_K K − γBᵀP_K A (n×m)."""
    return M @ K - system.gamma * system.B.mT @ P @ system.A


def gradient_K(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor) -> torch.Tensor:
    """∇_K f = 2 E_K S_{K,Σ}, E_K = M_K K − γBᵀP_K A (paper lemma 2.3; its E_K holds the 2).

    Raises:
        UnstableGainError: K is not admissible.
    """
    K, Sigma = _gain(system, K), _covariance(system, Sigma)
    F = _scaled_factors(system, K)
    _require_admissible(F)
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
    Sigma = _covariance(system, Sigma)
    return _sigma_gradient(system, Sigma, control_curvature(system, value_matrix(system, K)))


def natural_gradients(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The RPG directions of paper eqs. (4)–(5): (∇_K f · S⁻¹, Σ ∇_Σ f Σ) = (2E_K, Σ∇_Σ fΣ).

    Raises:
        UnstableGainError: K is not admissible.
    """
    K, Sigma = _gain(system, K), _covariance(system, Sigma)
    P = value_matrix(system, K)
    M = control_curvature(system, P)
    return 2 * _advantage_gain(system, K, P, M), Sigma @ _sigma_gradient(system, Sigma, M) @ Sigma


@dataclass(frozen=True)
class PolicyEvaluation:
    """Every closed form of DESIGN.md §2 at one policy (K, Σ), from one solve of each equation.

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
    K, Sigma = _gain(system, K), _covariance(system, Sigma)
    F = _scaled_factors(system, K)
    _require_admissible(F)
    P = _value(system, K, F)
    M = control_curvature(system, P)
    S = _covariance_solve(system, Sigma, F)
    E = _advantage_gain(system, K, P, M)
    grad_Sigma = _sigma_gradient(system, Sigma, M)
    return PolicyEvaluation(P=P, M=M, S=S, E=E, cost=_trace(P @ system.X0) + _q(system, Sigma, P, M),
                            grad_K=2 * E @ S, grad_Sigma=(grad_Sigma + grad_Sigma.mT) / 2)


# ---------------------------------------------------------------------------------------------
# truncated (l-step) quantities by the moment recursion
def _moments(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor, horizon: int):
    """Yield (t, E[x_t x_tᵀ]) for t < horizon via E[x_{t+1}x_{t+1}ᵀ] = 𝓛_K(E[x_t x_tᵀ]) + c_Σ."""
    F = _factors(system, K)
    c = noise_injection(system, Sigma)
    X = system.X0.expand(*torch.broadcast_shapes(K.shape[:-2], Sigma.shape[:-2]), *system.X0.shape)
    for t in range(horizon):
        yield t, X
        if t + 1 < horizon:
            X = _apply(F, X) + c


def _check_horizon(horizon: int) -> int:
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    return horizon


def truncated_cost(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor, horizon: int) -> torch.Tensor:
    """f^{(l)}(K, Σ) = E Σ_{t<l} γ^t (x_tᵀQx_t + u_tᵀRu_t + τ log π(u_t|x_t)), l = ``horizon``.

    Computed by the moment recursion; finite for any K (no admissibility needed).
    """
    K, Sigma, horizon = _gain(system, K), _covariance(system, Sigma), _check_horizon(horizon)
    Q_K = system.Q + K.mT @ system.R @ K
    stage = _trace(Sigma @ system.R) + entropy_cost(system, Sigma)
    total = 0.0
    for t, X in _moments(system, K, Sigma, horizon):
        total = total + system.gamma ** t * (_trace(Q_K @ X) + stage)
    return total


def truncated_state_covariance(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor, horizon: int) -> torch.Tensor:
    """S^{(l)} = Σ_{t<l} γ^t E[x_t x_tᵀ] (what SB-RPG's Ŝ estimates)."""
    K, Sigma, horizon = _gain(system, K), _covariance(system, Sigma), _check_horizon(horizon)
    total = 0.0
    for t, X in _moments(system, K, Sigma, horizon):
        total = total + system.gamma ** t * X
    return total


# ---------------------------------------------------------------------------------------------
# the Riccati equation and its solvers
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
        P = _value(system, K, _scaled_factors(system, K))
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
        K0 = _gain(system, K0)
        _require_admissible(_scaled_factors(system, K0))
        return K0
    K0 = torch.zeros(system.action_dim, system.state_dim, dtype=system.dtype, device=system.device)
    if bool(_admissible(_scaled_factors(system, K0))):
        return K0
    delta = 1e-3 * max(float(system.Q.norm()), float(system.R.norm()))
    Q_reg = system.Q + delta * torch.eye(system.state_dim, dtype=system.dtype, device=system.device)
    K0 = optimal_gain(system, _doubling(system, 1e-8, max_iter or 10_000, Q=Q_reg)[0])
    if not bool(_admissible(_scaled_factors(system, K0))):
        raise UnstableGainError("found no admissible gain to start policy iteration from (the system may not be "
                                "mean-square stabilisable); pass an admissible K0")
    return K0


def _auto_method(system: LQSystem) -> str:
    """The fastest method measured (benchmarks/bench_exact.py): one doubling solve without
    multiplicative noise; with it, policy iteration on the dense path, doubling above."""
    noisy = system.C.shape[0] + system.D.shape[0] > 0
    return "policy_iteration" if noisy and system.state_dim <= KRONECKER_MAX_DIM else "doubling"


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
    tol = _effective_tol(tol, system.dtype)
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
    F = _scaled_factors(system, K)
    if not bool(_admissible(F)):
        raise UnstableGainError(f"{method} converged to a P whose gain is not admissible (spectral radius "
                                f"{_radius_text(F)} ≥ 1): from P = 0 it finds a non-stabilising solution "
                                "where Q does not see an unstable mode; policy iteration from an admissible "
                                "gain finds the stabilising one")
    if system.tau > 0:
        Sigma = 0.5 * system.tau * torch.linalg.inv(M)
        Sigma = (Sigma + Sigma.mT) / 2
    else:
        Sigma = torch.zeros_like(M)
    f = _trace(P @ system.X0) + _q(system, Sigma, P, M)   # P = P_{K*} at the optimum
    residual = _relative_change(P, _riccati_from_gain(system, P, BPA, K))
    return RiccatiSolution(P=P, K=K, Sigma=Sigma, cost=float(f), residual=residual, iterations=iterations,
                           method=method)


def _trace(X: torch.Tensor) -> torch.Tensor:
    return X.diagonal(dim1=-2, dim2=-1).sum(-1)
