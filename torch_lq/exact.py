"""Exact, model-based closed forms of the entropy-regularised LQ problem (DESIGN.md §2).

Conventions: the policy is u ~ N(−Kx, Σ) with K of shape [..., n, m] and Σ of shape
[..., n, n]; leading dimensions broadcast (a population of gains is one call).  The
closed-loop operator on symmetric m×m matrices is written with factor matrices

    𝓛_K(X) = Σ_k F_k X F_kᵀ,   F = (A − BK, C_1, …, C_p, D_1 K, …, D_q K),

and its adjoint 𝓛_K*(P) = Σ_k F_kᵀ P F_k.  Every function is differentiable by autograd.
A gain is admissible iff ρ(γ𝓛_K) < 1; where a finite answer is required for a gain that is
not, :class:`UnstableGainError` is raised, and :func:`cost` returns +inf instead.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torch_lq.system import LQSystem

__all__ = [
    "UnstableGainError", "ConvergenceError", "RiccatiSolution",
    "closed_loop_factors", "closed_loop_operator", "closed_loop_adjoint", "spectral_radius", "is_admissible",
    "value_matrix", "control_curvature", "noise_injection", "state_covariance", "entropy_cost",
    "q_value", "cost", "gradient_K", "gradient_Sigma", "natural_gradients",
    "truncated_cost", "truncated_state_covariance", "riccati_map", "riccati_residual", "optimal_gain",
    "solve_riccati",
]

#: Largest state dimension solved with the m²×m² Kronecker matrix; above it, doubling.
KRONECKER_MAX_DIM = 16


class UnstableGainError(ValueError):
    """The gain K is not admissible: ρ(γ𝓛_K) ≥ 1, so the discounted cost is infinite."""


class ConvergenceError(RuntimeError):
    """An iterative solve (doubling, value or policy iteration) did not reach its tolerance."""


@dataclass(frozen=True)
class RiccatiSolution:
    """The optimum of DESIGN.md §2: P*, K* = γM⁻¹BᵀP*A, Σ* = (τ/2)M⁻¹ and f* = f(K*, Σ*).

    ``residual`` is ‖P − Ric(P)‖_F / max(1, ‖P‖_F) and ``iterations`` counts the method's
    outer iterations (policy-iteration steps, value-iteration sweeps or doubling steps).
    """

    P: torch.Tensor
    K: torch.Tensor
    Sigma: torch.Tensor
    cost: float
    residual: float
    iterations: int
    method: str


# ---------------------------------------------------------------------------------------------
# the closed-loop operator
def _as_param(system: LQSystem, value, name: str, shape_tail: tuple[int, int]) -> torch.Tensor:
    tensor = torch.as_tensor(value, dtype=system.dtype, device=system.device)
    if tensor.ndim < 2 or tuple(tensor.shape[-2:]) != shape_tail:
        raise ValueError(f"{name} must have shape [..., {shape_tail[0]}, {shape_tail[1]}], got {tuple(tensor.shape)}")
    if not torch.isfinite(tensor).all():
        raise ValueError(f"{name} must be finite, got NaN or Inf entries")
    return tensor


def _gain(system: LQSystem, K) -> torch.Tensor:
    return _as_param(system, K, "K", (system.action_dim, system.state_dim))


def _covariance(system: LQSystem, Sigma) -> torch.Tensor:
    Sigma = _as_param(system, Sigma, "Sigma", (system.action_dim, system.action_dim))
    scale = Sigma.abs().amax(dim=(-2, -1)).clamp_min(torch.finfo(Sigma.dtype).tiny)
    if ((Sigma - Sigma.mT).abs().amax(dim=(-2, -1)) > 1e-8 * scale).any():
        raise ValueError("Sigma must be symmetric")
    if system.tau > 0 and not (torch.linalg.eigvalsh(Sigma.detach()) > 0).all():
        raise ValueError("Sigma must be positive definite when tau > 0 (its log-determinant enters the cost)")
    return Sigma


def closed_loop_factors(system: LQSystem, K: torch.Tensor) -> torch.Tensor:
    """The factors F = (A − BK, C_i, D_j K) of 𝓛_K, stacked as [..., 1 + p + q, m, m]."""
    K = _gain(system, K)
    batch = K.shape[:-2]
    A_K = system.A - system.B @ K
    C = system.C.expand(*batch, *system.C.shape)
    DK = system.D @ K.unsqueeze(-3)
    return torch.cat([A_K.unsqueeze(-3), C, DK], dim=-3)


def closed_loop_operator(system: LQSystem, K: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """𝓛_K(X) = (A−BK)X(A−BK)ᵀ + Σ_i C_i X C_iᵀ + Σ_j D_j K X Kᵀ D_jᵀ (DESIGN.md §2)."""
    F = closed_loop_factors(system, K)
    return (F @ X.unsqueeze(-3) @ F.mT).sum(-3)


def closed_loop_adjoint(system: LQSystem, K: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """𝓛_K*(P) = (A−BK)ᵀP(A−BK) + Σ_i C_iᵀ P C_i + Σ_j Kᵀ D_jᵀ P D_j K."""
    F = closed_loop_factors(system, K)
    return (F.mT @ P.unsqueeze(-3) @ F).sum(-3)


def _kronecker(F: torch.Tensor) -> torch.Tensor:
    """The m²×m² matrix T = Σ_k F_k ⊗ F_k of X ↦ Σ_k F_k X F_kᵀ on row-major vec(X)."""
    m = F.shape[-1]
    T = torch.einsum("...kac,...kbd->...abcd", F, F)
    return T.reshape(*F.shape[:-3], m * m, m * m)


def spectral_radius(system: LQSystem, K: torch.Tensor, *, max_iter: int = 2000, tol: float = 1e-12) -> torch.Tensor:
    """ρ(γ𝓛_K), batched over the leading dimensions of K (no gradient).

    Exact eigenvalues of the Kronecker matrix for m ≤ ``KRONECKER_MAX_DIM``; above, the
    power method on the PSD cone (𝓛_K is a positive operator, so its spectral radius is the
    growth rate of 𝓛_K^k(I), Krein–Rutman).
    """
    with torch.no_grad():
        F = closed_loop_factors(system, K) * math.sqrt(system.gamma)
        m = system.state_dim
        if m <= KRONECKER_MAX_DIM:
            return torch.linalg.eigvals(_kronecker(F)).abs().amax(-1)
        X = torch.eye(m, dtype=F.dtype, device=F.device).expand(*F.shape[:-3], m, m)
        rho = torch.zeros(F.shape[:-3], dtype=F.dtype, device=F.device)
        for _ in range(max_iter):
            Y = (F @ X.unsqueeze(-3) @ F.mT).sum(-3)
            new = Y.diagonal(dim1=-2, dim2=-1).sum(-1) / X.diagonal(dim1=-2, dim2=-1).sum(-1)
            X = Y / Y.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None].clamp_min(1e-300)
            if ((new - rho).abs() <= tol * new.abs()).all():
                return new
            rho = new
        return rho


def is_admissible(system: LQSystem, K: torch.Tensor) -> torch.Tensor:
    """True where ρ(γ𝓛_K) < 1 (mean-square stability with discount)."""
    return spectral_radius(system, K) < 1


def _require_admissible(system: LQSystem, K: torch.Tensor) -> None:
    rho = spectral_radius(system, K)
    if not (rho < 1).all():
        raise UnstableGainError(f"K is not admissible: spectral radius of γ𝓛_K is {float(rho.max()):.6g} ≥ 1")


def _solve_stein(F: torch.Tensor, Y: torch.Tensor, *, tol: float, max_iter: int) -> torch.Tensor:
    """Solve X = Y + Σ_k F_k X F_kᵀ for X (F already scaled by √γ).

    Small m: one dense solve of (I − Σ F_k⊗F_k) vec X = vec Y.  Large m: Smith doubling
    for the k = 0 factor inside a fixed point on the others (a regular splitting, which
    converges whenever the whole operator has spectral radius below one).
    """
    m = F.shape[-1]
    batch = torch.broadcast_shapes(F.shape[:-3], Y.shape[:-2])
    if m <= KRONECKER_MAX_DIM:
        T = _kronecker(F)
        eye = torch.eye(m * m, dtype=F.dtype, device=F.device)
        x = torch.linalg.solve((eye - T).expand(*batch, m * m, m * m), Y.expand(*batch, m, m).reshape(*batch, m * m))
        X = x.reshape(*batch, m, m)
        return (X + X.mT) / 2
    F0, Fn = F[..., 0, :, :], F[..., 1:, :, :]
    X = torch.zeros(*batch, m, m, dtype=F.dtype, device=F.device)
    for _ in range(max_iter):
        rhs = Y + (Fn @ X.unsqueeze(-3) @ Fn.mT).sum(-3) if Fn.shape[-3] else Y.expand(*batch, m, m)
        X_new = _smith(F0, rhs, tol=tol)
        done = ((X_new - X).norm(dim=(-2, -1)) <= tol * X_new.norm(dim=(-2, -1))).all()
        X = X_new
        if done or not Fn.shape[-3]:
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
def value_matrix(system: LQSystem, K: torch.Tensor, *, tol: float = 1e-14, max_iter: int = 10_000) -> torch.Tensor:
    """P_K solving P = Q + KᵀRK + γ𝓛_K*(P) (the generalised Lyapunov equation of DESIGN.md §2).

    Raises:
        UnstableGainError: K is not admissible.
    """
    K = _gain(system, K)
    _require_admissible(system, K)
    F = closed_loop_factors(system, K) * math.sqrt(system.gamma)
    return _solve_stein(F.mT, system.Q + K.mT @ system.R @ K, tol=tol, max_iter=max_iter)


def control_curvature(system: LQSystem, P: torch.Tensor) -> torch.Tensor:
    """M = R + γBᵀPB + γΣ_j D_jᵀ P D_j (n×n, ≻ 0): the Hessian of the cost in u."""
    B, D, g = system.B, system.D, system.gamma
    return system.R + g * B.mT @ P @ B + g * (D.mT @ P.unsqueeze(-3) @ D).sum(-3)


def noise_injection(system: LQSystem, Sigma: torch.Tensor) -> torch.Tensor:
    """c_Σ = BΣBᵀ + Σ_j D_j Σ D_jᵀ + W: the state covariance the policy's noise adds per step."""
    B, D = system.B, system.D
    c = B @ Sigma @ B.mT + (D @ Sigma.unsqueeze(-3) @ D.mT).sum(-3)
    return c + system.W if system.W is not None else c


def state_covariance(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor, *, tol: float = 1e-14,
                     max_iter: int = 10_000) -> torch.Tensor:
    """S_{K,Σ} = Σ_t γ^t E[x_t x_tᵀ], solving S = X0 + γ𝓛_K(S) + γ/(1−γ) c_Σ.

    Raises:
        UnstableGainError: K is not admissible.
    """
    K, Sigma = _gain(system, K), _covariance(system, Sigma)
    _require_admissible(system, K)
    g = system.gamma
    F = closed_loop_factors(system, K) * math.sqrt(g)
    Y = system.X0 + g / (1 - g) * noise_injection(system, Sigma)
    return _solve_stein(F, Y, tol=tol, max_iter=max_iter)


def entropy_cost(system: LQSystem, Sigma: torch.Tensor) -> torch.Tensor:
    """−τ·H(N(0, Σ)) = −(τ/2)(n + log det(2πΣ)) = E[τ log π(u|x)] (zero when τ = 0)."""
    n = system.action_dim
    if system.tau == 0:
        return torch.zeros(Sigma.shape[:-2], dtype=Sigma.dtype, device=Sigma.device)
    return -0.5 * system.tau * (n + n * math.log(2 * math.pi) + torch.logdet(Sigma))


def q_value(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor, P: torch.Tensor | None = None) -> torch.Tensor:
    """q_{K,Σ} = (tr(Σ M_K) − (τ/2)(n + log det 2πΣ) + γ tr(P_K W)) / (1 − γ)."""
    Sigma = _covariance(system, Sigma)
    P = value_matrix(system, K) if P is None else P
    M = control_curvature(system, P)
    total = _trace(Sigma @ M) + entropy_cost(system, Sigma)
    if system.W is not None:
        total = total + system.gamma * _trace(P @ system.W)
    return total / (1 - system.gamma)


def cost(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor) -> torch.Tensor:
    """f(K, Σ) = tr(P_K X0) + q_{K,Σ}; +inf where K is not admissible (never NaN)."""
    K, Sigma = _gain(system, K), _covariance(system, Sigma)
    ok = is_admissible(system, K)
    if not ok.all():
        batch = torch.broadcast_shapes(K.shape[:-2], Sigma.shape[:-2])
        out = torch.full(batch, math.inf, dtype=system.dtype, device=system.device)
        if ok.any():
            ok_b = ok.expand(batch)
            K_b, S_b = K.expand(*batch, *K.shape[-2:]), Sigma.expand(*batch, *Sigma.shape[-2:])
            out[ok_b] = cost(system, K_b[ok_b], S_b[ok_b])
        return out
    P = value_matrix(system, K)
    return _trace(P @ system.X0) + q_value(system, K, Sigma, P)


def gradient_K(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor) -> torch.Tensor:
    """∇_K f = 2 E_K S_{K,Σ}, E_K = M_K K − γBᵀP_K A (paper lemma 2.3; its E_K holds the 2)."""
    P = value_matrix(system, K)
    E = control_curvature(system, P) @ K - system.gamma * system.B.mT @ P @ system.A
    return 2 * E @ state_covariance(system, K, Sigma)


def gradient_Sigma(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor) -> torch.Tensor:
    """∇_Σ f = (M_K − (τ/2) Σ⁻¹) / (1 − γ) (symmetric)."""
    Sigma = _covariance(system, Sigma)
    M = control_curvature(system, value_matrix(system, K))
    grad = M - 0.5 * system.tau * torch.linalg.inv(Sigma) if system.tau > 0 else M
    return grad / (1 - system.gamma)


def natural_gradients(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The RPG directions of paper eqs. (4)–(5): (∇_K f · S⁻¹, Σ ∇_Σ f Σ) = (2E_K, Σ∇_Σ fΣ)."""
    P = value_matrix(system, K)
    M = control_curvature(system, P)
    E = M @ K - system.gamma * system.B.mT @ P @ system.A
    Sigma = _covariance(system, Sigma)
    grad_Sigma = (M - 0.5 * system.tau * torch.linalg.inv(Sigma) if system.tau > 0 else M) / (1 - system.gamma)
    return 2 * E, Sigma @ grad_Sigma @ Sigma


# ---------------------------------------------------------------------------------------------
# truncated (l-step) quantities by the moment recursion
def _moments(system: LQSystem, K: torch.Tensor, Sigma: torch.Tensor, horizon: int):
    """Yield (t, E[x_t x_tᵀ]) for t < horizon via E[x_{t+1}x_{t+1}ᵀ] = 𝓛_K(E[x_t x_tᵀ]) + c_Σ."""
    c = noise_injection(system, Sigma)
    X = system.X0.expand(*torch.broadcast_shapes(K.shape[:-2], Sigma.shape[:-2]), *system.X0.shape)
    for t in range(horizon):
        yield t, X
        X = closed_loop_operator(system, K, X) + c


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
def optimal_gain(system: LQSystem, P: torch.Tensor) -> torch.Tensor:
    """K(P) = γ M(P)⁻¹ BᵀPA, the greedy gain for a value matrix P (also the IPO update)."""
    return system.gamma * torch.linalg.solve(control_curvature(system, P), system.B.mT @ P @ system.A)


def riccati_map(system: LQSystem, P: torch.Tensor) -> torch.Tensor:
    """Ric(P) = Q + γAᵀPA + γΣC_iᵀPC_i − γ²AᵀPB M(P)⁻¹ BᵀPA (DESIGN.md §2, theorem 2.1)."""
    g, A, B, C = system.gamma, system.A, system.B, system.C
    BPA = B.mT @ P @ A
    out = system.Q + g * A.mT @ P @ A + g * (C.mT @ P @ C).sum(0)
    out = out - g * g * BPA.mT @ torch.linalg.solve(control_curvature(system, P), BPA)
    return (out + out.mT) / 2


def riccati_residual(system: LQSystem, P: torch.Tensor) -> float:
    """‖P − Ric(P)‖_F / max(1, ‖P‖_F)."""
    return float((P - riccati_map(system, P)).norm() / max(1.0, float(P.norm())))


def _value_iteration(system: LQSystem, tol: float, max_iter: int):
    P = torch.zeros_like(system.Q)
    for it in range(1, max_iter + 1):
        P_new = riccati_map(system, P)
        if float((P_new - P).norm()) <= tol * max(1.0, float(P_new.norm())):
            return P_new, it
        P = P_new
    raise ConvergenceError(f"value iteration did not converge in {max_iter} iterations")


def _doubling(system: LQSystem, tol: float, max_iter: int):
    """Structure-preserving doubling (Chu, Fan & Lin 2005) for the DARE of (√γA, √γB, Q̃, R̃),
    inside a fixed point on the multiplicative-noise terms Q̃ = Q + γΣC_iᵀPC_i,
    R̃ = R + γΣD_jᵀPD_j (monotone from P = 0).  Returns (P, doubling steps)."""
    g, m = system.gamma, system.state_dim
    eye = torch.eye(m, dtype=system.dtype, device=system.device)
    A0, B0 = math.sqrt(g) * system.A, math.sqrt(g) * system.B
    noisy = system.C.shape[0] + system.D.shape[0] > 0
    P, steps = torch.zeros_like(system.Q), 0
    for _ in range(max_iter):
        Qt = system.Q + g * (system.C.mT @ P @ system.C).sum(0)
        Rt = system.R + g * (system.D.mT @ P @ system.D).sum(0)
        Ak, Gk, Hk = A0, B0 @ torch.linalg.solve(Rt, B0.mT), Qt
        for _ in range(64):
            steps += 1
            Wk = eye + Gk @ Hk
            Ak_W = torch.linalg.solve(Wk, Ak)                    # (I + G H)⁻¹ A
            H_new = Hk + Ak.mT @ Hk @ Ak_W
            Gk = Gk + Ak @ torch.linalg.solve(Wk, Gk) @ Ak.mT
            Ak = Ak @ Ak_W
            H_new, Gk = (H_new + H_new.mT) / 2, (Gk + Gk.mT) / 2
            done = float((H_new - Hk).norm()) <= tol * float(H_new.norm())
            Hk = H_new
            if done:
                break
        else:
            raise ConvergenceError("structure-preserving doubling did not converge in 64 steps")
        if not noisy or float((Hk - P).norm()) <= tol * max(1.0, float(Hk.norm())):
            return Hk, steps
        P = Hk
    raise ConvergenceError(f"doubling fixed point on the noise terms did not converge in {max_iter} iterations")


def _policy_iteration(system: LQSystem, K0: torch.Tensor, tol: float, max_iter: int):
    """Hewer/Kleinman policy iteration (= IPO): P ← P_K, K ← γM(P)⁻¹BᵀPA."""
    K = K0
    P_old = None
    for it in range(1, max_iter + 1):
        P = value_matrix(system, K)
        K = optimal_gain(system, P)
        if P_old is not None and float((P - P_old).norm()) <= tol * max(1.0, float(P.norm())):
            return P, it
        P_old = P
    raise ConvergenceError(f"policy iteration did not converge in {max_iter} iterations")


def solve_riccati(system: LQSystem, *, method: str = "policy_iteration", K0: torch.Tensor | None = None,
                  tol: float = 1e-13, max_iter: int | None = None) -> RiccatiSolution:
    """Solve the generalised Riccati equation P = Ric(P) and return the optimum.

    Args:
        system: the LQ system.
        method: ``"policy_iteration"`` (Hewer/Kleinman, quadratic convergence, the default),
            ``"value_iteration"`` (P ← Ric(P) from P = 0, what the paper used) or
            ``"doubling"`` (structure-preserving doubling; scales to m = 100 and beyond).
        K0: admissible initial gain for policy iteration.  Default: K = 0 when admissible,
            else the gain of a loose doubling solve.
        tol: relative change of P at which an iteration stops.
        max_iter: iteration cap (defaults: 50, 100 000, 10 000).

    Raises:
        UnstableGainError: ``K0`` is not admissible.
        ConvergenceError: the method did not reach ``tol`` within ``max_iter``.
    """
    if method == "value_iteration":
        P, iterations = _value_iteration(system, tol, max_iter or 100_000)
    elif method == "doubling":
        P, iterations = _doubling(system, tol, max_iter or 10_000)
    elif method == "policy_iteration":
        if K0 is None:
            K0 = torch.zeros(system.action_dim, system.state_dim, dtype=system.dtype, device=system.device)
            if not bool(is_admissible(system, K0)):
                K0 = optimal_gain(system, _doubling(system, 1e-8, max_iter or 10_000)[0])
        K0 = _gain(system, K0)
        _require_admissible(system, K0)
        P, iterations = _policy_iteration(system, K0, tol, max_iter or 50)
    else:
        raise ValueError(f"method must be 'policy_iteration', 'value_iteration' or 'doubling', got {method!r}")
    P = (P + P.mT) / 2
    M = control_curvature(system, P)
    K = optimal_gain(system, P)
    Sigma = 0.5 * system.tau * torch.linalg.inv(M)
    Sigma = (Sigma + Sigma.mT) / 2
    return RiccatiSolution(P=P, K=K, Sigma=Sigma, cost=float(cost(system, K, Sigma)), residual=riccati_residual(system, P),
                           iterations=iterations, method=method)


def _trace(X: torch.Tensor) -> torch.Tensor:
    return X.diagonal(dim1=-2, dim2=-1).sum(-1)
