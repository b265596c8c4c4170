"""Evidence a softmax network's doubt shows in, fitted without labels on the user's recording.

A softmax-trained network's logits ``z`` carry its ranking of the classes but not how much
evidence a pixel holds: ``exp(z)`` gives evidence totals that do not follow its doubt (on the
kitchen with the ADE20K net: AUROC 0.68 of the ignorance for pixels the other views disagree with,
ECE 0.65). The map here (:class:`EvidenceMap`, the ``confidence`` rule) spends a total evidence
that grows with the network's confidence on the class probabilities:

    p = softmax(z / T),   c = max_k p_k,   w = exp(b + γ · logit(c)),   e_k = w · p_k

so the ignorance ``u = K / (w + K)`` ranks pixels exactly by the network's (tempered) confidence,
``b`` sets how much evidence a confident pixel is worth and ``γ`` how fast it falls with doubt.
None of them changes the predicted label. (Tried first: ``e = exp(z/T + b)``; its ignorance ranks
pixels by ``Σ exp(z/T)``, which follows doubt less: AUROC 0.68, and its NLL fit pins the mean
ignorance at 0.02.)

``T``, ``b`` and ``γ`` are fitted without labels, on the recording itself: every sampled pixel is
back-projected into 5 cm voxels, and its target is the label the *other* frames of the recording
give its voxel (each other frame voting once, with its majority label there; pixels whose voxel
is seen by fewer than ``min_views`` other frames are left out). The fit minimises the negative
log-likelihood of the expected probability ``p̄_k = (e_k + 1)/(w + K)`` of that target on the
training frames; the figures (ECE of ``p̄`` against the other views, AUROC of ``u`` for pixels that
disagree with them, mean ``u``) are reported on held-out frames.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

LOGIT_CLAMP = 20.0
"""``logit(c)`` and ``log w`` are clamped to ``±LOGIT_CLAMP`` (``c`` may round to 1)."""


@dataclass(frozen=True)
class EvidenceMap:
    """The ``confidence`` evidence rule (module doc): ``e = w · softmax(z / T)``,
    ``w = exp(b + γ · logit(max softmax))``."""

    temperature: float = 1.0
    shift: float = 0.0
    gamma: float = 1.0

    def torch_evidence(self, logits: torch.Tensor, dim: int = 1) -> torch.Tensor:
        """Evidence of logits (class axis ``dim``)."""
        p, odds = _confidence_terms(logits.float(), self.temperature, dim)
        return _total_evidence(odds, self.shift, self.gamma) * p

    def evidence(self, logits: np.ndarray) -> np.ndarray:
        """Evidence ``(N, K)`` of logits ``(N, K)``."""
        return (
            self.torch_evidence(torch.from_numpy(np.asarray(logits, np.float32)), 1)
            .double()
            .numpy()
        )

    def save(self, path: str | Path, **info) -> None:
        Path(path).write_text(
            json.dumps({"form": "confidence", **asdict(self), **info}, indent=2) + "\n"
        )

    @classmethod
    def load(cls, path: str | Path) -> EvidenceMap:
        from evmap.mapping.map_files import MapFileError

        try:
            d = json.loads(Path(path).read_text())
            if d.get("form") != "confidence":
                raise ValueError(d.get("form"))
            em = cls(float(d["temperature"]), float(d["shift"]), float(d["gamma"]))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise MapFileError(
                f"{path}: not an evidence calibration ({type(exc).__name__})"
            ) from None
        if not (em.temperature > 0 and np.isfinite(em.shift) and em.gamma >= 0):
            raise MapFileError(f"{path}: temperature must be > 0, the shift finite, gamma >= 0")
        return em


def _confidence_terms(z: torch.Tensor, temperature, dim: int = 1):
    """``softmax(z / T)`` and the clamped ``logit`` of its maximum (kept as a size-1 ``dim``)."""
    p = torch.softmax(z / temperature, dim)
    c = p.amax(dim, keepdim=True).clamp(1e-12, 1 - 1e-7)
    return p, (torch.log(c) - torch.log1p(-c)).clamp(-LOGIT_CLAMP, LOGIT_CLAMP)


def _total_evidence(odds: torch.Tensor, shift, gamma) -> torch.Tensor:
    """``w = exp(b + γ · logit(c))``, clamped."""
    return torch.exp((shift + gamma * odds).clamp(-LOGIT_CLAMP, LOGIT_CLAMP))


@dataclass
class Samples:
    """Sampled pixels of a recording: logits ``(N, K)``, frame ``(N,)``, voxel id ``(N,)``."""

    logits: np.ndarray
    frame: np.ndarray
    voxel: np.ndarray


def _scan_logits(segmenter, f, point_step: int) -> tuple[np.ndarray, np.ndarray]:
    """A LiDAR scan's every ``point_step``-th point: logits ``(n, K)`` (the range network's at
    the point's pixel) and world points ``(n, 3)``."""
    from evmap.datasets.range_image import spherical_projection

    from .segmenter import scan_input

    proj = spherical_projection(f.points, width=2048)
    with torch.no_grad():
        z = segmenter.logits(scan_input(f, proj))[0]  # (K, H, W)
    idx = np.arange(0, len(f.points), point_step)
    idx = idx[np.isfinite(f.points[idx]).all(1)]
    zk = z[:, torch.from_numpy(proj.rows[idx]), torch.from_numpy(proj.cols[idx])].T.numpy()
    from evmap.mapping.backproject import rigid_transform

    q = f.points[idx].astype(np.float64)
    return zk, rigid_transform(q[:, 0], q[:, 1], q[:, 2], np.asarray(f.world_from_sensor, np.float64))


def collect(
    segmenter, sequence, frames, pixel_step: int = 8, voxel_size_m: float = 0.05
) -> Samples:
    """Run ``segmenter`` on ``frames`` of ``sequence`` and keep every ``pixel_step``-th pixel with
    a valid depth (camera frames) or every ``pixel_step``-th point (LiDAR scans, through the
    range network's logits at the point's pixel): its logits, frame index and voxel."""
    from evmap.mapping.backproject import backproject_depth
    from evmap.mapping.voxel_map import voxel_keys

    from .segmenter import make_input

    logits, frame_ids, keys = [], [], []
    for i in frames:
        f = sequence[i]
        if f.points is not None and f.depth_m is None and f.world_from_sensor is not None:
            zk, world = _scan_logits(segmenter, f, pixel_step)
            logits.append(zk.astype(np.float32))
            frame_ids.append(np.full(len(zk), i, np.int32))
            keys.append(voxel_keys(world, voxel_size_m))
            continue
        if f.rgb is None or f.depth_m is None or f.K is None or f.world_from_sensor is None:
            continue
        x = make_input(torch.from_numpy(np.array(f.rgb))[None])
        with torch.no_grad():
            z = segmenter.logits(x)[0]  # (K, H, W)
        bp = backproject_depth(f.depth_m, f.K, f.world_from_sensor, stride=pixel_step)
        zk = z.reshape(z.shape[0], -1)[:, torch.from_numpy(bp.pixel_index)].T.numpy()
        logits.append(zk.astype(np.float32))
        frame_ids.append(np.full(len(zk), i, np.int32))
        keys.append(voxel_keys(bp.points_world, voxel_size_m))
    _, voxel = np.unique(np.concatenate(keys), return_inverse=True)
    return Samples(np.concatenate(logits), np.concatenate(frame_ids), voxel.astype(np.int64))


def other_view_labels(s: Samples, min_views: int = 2) -> np.ndarray:
    """Per sample, the majority label the other frames give its voxel (−1 where fewer than
    ``min_views`` other frames see it). Each (voxel, frame) votes once, with its majority label."""
    return labels_from_votes(other_view_votes(s), min_views)


def labels_from_votes(votes: np.ndarray, min_views: int = 2) -> np.ndarray:
    """The majority of each row of ``votes (N, K)``, −1 where fewer than ``min_views`` voted."""
    return np.where(votes.sum(1) >= min_views, votes.argmax(1), -1)


def other_view_votes(s: Samples) -> np.ndarray:
    """Per sample, the votes ``(N, K)`` of the other frames that see its voxel (one each, with
    that frame's majority label there)."""
    k = s.logits.shape[1]
    label = s.logits.argmax(1)
    pair_keys = s.voxel * (int(s.frame.max()) + 1) + s.frame
    pairs, pair = np.unique(pair_keys, return_inverse=True)
    hist = np.zeros((len(pairs), k), np.int64)
    np.add.at(hist, (pair, label), 1)
    vote = hist.argmax(1)  # the pair's (frame's) label for the voxel
    pair_voxel = np.zeros(len(pairs), np.int64)
    pair_voxel[pair] = s.voxel
    counts = np.zeros((int(s.voxel.max()) + 1, k), np.int64)
    np.add.at(counts, (pair_voxel, vote), 1)
    other = counts[s.voxel].copy()
    other[np.arange(len(s.voxel)), vote[pair]] -= 1
    return other


def figures(logits: np.ndarray, target: np.ndarray, em: EvidenceMap) -> dict:
    """ECE of the expected probabilities against ``target``, AUROC of the ignorance for pixels
    whose label differs from it, mean ignorance, NLL; over samples with ``target >= 0``."""
    from evmap.mapping.metrics import auroc, expected_calibration_error

    ok = target >= 0
    z, t = logits[ok], target[ok]
    e = em.evidence(z)
    s = e.sum(1) + z.shape[1]
    p = (e + 1) / s[:, None]
    u = z.shape[1] / s
    wrong = z.argmax(1) != t
    return {
        "pixels": int(ok.sum()),
        "disagree": float(wrong.mean()),
        "ece": expected_calibration_error(p, t),
        "auroc_ignorance_disagree": auroc(u, wrong),
        "mean_ignorance": float(u.mean()),
        "ignorance_quartiles": [float(q) for q in np.quantile(u, [0.25, 0.5, 0.75])],
        "nll": float(-np.log(p[np.arange(len(t)), t]).mean()),
    }


def fit(logits: np.ndarray, votes: np.ndarray, use: np.ndarray, max_samples: int = 100_000,
        seed: int = 0) -> EvidenceMap:  # fmt: skip
    """Fit the ``confidence`` rule to the other views' votes ``(N, K)`` (samples where ``use``).

    Two stages, because one likelihood does not pin all three parameters:

    1. ``T`` and ``γ`` (with a provisional ``b``) by the NLL of each pixel's expected probability
       at the other views' majority label — the class ratios and how confidence should rank the
       pixels. This NLL alone is minimised by unbounded evidence whenever the softmax ranks well,
       so its ``b`` is not kept.
    2. ``b`` by the Dirichlet-multinomial likelihood of all the other views' votes under the
       concentration ``e + 1``: votes that disagree among themselves are unlikely under a
       concentrated Dirichlet, so the spread of the views sets the evidence scale. (Fitting
       ``γ`` here too drives it to 0 — constant evidence, an ignorance that ranks nothing.)
    """
    from scipy.optimize import minimize, minimize_scalar

    ok = np.flatnonzero(use & (votes.sum(1) > 0))
    if len(ok) > max_samples:
        ok = np.random.default_rng(seed).choice(ok, max_samples, replace=False)
    if not len(ok):
        raise ValueError("no pixel seen by another frame: nothing to fit the evidence on")
    z = torch.from_numpy(logits[ok].astype(np.float64))
    n = torch.from_numpy(votes[ok].astype(np.float64))
    t = n.argmax(1)
    total = n.sum(1)
    k, rows = z.shape[1], torch.arange(len(ok))

    def majority_nll(params):
        x = torch.tensor(params, dtype=torch.float64, requires_grad=True)
        p, odds = _confidence_terms(z, torch.exp(x[0]))
        w = _total_evidence(odds[:, 0], x[1], x[2])
        loss = -(torch.log(w * p[rows, t] + 1) - torch.log(w + k)).mean()
        loss.backward()
        return float(loss.detach()), x.grad.numpy().copy()

    res = minimize(majority_nll, np.array([0.0, 2.0, 1.0]), jac=True, method="L-BFGS-B",
                   bounds=[(-3, 3), (-10, 15), (0, 5)])  # fmt: skip
    log_t, gamma = float(res.x[0]), float(res.x[2])
    with torch.no_grad():
        p, odds = _confidence_terms(z, float(np.exp(log_t)))

    def dirmult_nll(b):
        with torch.no_grad():
            a = _total_evidence(odds, b, gamma) * p + 1
            s = a.sum(1)
            ll = (
                torch.lgamma(s)
                - torch.lgamma(s + total)
                + (torch.lgamma(a + n) - torch.lgamma(a)).sum(1)
            )
            return float(-(ll / total).mean())

    b = minimize_scalar(dirmult_nll, bounds=(-10, 15), method="bounded").x
    return EvidenceMap(float(np.exp(log_t)), float(b), gamma)


class ExpRule:
    """The plain ``exp`` rule (``e = exp(clamp(z, ±EXP_CLAMP))``), for the before/after figures."""

    def evidence(self, logits: np.ndarray) -> np.ndarray:
        from .segmenter import logits_to_evidence

        z = torch.from_numpy(np.asarray(logits, np.float64))
        return logits_to_evidence(z, "exp").numpy()


def calibrate_recording(segmenter, sequence, train_frames, held_frames, pixel_step: int = 8,
                        voxel_size_m: float = 0.05, min_views: int = 2) -> tuple[EvidenceMap, dict]:  # fmt: skip
    """Fit :class:`EvidenceMap` on ``train_frames`` of a posed RGB-D (or LiDAR) ``sequence`` and report the
    figures of the plain ``exp`` rule and of the fit on ``held_frames`` (whose other views include
    the training frames; their own pixels are never fitted on).

    Returns:
        ``(evidence map, {"before": figures, "after": figures, "train_frames", "held_frames"})``.
    """
    train_frames, held_frames = list(train_frames), list(held_frames)
    s = collect(segmenter, sequence, train_frames + held_frames, pixel_step, voxel_size_m)
    votes = other_view_votes(s)
    target = labels_from_votes(votes, min_views)
    train = np.isin(s.frame, train_frames)
    em = fit(s.logits, votes, train & (target >= 0))
    held = np.where(~train, target, -1)
    report = {"before": figures(s.logits, held, ExpRule()), "after": figures(s.logits, held, em),
              "train_frames": len(train_frames), "held_frames": len(held_frames)}  # fmt: skip
    return em, report
