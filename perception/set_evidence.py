"""Evidence on *sets* of classes met with a singleton BPA: Dempster's rule in closed form, and the
projection back to singletons-plus-Θ that the map keeps.

A source that speaks about coarser things than the map's K classes — a VOC network's
``background`` (every class VOC lacks), the depth's "a large vertical plane" — gives masses
``m₂(A_j)`` on J sets ``A_j ⊆ Θ`` (rows of a ``member (J, K)`` 0/1 matrix; sets may overlap) and
``u₂`` on Θ. The map's BPA has singletons ``m₁(k)`` and ``u₁``. Since ``{k} ∩ A_j`` is ``{k}``
when ``k ∈ A_j`` and ∅ otherwise, and ``Θ ∩ A_j = A_j``, Dempster's rule gives exactly
(:func:`combine_sets`)::

    m(k)   ∝ m₁(k) · (u₂ + Σ_{j ∋ k} m₂(A_j))
    m(A_j) ∝ u₁ · m₂(A_j)
    m(Θ)   ∝ u₁ · u₂
    C      = Σ_k m₁(k) · Σ_{j ∌ k} m₂(A_j)      (the normaliser is 1 − C)

A set that is all of Θ is ignorance and goes to ``u₂``. The map keeps singletons and Θ, so each
``m(A_j)`` is then shared among ``A_j``'s classes in proportion to their combined singleton
masses (evenly when those are all zero; :func:`project`): the stated approximation, exact when
every ``A_j`` is a singleton (then the whole step equals the closed-form singleton rule
``e = e₁ + e₂ + e₁ ⊙ e₂ / K``). The result goes back to evidence ``e_k = K · m_k / m(Θ)`` (the
normaliser cancels). Tested against Dempster over the whole power set.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def combine_sets(m1: np.ndarray, u1: np.ndarray, m2: np.ndarray, u2: np.ndarray, member: np.ndarray):
    """Dempster's rule of singletons ``m1 (N, K)`` with ignorance ``u1 (N,)`` and set masses
    ``m2 (N, J)`` on the sets of ``member (J, K)`` with ignorance ``u2 (N,)`` (module doc).

    Returns:
        ``(singletons (N, K), set masses (N, J), m(Θ) (N,), conflict (N,))``, normalised (they sum
        to 1 on each row); a set equal to Θ keeps mass 0, its share being in ``m(Θ)``.
    """
    member = np.asarray(member, bool)
    full = member.all(1)
    if full.any():  # A_j = Θ: ignorance of the second source
        u2 = u2 + m2[:, full].sum(1)
        m2 = np.where(full[None], 0.0, m2)
    support = m2 @ member.astype(m2.dtype)  # (N, K): mass of the sets holding k
    keep = m1 * (u2[:, None] + support)
    sets = u1[:, None] * m2
    theta = u1 * u2
    conflict = np.clip(m1.sum(1) * m2.sum(1) - (m1 * support).sum(1), 0.0, 1.0)
    z = np.maximum(1.0 - conflict, 1e-300)
    return keep / z[:, None], sets / z[:, None], theta / z, conflict


def project(singletons: np.ndarray, sets: np.ndarray, member: np.ndarray) -> npt.NDArray[np.float64]:
    """Singleton masses ``(N, K)`` after sharing each set's mass ``sets (N, J)`` among its classes
    in proportion to ``singletons`` (evenly where they are all zero on the set)."""
    mem = np.asarray(member, bool).astype(np.float64)
    within = singletons @ mem.T  # (N, J): the singleton mass inside each set
    size = np.maximum(mem.sum(1), 1.0)
    ratio = np.where(within > 0, sets / np.maximum(within, 1e-300), 0.0)
    even = np.where(within > 0, 0.0, sets) / size[None]
    return singletons + singletons * (ratio @ mem) + even @ mem


def refine(e1: np.ndarray, e2: np.ndarray, member: np.ndarray) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Evidence ``e1 (N, K)`` on the map's classes met with evidence ``e2 (N, J)`` of a source
    whose J classes are the sets of ``member (J, K)``, by Dempster's rule and :func:`project`:
    the combined evidence ``(N, K)`` and the sources' conflict ``(N,)``.

    Each source's BPA is its own: ``m_k = e_k / S``, ``u = K / S`` with ``S = Σ e + K`` for the
    first, ``J`` in place of ``K`` for the second.
    """
    e2 = np.asarray(e2, np.float64)
    s2 = e2.sum(1) + e2.shape[-1]
    return refine_with_masses(e1, e2 / s2[:, None], e2.shape[-1] / s2, member)


def refine_with_masses(e1: np.ndarray, m2: np.ndarray, u2: np.ndarray,
                       member: np.ndarray) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:  # fmt: skip
    """:func:`refine` with the second source given as masses ``m2 (N, J)`` on the sets and
    ``u2 (N,)`` on Θ (the geometry source's fixed ``m(A) = w``)."""
    e1 = np.asarray(e1, np.float64)
    k = e1.shape[-1]
    s1 = e1.sum(1) + k
    single, sets, theta, conflict = combine_sets(e1 / s1[:, None], k / s1, m2, u2, member)
    m = project(single, sets, member)
    return k * m / np.maximum(theta, 1e-300)[:, None], conflict
