"""Dempster–Shafer math shared by perception and mapping.

Conventions (DESIGN.md, paper eq. 3–5 and 9–12):

- ``K`` classes. Evidence ``e >= 0`` has shape ``(..., K)``; the Dirichlet concentration is ``e + 1``.
- ``alpha`` is always the trust / discount factor in ``[0, 1]``, shape ``(...)`` (one per pixel or point)
  or a scalar.
- A BPA (mass function) over the singletons and the frame Θ is an array ``(..., K+1)``:
  ``m[..., :K]`` are the singleton masses, ``m[..., K]`` is ``u = m(Θ)``.

Every function works batched on numpy arrays and torch tensors alike and returns the same kind it was
given. The torch paths use only differentiable operations.

The additive form. With ``w_k = m_k / u`` Dempster's rule for two singleton+Θ BPAs satisfies
``1 + w12_k = (1 + w1_k)(1 + w2_k)``, so ``a_k = log(1 + m_k / u)`` adds up under fusion. A fused state
``A = Σ_s a_s`` decodes as ``m_k = expm1(A_k) / (1 + Σ_j expm1(A_j))``, ``u = 1 / (1 + Σ_j expm1(A_j))``.
Keeping also ``L = Σ_s log u_s`` gives the total non-conflict of all the pairwise fusions:
``Σ_i log(1 - C_i) = L + log(1 + Σ_j expm1(A_j))``.

Dogmatic BPAs (``u = 0``) have no additive form: :func:`to_additive` clamps ``u >= EPS_U``
(``1e-6``), which caps one source's contribution at ``a_k <= log(1 + 1/EPS_U) ≈ 13.8``.
"""

from __future__ import annotations

from typing import Any, Final, Literal

import numpy as np

#: Smallest ignorance mass a source may have in the additive form (dogmatic BPAs are clamped to it).
EPS_U: Final[float] = 1e-6

DiscountMode = Literal["scale", "shafer", "linear", "none", "global", "mask"]
DISCOUNT_MODES: Final[tuple[str, ...]] = ("scale", "shafer", "linear", "none", "global", "mask")
#: The formulas a per-pixel α can be applied with; ``global`` and ``mask`` choose α, then use one of these.
DISCOUNT_FORMULAS: Final[tuple[str, ...]] = ("scale", "shafer", "linear")

Array = Any  # numpy.ndarray or torch.Tensor


# Private interface: one set of array operations for numpy and torch ---------------------------


def _is_torch(x: Array) -> bool:
    return type(x).__module__.startswith("torch")


class _NumpyOps:
    @staticmethod
    def asarray(x: Array, like: Array) -> Array:
        return np.asarray(x, dtype=like.dtype)

    @staticmethod
    def sum(x: Array, keepdims: bool = False) -> Array:
        return x.sum(axis=-1, keepdims=keepdims)

    @staticmethod
    def amax(x: Array, keepdims: bool = False) -> Array:
        return x.max(axis=-1, keepdims=keepdims)

    @staticmethod
    def cat(xs: list[Array]) -> Array:
        return np.concatenate(xs, axis=-1)

    @staticmethod
    def where(c: Array, a: Array, b: Array) -> Array:
        return np.where(c, a, b)

    @staticmethod
    def maximum(x: Array, v: float) -> Array:
        return np.maximum(x, v)

    @staticmethod
    def minimum(x: Array, v: float) -> Array:
        return np.minimum(x, v)

    @staticmethod
    def clip(x: Array, lo: float, hi: float) -> Array:
        return np.clip(x, lo, hi)

    @staticmethod
    def full_like(x: Array, v: float) -> Array:
        return np.full_like(x, v)

    log = staticmethod(np.log)
    log1p = staticmethod(np.log1p)
    exp = staticmethod(np.exp)
    expm1 = staticmethod(np.expm1)

    @staticmethod
    def all_finite(x: Array) -> bool:
        return bool(np.isfinite(x).all())

    @staticmethod
    def min(x: Array) -> float:
        return float(x.min()) if x.size else 0.0

    @staticmethod
    def max(x: Array) -> float:
        return float(x.max()) if x.size else 0.0


class _TorchOps:
    @staticmethod
    def asarray(x: Array, like: Array) -> Array:
        import torch

        return torch.as_tensor(x, dtype=like.dtype, device=like.device)

    @staticmethod
    def sum(x: Array, keepdims: bool = False) -> Array:
        return x.sum(dim=-1, keepdim=keepdims)

    @staticmethod
    def amax(x: Array, keepdims: bool = False) -> Array:
        return x.amax(dim=-1, keepdim=keepdims)

    @staticmethod
    def cat(xs: list[Array]) -> Array:
        import torch

        return torch.cat(xs, dim=-1)

    @staticmethod
    def where(c: Array, a: Array, b: Array) -> Array:
        import torch

        return torch.where(c, a, b)

    @staticmethod
    def maximum(x: Array, v: float) -> Array:
        return x.clamp_min(v)

    @staticmethod
    def minimum(x: Array, v: float) -> Array:
        return x.clamp_max(v)

    @staticmethod
    def clip(x: Array, lo: float, hi: float) -> Array:
        return x.clamp(lo, hi)

    @staticmethod
    def full_like(x: Array, v: float) -> Array:
        import torch

        return torch.full_like(x, v)

    @staticmethod
    def log(x: Array) -> Array:
        return x.log()

    @staticmethod
    def log1p(x: Array) -> Array:
        return x.log1p()

    @staticmethod
    def exp(x: Array) -> Array:
        return x.exp()

    @staticmethod
    def expm1(x: Array) -> Array:
        return x.expm1()

    @staticmethod
    def all_finite(x: Array) -> bool:
        import torch

        return bool(torch.isfinite(x).all())

    @staticmethod
    def min(x: Array) -> float:
        return float(x.detach().min()) if x.numel() else 0.0

    @staticmethod
    def max(x: Array) -> float:
        return float(x.detach().max()) if x.numel() else 0.0


def _ops(x: Array) -> type[_NumpyOps] | type[_TorchOps]:
    return _TorchOps if _is_torch(x) else _NumpyOps


def _as_array(x: Array) -> Array:
    """Torch tensors pass through; anything else becomes a floating numpy array."""
    if _is_torch(x):
        return x if x.is_floating_point() else x.float()
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


def _check_evidence(e: Array, name: str = "evidence") -> None:
    ops = _ops(e)
    if e.ndim < 1 or e.shape[-1] < 1:
        raise ValueError(f"{name} must have shape (..., K) with K >= 1, got {tuple(e.shape)}")
    if not ops.all_finite(e):
        raise ValueError(f"{name} contains NaN or inf")
    if ops.min(e) < 0:
        raise ValueError(f"{name} must be >= 0, min is {ops.min(e):.6g}")


def _check_bpa(m: Array, name: str = "bpa", atol: float = 1e-3) -> None:
    ops = _ops(m)
    if m.ndim < 1 or m.shape[-1] < 2:
        raise ValueError(f"{name} must have shape (..., K+1) with K >= 1, got {tuple(m.shape)}")
    if not ops.all_finite(m):
        raise ValueError(f"{name} contains NaN or inf")
    if ops.min(m) < -atol:
        raise ValueError(f"{name} masses must be >= 0, min is {ops.min(m):.6g}")
    total = ops.sum(m)
    if abs(ops.max(total) - 1) > atol or abs(ops.min(total) - 1) > atol:
        raise ValueError(
            f"{name} masses must sum to 1, sums lie in [{ops.min(total):.6g}, {ops.max(total):.6g}]"
        )


def _check_alpha(alpha: Array) -> None:
    ops = _ops(alpha)
    if not ops.all_finite(alpha):
        raise ValueError("alpha contains NaN or inf")
    if ops.min(alpha) < 0 or ops.max(alpha) > 1:
        raise ValueError(
            f"alpha must lie in [0, 1], got values in [{ops.min(alpha):.6g}, {ops.max(alpha):.6g}]"
        )


# Public interface: evidence, BPAs and probabilities -----------------------------------------


def evidence_to_bpa(e: Array, *, validate: bool = True) -> Array:
    """Convert evidence to a BPA (paper eq. 3–4): ``S = Σe + K``, ``b_k = e_k / S``, ``u = K / S``.

    Args:
        e: evidence ``(..., K)``, ``>= 0``.
        validate: check that ``e`` is finite and non-negative (raises ``ValueError``).

    Returns:
        BPA ``(..., K+1)``: beliefs ``b`` then the ignorance ``u``.
    """
    e = _as_array(e)
    if validate:
        _check_evidence(e)
    ops = _ops(e)
    k = e.shape[-1]
    s = ops.sum(e, keepdims=True) + k
    return ops.cat([e / s, k / s])


def expected_probability(e: Array, *, validate: bool = True) -> Array:
    """Expected class probability under Dir(e + 1) (paper eq. 5, 12): ``p_k = (e_k + 1) / S``.

    Args:
        e: evidence ``(..., K)``, ``>= 0``.

    Returns:
        probabilities ``(..., K)`` summing to 1.
    """
    e = _as_array(e)
    if validate:
        _check_evidence(e)
    ops = _ops(e)
    return (e + 1) / (ops.sum(e, keepdims=True) + e.shape[-1])


def bpa_to_probability(m: Array) -> Array:
    """Pignistic probability of a singleton+Θ BPA: ``p_k = m_k + u / K``.

    Args:
        m: BPA ``(..., K+1)``.

    Returns:
        probabilities ``(..., K)``. For ``m = evidence_to_bpa(e)`` this equals ``expected_probability(e)``.
    """
    m = _as_array(m)
    k = m.shape[-1] - 1
    return m[..., :k] + m[..., k : k + 1] / k


def bpa_to_evidence(m: Array, *, eps_u: float = EPS_U) -> Array:
    """Invert :func:`evidence_to_bpa`: ``e_k = K · m_k / u`` (``u`` clamped to ``>= eps_u``).

    Args:
        m: BPA ``(..., K+1)``.

    Returns:
        evidence ``(..., K)``.
    """
    m = _as_array(m)
    ops = _ops(m)
    k = m.shape[-1] - 1
    return k * m[..., :k] / ops.maximum(m[..., k : k + 1], eps_u)


# Public interface: discounting ----------------------------------------------------------------


def discount(
    x: Array,
    alpha: Array | float | None = None,
    mode: str = "scale",
    *,
    kind: Literal["evidence", "bpa"] = "evidence",
    formula: str = "scale",
    noise_mask: Array | None = None,
    alpha_noisy: float = 0.1,
    alpha_clean: float = 0.9,
    validate: bool = True,
) -> Array:
    """Discount evidence or a BPA by a trust factor α (DESIGN.md "Discount modes").

    Modes:
        - ``scale`` (paper eq. 9, default): ``ê = α·e``.
        - ``shafer`` (classical Shafer discounting): ``m̂_k = α·m_k``, ``û = 1 − α(1 − u)``.
        - ``linear`` (paper eq. 8, EvSemMap's rule): ``ê = α·e + (1 − α)``.
        - ``none``: returned unchanged (``alpha`` is ignored) — ablation V1.
        - ``global``: one fixed α (a float) for every element, applied with ``formula`` — V2.
        - ``mask``: ``α = alpha_noisy`` where ``noise_mask`` else ``alpha_clean``, applied with
          ``formula`` — V3.

    Every BPA with ``u > 0`` is the BPA of some evidence (``e_k = K m_k / u``), so every mode accepts
    either kind and returns the same kind it was given.

    Args:
        x: evidence ``(..., K)`` (``kind="evidence"``) or a BPA ``(..., K+1)`` (``kind="bpa"``).
        alpha: trust in ``[0, 1]``, shape ``(...)`` matching the leading dims of ``x``, or a scalar.
            Not used by ``none`` and ``mask``.
        mode: one of :data:`DISCOUNT_MODES`.
        kind: what ``x`` holds.
        formula: the formula ``global`` and ``mask`` apply (``scale``, ``shafer`` or ``linear``).
        noise_mask: boolean ``(...)``, True = noisy; required by ``mask``.
        alpha_noisy, alpha_clean: the α values of ``mask``.
        validate: check ranges and finiteness (raises ``ValueError``).

    Returns:
        the discounted evidence ``(..., K)`` or BPA ``(..., K+1)``.
    """
    if mode not in DISCOUNT_MODES:
        raise ValueError(f"unknown discount mode {mode!r}, expected one of {DISCOUNT_MODES}")
    if kind not in ("evidence", "bpa"):
        raise ValueError(f"kind must be 'evidence' or 'bpa', got {kind!r}")
    x = _as_array(x)
    if validate:
        (_check_evidence if kind == "evidence" else _check_bpa)(x)
    if mode == "none":
        return x
    ops = _ops(x)

    # Choose α
    if mode == "mask":
        if noise_mask is None:
            raise ValueError("discount mode 'mask' needs noise_mask")
        noisy = noise_mask if _is_torch(noise_mask) else np.asarray(noise_mask, dtype=bool)
        if _is_torch(x) and not _is_torch(noisy):
            noisy = ops.asarray(noisy, x).bool()
        a = ops.where(noisy, ops.asarray(alpha_noisy, x), ops.asarray(alpha_clean, x))
        mode = formula
    elif mode == "global":
        if alpha is None or (hasattr(alpha, "ndim") and alpha.ndim > 0):
            raise ValueError("discount mode 'global' needs one scalar alpha")
        a = ops.asarray(float(alpha), x)
        mode = formula
    else:
        if alpha is None:
            raise ValueError(f"discount mode {mode!r} needs alpha")
        a = alpha if _is_torch(alpha) else ops.asarray(alpha, x)
    if mode not in DISCOUNT_FORMULAS:
        raise ValueError(f"unknown discount formula {mode!r}, expected one of {DISCOUNT_FORMULAS}")
    if validate:
        _check_alpha(a)
    a = a[..., None] if a.ndim else a

    # Apply it
    if mode == "shafer":
        m = evidence_to_bpa(x, validate=False) if kind == "evidence" else x
        k = m.shape[-1] - 1
        out = ops.cat([a * m[..., :k], 1 - a * (1 - m[..., k : k + 1])])
        return bpa_to_evidence(out) if kind == "evidence" else out
    e = x if kind == "evidence" else bpa_to_evidence(x)
    e_hat = a * e if mode == "scale" else a * e + (1 - a)
    return e_hat if kind == "evidence" else evidence_to_bpa(e_hat, validate=False)


# Public interface: Dempster's rule -------------------------------------------------------------


def dempster_combine(m1: Array, m2: Array) -> tuple[Array, Array]:
    """Dempster's rule for two singleton+Θ BPAs.

    ``C = Σ_{i≠j} m1_i m2_j``; ``m12_k ∝ m1_k m2_k + m1_k u2 + u1 m2_k``; ``u12 ∝ u1 u2``. The result is
    normalised by the sum of these numerators (never by ``1 − C`` computed as a difference). Where
    the two sources are in total conflict (both dogmatic and disjoint, numerators all zero) the result
    is the vacuous BPA (``u = 1``) and the conflict is 1.

    Args:
        m1, m2: BPAs ``(..., K+1)`` (broadcastable).

    Returns:
        ``(m12, conflict)``: the combined BPA ``(..., K+1)`` and the conflict mass ``C`` ``(...)``.
    """
    m1, m2 = _as_array(m1), _as_array(m2)
    if m1.shape[-1] != m2.shape[-1]:
        raise ValueError(f"BPAs disagree on K+1: {m1.shape[-1]} vs {m2.shape[-1]}")
    ops = _ops(m1)
    k = m1.shape[-1] - 1
    b1, u1 = m1[..., :k], m1[..., k : k + 1]
    b2, u2 = m2[..., :k], m2[..., k : k + 1]
    num = ops.cat([b1 * b2 + b1 * u2 + u1 * b2, u1 * u2])
    z = ops.sum(num, keepdims=True)
    total = z <= 0
    vacuous = ops.cat([ops.full_like(b1 * b2, 0.0), ops.full_like(u1 * u2, 1.0)])
    m12 = ops.where(total, vacuous, num / ops.where(total, ops.full_like(z, 1.0), z))
    conflict = ops.clip(pairwise_conflict(b1, b2), 0.0, 1.0)
    return m12, conflict


def pairwise_conflict(b1: Array, b2: Array) -> Array:
    """The paper's conflict mass ``K_v = Σ_i Σ_j [i ≠ j] b1_i b2_j`` (§3.4, conflict loss).

    Computed as ``(Σ b1)(Σ b2) − Σ b1_i b2_i``, differentiable in both arguments.

    Args:
        b1, b2: singleton beliefs ``(..., K)`` (the first K entries of a BPA), broadcastable.

    Returns:
        conflict ``(...)`` in ``[0, 1]`` for beliefs of valid BPAs.
    """
    b1, b2 = _as_array(b1), _as_array(b2)
    ops = _ops(b1)
    return ops.sum(b1) * ops.sum(b2) - ops.sum(b1 * b2)


# Public interface: the additive form -------------------------------------------------------------


def to_additive(m: Array, *, eps_u: float = EPS_U) -> Array:
    """Encode a BPA as its additive vector ``a_k = log(1 + m_k / u)`` (``u`` clamped ``>= eps_u``).

    Dempster fusion of any number of sources is the plain sum of their a-vectors.

    Args:
        m: BPA ``(..., K+1)``.

    Returns:
        ``a`` ``(..., K)``, ``>= 0``.
    """
    m = _as_array(m)
    ops = _ops(m)
    k = m.shape[-1] - 1
    return ops.log1p(ops.maximum(m[..., :k], 0.0) / ops.maximum(m[..., k : k + 1], eps_u))


def log_ignorance(m: Array, *, eps_u: float = EPS_U) -> Array:
    """``log u`` of the BPA that :func:`to_additive` actually encodes (``u`` clamped, renormalised).

    Summed over sources it is the ``L`` of the fused state (see :func:`fused_conflict`).

    Args:
        m: BPA ``(..., K+1)``.

    Returns:
        ``log u`` ``(...)``, ``<= 0``.
    """
    m = _as_array(m)
    ops = _ops(m)
    k = m.shape[-1] - 1
    u = ops.maximum(m[..., k], eps_u)
    return ops.log(u) - ops.log(ops.sum(ops.maximum(m[..., :k], 0.0)) + u)


def log_normaliser(a: Array) -> Array:
    """``D = log(1 + Σ_j expm1(A_j))`` of an additive state, overflow-safe for any ``A >= 0``.

    With ``c = max(0, max_j A_j)``: ``D = c + log(e^{-c} + Σ_j e^{A_j − c} · (−expm1(−A_j)))``,
    where every exponential is ``<= 1``. Decoded ignorance is ``u = exp(−D)``.

    Args:
        a: additive state ``(..., K)``.

    Returns:
        ``D`` ``(...)``, ``>= 0``.
    """
    a = _as_array(a)
    ops = _ops(a)
    c = ops.maximum(ops.amax(a, keepdims=True), 0.0)
    inner = ops.exp(-c[..., 0]) + ops.sum(ops.exp(a - c) * -ops.expm1(-a))
    return c[..., 0] + ops.log(inner)


def from_additive(a: Array) -> Array:
    """Decode an additive state to its BPA: ``m_k = expm1(A_k) / (1 + Σ_j expm1(A_j))``, ``u = 1 / (…)``.

    Overflow-safe (log-sum-exp); finite in float32 for ``A_k`` up to ~1e38.

    Args:
        a: additive state ``(..., K)``, ``>= 0``.

    Returns:
        BPA ``(..., K+1)``.
    """
    a = _as_array(a)
    ops = _ops(a)
    d = log_normaliser(a)[..., None]
    b = ops.exp(a - d) * -ops.expm1(-a)
    return ops.cat([b, ops.exp(-d)])


def log_nonconflict(a: Array, log_u_sum: Array) -> Array:
    """``Σ_i log(1 − C_i) = L + D``: the log of the total non-conflict of the fusions behind a state.

    Exact for any fusion order; use it instead of ``log(1 − total)``, which loses all precision once
    the total conflict is close to 1.

    Args:
        a: additive state ``(..., K)``.
        log_u_sum: ``L = Σ_s log u_s`` ``(...)`` (sum of :func:`log_ignorance`).

    Returns:
        ``(...)``, ``<= 0``.
    """
    a = _as_array(a)
    ops = _ops(a)
    return ops.minimum(ops.asarray(log_u_sum, a) + log_normaliser(a), 0.0)


def fused_conflict(a: Array, log_u_sum: Array, n_obs: Array) -> tuple[Array, Array]:
    """Mean and total conflict of a fused state from its additive form alone.

    With ``Σ_i log(1 − C_i)`` over the ``n_obs − 1`` pairwise fusions from :func:`log_nonconflict`,
    the mean conflict per fusion (geometric) is ``K̄ = 1 − exp(Σ log(1 − C_i) / (n_obs − 1))`` and the
    total conflict is ``1 − exp(Σ log(1 − C_i))``. Both are 0 where ``n_obs <= 1``.

    Args:
        a: additive state ``(..., K)``.
        log_u_sum: ``L = Σ_s log u_s`` ``(...)``.
        n_obs: number of fused sources ``(...)``.

    Returns:
        ``(mean_conflict, total_conflict)``, each ``(...)`` in ``[0, 1]``.
    """
    a = _as_array(a)
    ops = _ops(a)
    log_nc = log_nonconflict(a, log_u_sum)
    n = ops.asarray(n_obs, a)
    several = n > 1
    mean = -ops.expm1(log_nc / ops.where(several, n - 1, ops.full_like(n, 1.0)))
    total = -ops.expm1(log_nc)
    zero = ops.full_like(mean, 0.0)
    return ops.where(several, mean, zero), ops.where(several, total, zero)
