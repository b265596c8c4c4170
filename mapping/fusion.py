"""Fusion rules: each encodes one observation as an additive state vector and decodes fused sums.

The additive rules share the map's engine (encode → scatter-add → decode), so a map's whole state
is a sum: fusion order does not matter and maps of the same place merge by adding their states.

- ``dempster`` (default): Dempster's rule in its exact additive form (see ``mapping.ds``); state
  ``[a_1..a_K, log u]`` (K+1); decodes masses, ignorance and the mean conflict per fusion.
- ``cautious``: Denœux's normalised cautious rule, which does not count a repeated view of one
  network as new evidence. A BPA on the singletons and Θ is the Dempster combination of simple
  support functions ``{k}^{w_k}`` with ``w_k = u / (m_k + u)``, i.e. ``a_k = −log w_k =
  log(1 + m_k/u)``, the same ``a`` as Dempster's additive form. The cautious rule takes the
  smallest weight per class, so the fused ``a`` is the per-class *maximum* over the sources:
  exact, idempotent (a source fused with itself is unchanged), commutative, associative, so maps
  merge exactly by a per-class max. State ``[max a (K), Σ a (K), Σ log u]`` (2K+1): the masses
  decode from the max; the Dempster sums are kept so that the conflict between the views keeps
  its Dempster meaning (how much the views contradicted each other).
- ``cumulative``: Dirichlet evidence sum (EvSemMap / BKI without a kernel); state ``Σ e`` (K);
  ``p = (E + 1) / (ΣE + K)``, ``u = K / (ΣE + K)``.
- ``bayes``: sum of log-probabilities with a uniform prior (SemanticFusion / Kimera); state
  ``Σ log p`` (K); ``p = softmax``.
- ``vote``: argmax counts; state one-hot counts (K); ``p = counts / n``.
- ``recursive``: the paper's §3.5 update ``m ← α·m + (1 − α)·(m ⊕ o)``, applied by ``VoxelMap``
  once per frame; state ``[m_1..m_K, u, Σ log(1 − C)]`` (K+2). It is *not* additive: the result
  depends on the order of the frames and such maps cannot be merged.

Conflict is a Dempster–Shafer quantity and ignorance an evidential one: rules that have no such
notion decode them as NaN rather than inventing a value.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from . import ds

FUSION_RULES: Final[tuple[str, ...]] = ("dempster", "cautious", "cumulative", "bayes", "vote", "recursive")
#: Probabilities are clamped to at least this before ``log`` in the ``bayes`` rule.
BAYES_EPS: Final[float] = 1e-6


@dataclass(frozen=True)
class Decoded:
    """Decoded per-voxel quantities (M voxels, K classes).

    Attributes:
        probs: expected class probabilities ``(M, K)``.
        masses: singleton belief masses ``(M, K)`` (equal to ``probs`` for non-evidential rules).
        ignorance: ignorance ``u = m(Θ)`` ``(M,)`` (NaN for ``bayes`` and ``vote``);
            ``uncertainty`` is its deprecated name.
        conflict: mean conflict per fusion ``(M,)`` (NaN for non-Dempster rules).
        total_conflict: ``1 − Π(1 − C_i)`` ``(M,)`` (NaN for non-Dempster rules).
        labels: argmax class ``(M,)`` int32.
        belief: mass (or probability) of that class ``(M,)``.
    """

    probs: npt.NDArray[np.float32]
    masses: npt.NDArray[np.float32]
    ignorance: npt.NDArray[np.float32]
    conflict: npt.NDArray[np.float32]
    total_conflict: npt.NDArray[np.float32]
    labels: npt.NDArray[np.int32]
    belief: npt.NDArray[np.float32]

    @property
    def uncertainty(self) -> npt.NDArray[np.float32]:
        """Deprecated name of :attr:`ignorance` (kept for one release)."""
        import warnings

        warnings.warn(
            "Decoded.uncertainty is now Decoded.ignorance", DeprecationWarning, stacklevel=2
        )
        return self.ignorance


def state_dim(rule: str, num_classes: int) -> int:
    """Length of a rule's additive state vector."""
    check_rule(rule)
    return {"dempster": num_classes + 1, "cautious": 2 * num_classes + 1,
            "recursive": num_classes + 2}.get(rule, num_classes)


def max_columns(rule: str, num_classes: int) -> slice | None:
    """The state columns a rule combines by maximum instead of by sum (``cautious``: its first
    ``K``), or None when every column is summed."""
    return slice(0, num_classes) if rule == "cautious" else None


def combine_into(rule: str, num_classes: int, state: np.ndarray, slots: np.ndarray,
                 inc: np.ndarray) -> None:  # fmt: skip
    """``state[slots] ⊕= inc`` under the rule's combination (sum, and a max on the columns of
    :func:`max_columns`); ``slots`` must be unique."""
    cols = max_columns(rule, num_classes)
    if cols is None:
        state[slots] += inc
        return
    cur = state[slots]
    cur[:, cols] = np.maximum(cur[:, cols], inc[:, cols])
    rest = np.ones(state.shape[1], bool)
    rest[cols] = False
    cur[:, rest] += inc[:, rest]
    state[slots] = cur


def cautious_increments(dempster: np.ndarray) -> npt.NDArray[np.float32]:
    """The cautious rule's increments ``(G, 2K+1)`` from Dempster's ``[a (K), log u]`` ``(G, K+1)``:
    ``a`` for the max columns, then Dempster's own state."""
    k = dempster.shape[1] - 1
    return np.concatenate([dempster[:, :k], dempster], axis=1)


def check_rule(rule: str) -> None:
    """Raise ``ValueError`` for an unknown rule name."""
    if rule not in FUSION_RULES:
        raise ValueError(f"unknown fusion rule {rule!r}, expected one of {FUSION_RULES}")


def encode(rule: str, bpa: npt.NDArray[np.floating]) -> npt.NDArray[np.float32]:
    """Additive state increments ``(G, D)`` float32 of ``G`` observations ``bpa (G, K+1)``."""
    m = np.asarray(bpa, dtype=np.float32)
    k = m.shape[-1] - 1
    if rule == "dempster":  # ds.to_additive and ds.log_ignorance, in place (no temporaries)
        out = np.empty((m.shape[0], k + 1), dtype=np.float32)
        a = out[:, :k]
        u = np.maximum(m[:, k], np.float32(ds.EPS_U))
        np.maximum(m[:, :k], np.float32(0.0), out=a)
        total = a.sum(axis=1)
        total += u
        a /= u[:, None]
        np.log1p(a, out=a)
        np.log(u / total, out=out[:, k])
        return out
    if rule == "cautious":
        return cautious_increments(encode("dempster", m))
    if rule == "cumulative":
        return ds.bpa_to_evidence(m).astype(np.float32)
    if rule == "bayes":
        return np.log(np.maximum(ds.bpa_to_probability(m), BAYES_EPS)).astype(np.float32)
    if rule == "vote":
        out = np.zeros((m.shape[0], k), dtype=np.float32)
        out[np.arange(m.shape[0]), m[:, :k].argmax(axis=1)] = 1.0
        return out
    if rule == "recursive":
        raise ValueError(
            "the recursive rule has no additive encoding (VoxelMap updates it per frame)"
        )
    check_rule(rule)
    raise AssertionError  # unreachable


def decode(rule: str, state: npt.NDArray[np.floating], n_obs: npt.NDArray[np.integer]) -> Decoded:
    """Decode fused states ``(M, D)`` with their observation counts ``(M,)``."""
    s = np.asarray(state, dtype=np.float32)
    m_count = s.shape[0]
    nan = np.full(m_count, np.nan, dtype=np.float32)
    if rule in ("dempster", "cautious"):
        k = s.shape[1] - 1 if rule == "dempster" else (s.shape[1] - 1) // 2
        a = s[:, :k]
        m = ds.from_additive(a)
        masses, u = m[:, :k], m[:, k]
        probs = masses + u[:, None] / k
        a_sum = s[:, -k - 1 : -1]  # Dempster's sums (the same columns as ``a`` for dempster)
        mean_c, total_c = ds.fused_conflict(a_sum, s[:, -1], np.asarray(n_obs, dtype=np.float32))
        conflict, total = mean_c.astype(np.float32), total_c.astype(np.float32)
    elif rule == "cumulative":
        k = s.shape[1]
        strength = s.sum(axis=1, keepdims=True) + k
        masses = s / strength
        probs = (s + 1) / strength
        u = (k / strength[:, 0]).astype(np.float32)
        conflict = total = nan
    elif rule == "bayes":
        z = s - s.max(axis=1, keepdims=True)
        e = np.exp(z)
        probs = masses = e / e.sum(axis=1, keepdims=True)
        u = conflict = total = nan
    elif rule == "vote":
        n = np.maximum(s.sum(axis=1, keepdims=True), 1)
        probs = masses = s / n
        u = conflict = total = nan
    elif rule == "recursive":
        k = s.shape[1] - 2
        masses, u = s[:, :k], s[:, k]
        probs = masses + u[:, None] / k
        log_nc = s[:, k + 1].astype(np.float64)
        fusions = np.maximum(np.asarray(n_obs, np.float64) - 1, 1)
        conflict = np.where(np.asarray(n_obs) > 1, -np.expm1(log_nc / fusions), 0.0)
        total = -np.expm1(log_nc)
    else:
        check_rule(rule)
        raise AssertionError
    labels = masses.argmax(axis=1).astype(np.int32) if m_count else np.zeros(0, np.int32)
    belief = masses[np.arange(m_count), labels] if m_count else np.zeros(0, np.float32)
    f32 = lambda x: np.asarray(x, dtype=np.float32)  # noqa: E731
    return Decoded(f32(probs), f32(masses), f32(u), f32(conflict), f32(total), labels, f32(belief))
