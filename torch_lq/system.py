"""The discounted LQ system with multiplicative noise and its validation (docs/theory.md §1).

    x_{t+1} = A x_t + B u_t + Σ_i C_i x_t w^x_{t,i} + Σ_j D_j u_t w^u_{t,j} + W^{1/2} e_t

with independent, zero-mean, unit-variance white noises, stage cost
xᵀQx + uᵀRu + τ log π(u|x), discount γ and initial second moment X0 = E[x0 x0ᵀ].
"""
from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from torch_lq.linalg import operator_radius

__all__ = ["LQSystem"]

_KEYS = ("A", "B", "C", "D", "W", "Q", "R", "X0", "gamma", "tau")
_REQUIRED = ("A", "B", "Q", "R", "gamma")
#: asymmetry allowed, relative to the largest entry: max|X − Xᵀ| ≤ _SYM_RTOL · max|X|
_SYM_RTOL = 1e-8
#: negative eigenvalues allowed in a PSD matrix, relative to its largest |eigenvalue| (float64)
_PSD_RTOL = 1e-10


def _as_tensor(name: str, value: Any, dtype: torch.dtype, device: torch.device | None = None) -> torch.Tensor:
    """Convert ``value`` to a real floating tensor, rejecting complex and non-numeric input.

    Raises:
        TypeError: ``value`` is complex, boolean or not numeric (strings, None, mappings).
        ValueError: ``value`` is a ragged nested list (not a rectangular array).
    """
    if isinstance(value, torch.Tensor):
        tensor = value
    else:
        if isinstance(value, (str, bytes)) or value is None:
            raise TypeError(f"{name} must be a real numeric array, got {type(value).__name__}")
        try:  # via numpy, so that Python floats stay float64 (torch.as_tensor would make float32)
            array = np.array(value)
        except ValueError as err:
            raise ValueError(f"{name} must be a rectangular numeric array (nested lists of equal length): "
                             f"{err}") from None
        if array.dtype.kind == "c":
            raise TypeError(f"{name} must be real, got complex entries")
        if array.dtype.kind not in "fiu":
            raise TypeError(f"{name} must be a real numeric array, got entries of type {array.dtype}")
        tensor = torch.from_numpy(array)
    if tensor.is_complex():
        raise TypeError(f"{name} must be real, got a complex tensor")
    if tensor.dtype == torch.bool or not (tensor.is_floating_point() or tensor.dtype in _INT_DTYPES):
        raise TypeError(f"{name} must be a real numeric array, got dtype {tensor.dtype}")
    return tensor.to(device=device, dtype=dtype)


_INT_DTYPES = (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)


def _check_matrix(name: str, value: torch.Tensor, shape: tuple[int, ...], expected: str) -> None:
    """Shape and finiteness of one parameter; ``expected`` is the human-readable shape."""
    if tuple(value.shape) != shape:
        raise ValueError(f"{name} must have shape {expected} = {shape}, got {tuple(value.shape)}")
    if not torch.isfinite(value).all():
        raise ValueError(f"{name} must be finite, got NaN or Inf entries")


def _noise_stack(name: str, value: Any, mat_shape: tuple[int, int], expected: str,
                 dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """A stack of noise matrices [k, *mat_shape]; None or an empty list gives k = 0."""
    if value is None:
        return torch.zeros(0, *mat_shape, dtype=dtype, device=device)
    tensor = _as_tensor(name, value, dtype, device)
    if tensor.numel() == 0:
        return torch.zeros(0, *mat_shape, dtype=dtype, device=device)
    if tensor.ndim != 3 or tuple(tensor.shape[1:]) != mat_shape:
        raise ValueError(f"{name} must be a list of matrices of shape {expected} = (k, {mat_shape[0]}, "
                         f"{mat_shape[1]}), got {tuple(tensor.shape)}")
    _check_matrix(name, tensor, tuple(tensor.shape), expected)
    return tensor


def _check_symmetric(name: str, value: torch.Tensor) -> None:
    """Symmetry judged relative to the matrix's scale (as scipy does)."""
    scale = value.abs().max().clamp_min(torch.finfo(value.dtype).tiny)
    asym = (value - value.mT).abs().max()
    if asym > _SYM_RTOL * scale:
        raise ValueError(f"{name} must be symmetric, got max |{name} - {name}ᵀ| / max|{name}| = "
                         f"{float(asym / scale):.3g} > {_SYM_RTOL:g}")


def _check_definite(name: str, value: torch.Tensor, *, strict: bool) -> None:
    """Positive semidefinite (``strict=False``) or positive definite, relative to the scale.

    PSD allows eigenvalues down to −rtol·max|λ|; PD requires λ_min > rtol·max|λ| (a matrix whose
    smallest eigenvalue is at rounding level cannot be told apart from a singular one).  rtol is
    ``_PSD_RTOL`` in float64 and grows with the machine epsilon of a lower precision.
    """
    eig = torch.linalg.eigvalsh(value.double())
    scale = float(eig.abs().max())
    rtol = max(_PSD_RTOL, 1000 * torch.finfo(value.dtype).eps)
    smallest = float(eig.min())
    if strict and not smallest > rtol * scale:
        raise ValueError(f"{name} must be positive definite, got smallest eigenvalue {smallest:.3g} "
                         f"(largest |eigenvalue| {scale:.3g})")
    if not strict and smallest < -rtol * scale:
        raise ValueError(f"{name} must be positive semidefinite, got smallest eigenvalue {smallest:.3g} "
                         f"(largest |eigenvalue| {scale:.3g})")


def _check_float_dtype(dtype: Any) -> torch.dtype:
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    return dtype


class LQSystem:
    """A discounted, entropy-regularised LQ problem with multiplicative noise (docs/theory.md §1).

    Args:
        A: state matrix, m×m (m ≥ 1).
        B: input matrix, m×n (n ≥ 1).
        Q: state cost, m×m, symmetric ⪰ 0.
        R: input cost, n×n, symmetric ≻ 0.
        gamma: discount factor in (0, 1).
        tau: entropy temperature ≥ 0.
        C: state-multiplicative noise matrices, p×m×m (p may be 0; None means p = 0).
        D: input-multiplicative noise matrices, q×m×n (q may be 0; None means q = 0).
        W: optional additive noise covariance, m×m, symmetric ⪰ 0 (None: no additive noise).
        X0: initial second moment E[x0 x0ᵀ], m×m, symmetric ⪰ 0 (default I).
        dtype: floating dtype of the stored tensors (default float64).

    All matrices live on the device of ``A``.  Symmetry is judged relative to each matrix's
    largest entry, definiteness relative to its largest eigenvalue; the stored Q, R, W, X0 are
    the symmetric parts of the inputs.

    Raises:
        ValueError: a shape, finiteness, symmetry or definiteness check failed, or gamma / tau
            is out of range; the message names the parameter and what was expected.
        TypeError: an input was complex, boolean or not numeric.

    Examples:
        >>> sys = LQSystem.paper()
        >>> sys.state_dim, sys.action_dim
        (1, 3)
        >>> LQSystem(A=[[0.9]], B=[[1.0]], Q=[[1.0]], R=[[1.0]], gamma=0.9).C.shape
        torch.Size([0, 1, 1])
    """

    def __init__(self, A, B, Q, R, gamma, tau=0.0, *, C=None, D=None, W=None, X0=None,
                 dtype: torch.dtype = torch.float64) -> None:
        dtype = _check_float_dtype(dtype)
        A = _as_tensor("A", A, dtype)
        device = A.device
        if A.ndim != 2 or A.shape[0] == 0:
            raise ValueError(f"A must be a 2-d m×m matrix with m ≥ 1, got ndim={A.ndim} and shape {tuple(A.shape)}")
        m = A.shape[0]
        _check_matrix("A", A, (m, m), "(m, m)")
        B = _as_tensor("B", B, dtype, device)
        if B.ndim != 2 or B.shape[0] != m:
            raise ValueError(f"B must have shape (m, n) = ({m}, n), got {tuple(B.shape)}")
        n = B.shape[1]
        if n == 0:
            raise ValueError(f"B must have at least one column (n ≥ 1), got shape ({m}, 0)")
        _check_matrix("B", B, (m, n), "(m, n)")
        C = _noise_stack("C", C, (m, m), "(p, m, m)", dtype, device)
        D = _noise_stack("D", D, (m, n), "(q, m, n)", dtype, device)
        Q = _as_tensor("Q", Q, dtype, device)
        _check_matrix("Q", Q, (m, m), "(m, m)")
        R = _as_tensor("R", R, dtype, device)
        _check_matrix("R", R, (n, n), "(n, n)")
        X0 = torch.eye(m, dtype=dtype, device=device) if X0 is None else _as_tensor("X0", X0, dtype, device)
        _check_matrix("X0", X0, (m, m), "(m, m)")
        if W is not None:
            W = _as_tensor("W", W, dtype, device)
            _check_matrix("W", W, (m, m), "(m, m)")
        for name, mat in (("Q", Q), ("R", R), ("X0", X0), ("W", W)):
            if mat is not None:
                _check_symmetric(name, mat)
        _check_definite("Q", Q, strict=False)
        _check_definite("R", R, strict=True)
        _check_definite("X0", X0, strict=False)
        if W is not None:
            _check_definite("W", W, strict=False)
        gamma = self._scalar("gamma", gamma)
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma must lie in the open interval (0, 1), got {gamma}")
        tau = self._scalar("tau", tau)
        if tau < 0.0:
            raise ValueError(f"tau must be ≥ 0, got {tau}")
        self.A, self.B, self.C, self.D = A, B, C, D
        self.Q, self.R, self.X0 = (Q + Q.mT) / 2, (R + R.mT) / 2, (X0 + X0.mT) / 2
        self.W = None if W is None else (W + W.mT) / 2
        self.gamma, self.tau = gamma, tau

    @staticmethod
    def _scalar(name: str, value: Any) -> float:
        """A finite real Python float; TypeError for bool, complex, strings and non-scalars."""
        if isinstance(value, (bool, complex, str, bytes, np.bool_)) or value is None:
            raise TypeError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
        if isinstance(value, torch.Tensor):
            if value.numel() != 1 or value.is_complex() or value.dtype == torch.bool:
                raise TypeError(f"{name} must be a real scalar, got a {value.dtype} tensor of shape "
                                f"{tuple(value.shape)}")
            value = value.item()
        if isinstance(value, np.ndarray) and value.dtype.kind == "c":
            raise TypeError(f"{name} must be a real number, got a complex array")
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise TypeError(f"{name} must be a real number, got {type(value).__name__} {value!r}") from None
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
        return value

    # ------------------------------------------------------------------ shape and device
    @property
    def state_dim(self) -> int:
        """m, the dimension of x."""
        return self.A.shape[0]

    @property
    def action_dim(self) -> int:
        """n, the dimension of u."""
        return self.B.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        return self.A.dtype

    @property
    def device(self) -> torch.device:
        return self.A.device

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "LQSystem":
        """A copy with every matrix on ``device`` and of ``dtype`` (each kept when None)."""
        if dtype is not None:
            _check_float_dtype(dtype)
        new = object.__new__(LQSystem)
        for name in ("A", "B", "C", "D", "W", "Q", "R", "X0"):
            value = getattr(self, name)
            setattr(new, name, None if value is None else value.to(device=device, dtype=dtype))
        new.gamma, new.tau = self.gamma, self.tau
        return new

    def replace(self, **changes: Any) -> "LQSystem":
        """A validated copy with some parameters changed, e.g. ``sys.replace(tau=0.0)``."""
        unknown = set(changes) - set(_KEYS)
        if unknown:
            raise ValueError(f"unknown LQSystem parameter(s) {sorted(unknown)}; expected some of {list(_KEYS)}")
        params = self.to_dict(as_lists=False)
        params.update(changes)
        return LQSystem(**params, dtype=self.dtype).to(self.device)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_paper_form(cls, A, B, C, D, Q, R, gamma, tau, X0=1.0, *, dtype=torch.float64) -> "LQSystem":
        """The paper's scalar-state form (its eq. (1)): x' = Ax + Bu + C x w + uᵀ D w^u.

        ``A, C, Q, X0`` are scalars, ``B`` has n entries and ``D`` is the n×n matrix of the
        paper's noise term uᵀ D w^u with w^u ∈ R^n.  Channel j of that term is
        (column j of D)ᵀ u w^u_j, so D_j = (D[:, j])ᵀ (a 1×n matrix) and Σ_j D_jᵀD_j = D Dᵀ
        (docs/theory.md §1; the paper writes DᵀD, equal for its symmetric D).
        """
        B = _as_tensor("B", B, dtype).reshape(1, -1)
        n = B.shape[1]
        D = _as_tensor("D", D, dtype)
        if D.shape != (n, n):
            raise ValueError(f"D must have shape (n, n) = ({n}, {n}) in the paper form, got {tuple(D.shape)}")
        scalars = {name: _as_tensor(name, value, dtype) for name, value in (("A", A), ("C", C), ("Q", Q), ("X0", X0))}
        for name, value in scalars.items():
            if value.numel() != 1:
                raise ValueError(f"{name} must be a scalar in the paper form, got shape {tuple(value.shape)}")
        return cls(A=scalars["A"].reshape(1, 1), B=B, C=scalars["C"].reshape(1, 1, 1), D=D.mT.reshape(n, 1, n),
                   Q=scalars["Q"].reshape(1, 1), R=R, gamma=gamma, tau=tau, X0=scalars["X0"].reshape(1, 1),
                   dtype=dtype)

    @classmethod
    def paper(cls, *, dtype: torch.dtype = torch.float64) -> "LQSystem":
        """The scalar-state system of the paper's section 6 (x0 ~ N(0, 1), so X0 = 1)."""
        D = [[0.05, 0.13, 0.12], [0.13, 0.07, 0.10], [0.12, 0.10, 0.03]]
        return cls.from_paper_form(A=0.7, B=[0.1, 0.2, 0.3], C=0.03, D=D, Q=0.5, R=torch.eye(3),
                                   gamma=0.5, tau=0.1, X0=1.0, dtype=dtype)

    @classmethod
    def random(cls, state_dim: int, action_dim: int, *, generator: torch.Generator, state_noise: int = 1,
               input_noise: int = 1, additive: bool = True, gamma: float = 0.9, tau: float = 0.1,
               noise_scale: float = 0.1, target_radius: float = 0.95, dtype=torch.float64) -> "LQSystem":
        """A random system whose zero gain is mean-square stable: ρ(γ𝓛_0) = ``target_radius``².

        A and C are drawn, then scaled together by the one factor s that gives
        ρ(γ s²(A⊗A + Σ C_i⊗C_i)) = target_radius² (the operator is homogeneous of degree 2 in s).
        Handy for tests and benchmarks; every draw comes from ``generator``.
        """

        m, n = state_dim, action_dim
        g = dict(generator=generator, dtype=torch.float64)
        A = torch.randn(m, m, **g) / math.sqrt(m)
        B = torch.randn(m, n, **g) / math.sqrt(m)
        C = noise_scale * torch.randn(state_noise, m, m, **g) / math.sqrt(m)
        D = noise_scale * torch.randn(input_noise, m, n, **g) / math.sqrt(m)
        rho = float(operator_radius(torch.cat([A.unsqueeze(0), C]))) * gamma
        scale = target_radius / math.sqrt(rho)
        A, C = scale * A, scale * C
        Mq = torch.randn(m, m, **g)
        Q = Mq @ Mq.mT / m + 0.1 * torch.eye(m, dtype=torch.float64)
        Mr = torch.randn(n, n, **g)
        R = Mr @ Mr.mT / n + 0.5 * torch.eye(n, dtype=torch.float64)
        W = None
        if additive:
            Mw = torch.randn(m, m, **g)
            W = 0.1 * Mw @ Mw.mT / m
        return cls(A=A, B=B, C=C, D=D, Q=Q, R=R, W=W, gamma=gamma, tau=tau, dtype=dtype)

    @classmethod
    def from_dict(cls, params: Mapping[str, Any], *, source: str = "the dict", dtype=torch.float64) -> "LQSystem":
        """Build from a mapping with exactly the keys A, B, C, D, W, Q, R, X0, gamma, tau
        (C, D, W, X0 optional; tau defaults to 0).  ``source`` names the origin in errors."""
        if not isinstance(params, Mapping):
            raise ValueError(f"{source} must hold a table/object of system parameters, got {type(params).__name__}")
        unknown = [k for k in params if k not in _KEYS]
        if unknown:
            raise ValueError(f"unknown key {unknown[0]!r} in {source}; allowed keys are {', '.join(_KEYS)}")
        missing = [k for k in _REQUIRED if params.get(k) is None]
        if missing:
            raise ValueError(f"missing key {missing[0]!r} in {source}; required keys are {', '.join(_REQUIRED)}")
        kwargs = {k: v for k, v in params.items() if v is not None}
        return cls(**kwargs, dtype=dtype)

    @classmethod
    def load(cls, path: str | Path, *, dtype=torch.float64) -> "LQSystem":
        """Read a ``.json`` or ``.toml`` file written by :meth:`save` or by hand."""
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in (".json", ".toml"):
            raise ValueError(f"system file {str(path)!r} must end in .json or .toml")
        try:
            text = path.read_text()
        except OSError as err:
            raise ValueError(f"cannot read system file {str(path)!r}: {err.strerror}") from None
        try:
            params = tomllib.loads(text) if suffix == ".toml" else json.loads(text)
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as err:
            raise ValueError(f"system file {str(path)!r} is not valid {suffix[1:].upper()}: {err}") from None
        return cls.from_dict(params, source=f"file {str(path)!r}", dtype=dtype)

    def to_dict(self, *, as_lists: bool = True) -> dict[str, Any]:
        """Parameters as a dict (nested lists when ``as_lists``); empty C, D and absent W are left out."""
        out: dict[str, Any] = {}
        for name in ("A", "B", "C", "D", "W", "Q", "R", "X0"):
            value = getattr(self, name)
            if value is None or (name in ("C", "D") and value.shape[0] == 0):
                continue
            out[name] = value.detach().cpu().double().tolist() if as_lists else value
        out["gamma"], out["tau"] = self.gamma, self.tau
        return out

    def save(self, path: str | Path) -> None:
        """Write a ``.json`` or ``.toml`` file that :meth:`load` reads back exactly."""
        path = Path(path)
        data = self.to_dict()
        if path.suffix.lower() == ".json":
            path.write_text(json.dumps(data, indent=1))
        elif path.suffix.lower() == ".toml":
            path.write_text(_to_toml(data))
        else:
            raise ValueError(f"system file {str(path)!r} must end in .json or .toml")

    def __repr__(self) -> str:
        return (f"LQSystem(state_dim={self.state_dim}, action_dim={self.action_dim}, "
                f"state_noise={self.C.shape[0]}, input_noise={self.D.shape[0]}, additive={self.W is not None}, "
                f"gamma={self.gamma}, tau={self.tau}, dtype={self.dtype})")


def _to_toml(data: Mapping[str, Any]) -> str:
    """Minimal TOML writer for numbers and nested lists of numbers (all this file format needs)."""
    def fmt(value):
        if isinstance(value, list):
            return "[" + ", ".join(fmt(v) for v in value) + "]"
        return repr(float(value))
    return "".join(f"{key} = {fmt(value)}\n" for key, value in data.items())
