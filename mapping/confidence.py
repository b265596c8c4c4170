"""Calibrated confidence: the probability that a voxel's label is right.

Belief, ignorance and conflict keep their Dempster–Shafer meaning; none of them is a probability
of being right (measured on real scenes: docs/results.md, *A map that knows where it is wrong*).
A :class:`MapCalibration` turns a voxel's fused quantities into that probability:

1. features of each decoded voxel (:data:`FEATURES`), standardised;
2. a logistic score ``s = b + b_label + Σ_f (w_f + w_label,f) x_f`` (``b_label``, ``w_label``: an
   offset and a change of the weights per class, shrunk towards 0 by L2 penalties so that rare
   classes keep the global curve);
3. a monotone (isotonic) map of ``s`` to the share of right voxels, so the output is calibrated
   on the frames it was fitted on even where the logistic curve is not the right shape; kept as
   at most 64 knots (the means of equal-count runs of voxels), interpolated linearly.

The label is never changed. A map without a calibration reports :func:`~evmap.mapping.voxel_map.uncalibrated_confidence`
(``ᾱ·(1 − K̄)·belief``: the conflict moved to Θ, Shafer's discount by the mean trust).
The fitted map is plain JSON (``to_json``), saved beside a network's evidence rule and inside
``map.npz``, so a map carries the calibration it was decoded with.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt

#: What a calibration may read of a decoded voxel (``MapView`` attributes or derived from them).
FEATURES: Final[tuple[str, ...]] = (
    "belief", "ignorance", "conflict", "total_conflict", "log_n_obs", "mean_alpha",
    "source_conflict", "margin",
)  # fmt: skip
#: Features a calibration reads unless told otherwise: the mean conflict per fusion and the number
#: of views (with the class terms), what 2-fold cross-validation within the shared Replica fitting
#: frames 400–590 chose for MOSAIC's default map (docs/results.md, *A map that knows where it is wrong*).
DEFAULT_FEATURES: Final[tuple[str, ...]] = ("conflict", "log_n_obs")
#: The candidates ``map-train --mode map_calibrate`` chooses among by cross-validation.
CANDIDATE_FEATURES: Final[tuple[str, ...]] = ("belief", "ignorance", "conflict", "total_conflict",
                                              "log_n_obs", "mean_alpha", "margin")
FORMAT: Final[str] = "evmap-map-calibration"
#: How a map without a calibration computes its confidence (said in the PLY header, map-info, map-eval).
UNCALIBRATED: Final[str] = "mean_alpha x (1 - conflict) x belief"
_EPS = 1e-6


class CalibrationError(ValueError):
    """A calibration file that cannot be read, or a map that lacks a feature it needs."""


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, _EPS, 1 - _EPS)
    return np.log(p) - np.log1p(-p)


def feature_matrix(view, names: tuple[str, ...]) -> npt.NDArray[np.float64]:
    """``(M, F)`` features ``names`` of the decoded voxels ``view`` (a ``MapView``); probabilities
    enter as logits, ``log_n_obs = log(1 + n_obs)``, ``margin`` = the label's probability minus the
    runner-up's; NaN (a rule without the quantity) as 0.

    Raises:
        CalibrationError: a feature the map does not hold (e.g. ``mean_alpha`` untracked).
    """
    cols = []
    m = len(view.keys)
    for name in names:
        if name == "belief":
            v = _logit(np.asarray(view.belief, np.float64))
        elif name == "ignorance":
            v = _logit(np.asarray(view.ignorance, np.float64))
        elif name in ("conflict", "total_conflict"):
            v = np.asarray(getattr(view, name), np.float64)
        elif name == "log_n_obs":
            v = np.log1p(np.asarray(view.n_obs, np.float64))
        elif name == "margin":
            p = np.asarray(view.probs, np.float64)
            top2 = np.sort(p, axis=1)[:, -2:] if p.shape[1] > 1 else np.c_[np.zeros(m), p]
            v = top2[:, 1] - top2[:, 0]
        elif name in ("mean_alpha", "source_conflict"):
            attr = "mean_source_conflict" if name == "source_conflict" else name
            got = getattr(view, attr, None)
            if got is None:
                raise CalibrationError(f"the calibration reads {name!r}, which this map does not track")
            v = np.asarray(got, np.float64)
        else:
            raise CalibrationError(f"unknown calibration feature {name!r}, expected one of {FEATURES}")
        cols.append(np.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0))
    return np.stack(cols, 1) if cols else np.zeros((m, 0))


@dataclass
class MapCalibration:
    """A fitted map from a voxel's fused quantities to P(its label is right) (module doc).

    Attributes:
        features: the feature names, in the order of ``weights``.
        mean, scale: standardisation of each feature ``(F,)``.
        weights: logistic weights ``(F,)``; ``bias``: the intercept.
        class_bias: per-class offsets ``(K,)`` (zeros for a global calibration).
        class_weights: per-class changes of the weights ``(K, F)`` (zeros for a global
            calibration): class ``k``'s score reads ``weights + class_weights[k]``.
        knots_x, knots_y: the isotonic map of the logistic score, increasing knots (linear
            interpolation between them, constant beyond).
        class_names: the classes it was fitted for (a map of other classes is refused).
        fitted_with: what it was fitted on and with (rule, segmenter, frames; informative).
    """

    features: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    bias: float
    class_bias: np.ndarray
    knots_x: np.ndarray
    knots_y: np.ndarray
    class_names: tuple[str, ...]
    fitted_with: dict = field(default_factory=dict)
    class_weights: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.class_weights is None:
            self.class_weights = np.zeros((len(self.class_names), len(self.features)))

    def score(self, view) -> npt.NDArray[np.float64]:
        """The logistic score ``(M,)`` of the decoded voxels ``view``."""
        x = (feature_matrix(view, self.features) - self.mean) / self.scale
        labels = np.asarray(view.labels, np.int64)
        return self.bias + x @ self.weights + self.class_bias[labels] + (x * self.class_weights[labels]).sum(1)

    def confidence(self, view) -> npt.NDArray[np.float32]:
        """P(label right) ``(M,)`` float32 in [0, 1] of the decoded voxels ``view``."""
        if not len(view.keys):
            return np.zeros(0, np.float32)
        return np.clip(np.interp(self.score(view), self.knots_x, self.knots_y), 0, 1).astype(np.float32)

    def check_classes(self, class_names) -> None:
        """``CalibrationError`` when ``class_names`` are not the calibration's."""
        if tuple(class_names) != self.class_names:
            raise CalibrationError(
                f"the calibration was fitted for {len(self.class_names)} classes "
                f"({', '.join(self.class_names[:3])}, …), not this map's {len(class_names)}"
            )

    def to_json(self) -> str:
        """The calibration as one JSON document (round-trips through :meth:`from_json`)."""
        f = lambda a: [float(v) for v in np.asarray(a).reshape(-1)]  # noqa: E731
        return json.dumps({
            "format": FORMAT, "version": 1, "features": list(self.features), "mean": f(self.mean),
            "scale": f(self.scale), "weights": f(self.weights), "bias": float(self.bias),
            "class_bias": f(self.class_bias), "class_weights": np.asarray(self.class_weights).tolist(),
            "knots_x": f(self.knots_x), "knots_y": f(self.knots_y),
            "class_names": list(self.class_names), "fitted_with": self.fitted_with,
        }, indent=1)  # fmt: skip

    @classmethod
    def from_json(cls, text: str, where: str = "calibration") -> MapCalibration:
        """Parse :meth:`to_json` output (``CalibrationError`` naming ``where`` when it is not one)."""
        try:
            d = json.loads(text)
            if d.get("format") != FORMAT:
                raise CalibrationError(f"{where}: not an evmap map calibration")
            arr = lambda k: np.asarray(d[k], np.float64)  # noqa: E731
            cal = cls(tuple(d["features"]), arr("mean"), arr("scale"), arr("weights"), float(d["bias"]),
                      arr("class_bias"), arr("knots_x"), arr("knots_y"), tuple(d["class_names"]),
                      dict(d.get("fitted_with", {})),
                      np.asarray(d["class_weights"], np.float64).reshape(len(d["class_names"]), len(d["features"]))
                      if "class_weights" in d else None)  # fmt: skip
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, CalibrationError):
                raise
            raise CalibrationError(f"{where}: not a readable map calibration ({exc})") from None
        nf, k = len(cal.features), len(cal.class_names)
        ok = (cal.mean.shape == cal.scale.shape == cal.weights.shape == (nf,) and cal.class_bias.shape == (k,)
              and cal.class_weights.shape == (k, nf) and np.isfinite(cal.class_weights).all()
              and cal.knots_x.shape == cal.knots_y.shape and cal.knots_x.size >= 1
              and np.all(np.diff(cal.knots_x) >= 0) and np.all(np.diff(cal.knots_y) >= -1e-12)
              and np.all(cal.scale > 0) and all(np.isfinite(a).all() for a in
                  (cal.mean, cal.scale, cal.weights, cal.class_bias, cal.knots_x, cal.knots_y)))  # fmt: skip
        if not ok:
            raise CalibrationError(f"{where}: inconsistent map calibration arrays")
        for name in cal.features:
            if name not in FEATURES:
                raise CalibrationError(f"{where}: unknown feature {name!r}")
        return cal

    def save(self, path: str | Path) -> None:
        """Write :meth:`to_json` to ``path`` atomically."""
        from evmap.base.files import atomic_write

        with atomic_write(Path(path), "w") as fh:
            fh.write(self.to_json() + "\n")

    @classmethod
    def load(cls, path: str | Path) -> MapCalibration:
        """Read a calibration file (``CalibrationError`` naming it when missing or corrupt)."""
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise CalibrationError(f"{p}: cannot read the map calibration ({exc.strerror or exc})") from None
        return cls.from_json(text, str(p))


def fit_calibration(view, correct: npt.ArrayLike, features: tuple[str, ...] = DEFAULT_FEATURES,
                    per_class: bool = True, l2: float = 1e-3, class_l2: float = 1e-2,
                    slope_l2: float = 1e-2, max_knots: int = 64,
                    fitted_with: dict | None = None) -> MapCalibration:  # fmt: skip
    """Fit a :class:`MapCalibration` on decoded voxels ``view`` whose labels are ``correct (M,)``.

    Args:
        view: the decoded voxels (a ``MapView``, or any object with its attributes).
        correct: whether each voxel's label is right ``(M,)`` bool.
        features: what the score reads (:data:`FEATURES`).
        per_class: fit an offset and a change of the weights per class, both shrunk towards the
            global curve (else one global curve).
        l2, class_l2, slope_l2: L2 penalties of the weights, of the class offsets and of the
            per-class changes of the weights (per voxel).
        max_knots: the isotonic map keeps at most this many knots.

    Raises:
        ValueError: no voxel, or every voxel right (or every one wrong): nothing to fit.
    """
    from scipy.optimize import isotonic_regression, minimize
    from scipy.special import expit

    y = np.asarray(correct, bool).reshape(-1)
    n = len(y)
    if n == 0 or y.all() or not y.any():
        raise ValueError(f"a calibration needs right and wrong voxels (got {int(y.sum())} right of {n})")
    x = feature_matrix(view, tuple(features))
    mean = x.mean(0)
    scale = x.std(0)
    scale[scale < 1e-9] = 1.0
    z = (x - mean) / scale
    labels = np.asarray(view.labels, np.int64)
    k = len(view.probs[0]) if len(view.probs) else 1
    nf = z.shape[1]
    onehot_counts = np.bincount(labels, minlength=k)
    yf = y.astype(np.float64)
    nc = k * nf if per_class else 0  # per-class changes of the weights, class-major

    def unpack(theta):
        w, b = theta[:nf], theta[nf]
        cb = theta[nf + 1 : nf + 1 + k] if per_class else np.zeros(k)
        cw = theta[nf + 1 + k :].reshape(k, nf) if per_class else np.zeros((k, nf))
        return w, b, cb, cw

    def loss(theta):
        w, b, cb, cw = unpack(theta)
        s = b + z @ w + cb[labels] + (z * cw[labels]).sum(1)
        # log(1 + e^s) − y s, stably; gradient (σ(s) − y)
        nll = np.logaddexp(0.0, s) - yf * s
        g = expit(s) - yf
        val = nll.mean() + l2 * (w @ w) + class_l2 * (cb @ cb) + slope_l2 * float((cw * cw).sum())
        grad = np.empty_like(theta)
        grad[:nf] = z.T @ g / n + 2 * l2 * w
        grad[nf] = g.mean()
        if per_class:
            grad[nf + 1 : nf + 1 + k] = np.bincount(labels, g, minlength=k) / n + 2 * class_l2 * cb
            gz = np.zeros((k, nf))
            np.add.at(gz, labels, z * g[:, None])
            grad[nf + 1 + k :] = (gz / n + 2 * slope_l2 * cw).reshape(-1)
        return val, grad

    theta0 = np.zeros(nf + 1 + (k + nc if per_class else 0))
    theta0[nf] = _logit(np.array([yf.mean()]))[0]
    res = minimize(loss, theta0, jac=True, method="L-BFGS-B", options={"maxiter": 1000})
    w, b, cb, cw = unpack(res.x)
    b = float(b)
    seen = onehot_counts > 0
    cb = np.where(seen, cb, 0.0)
    cw = np.where(seen[:, None], cw, 0.0)
    s = b + z @ w + cb[labels] + (z * cw[labels]).sum(1)
    order = np.argsort(s, kind="stable")
    fitted = isotonic_regression(yf[order], increasing=True).x
    # at most max_knots knots: the mean score and the mean fitted value of equal-count runs of
    # the sorted voxels (means of a monotone sequence stay monotone; the runs keep the tails from
    # resting on a handful of voxels)
    chunks = np.array_split(np.arange(n), min(max_knots, n))
    kx = np.array([s[order][c].mean() for c in chunks])
    ky = np.array([fitted[c].mean() for c in chunks])
    kx, first = np.unique(kx, return_index=True)
    ky = np.maximum.accumulate(ky[first])
    return MapCalibration(tuple(features), mean, scale, w, b, cb, kx, ky, tuple(view_class_names(view, k)),
                          dict(fitted_with or {}, voxels=int(n), accuracy=float(yf.mean())), cw)  # fmt: skip


def view_class_names(view, k: int) -> tuple[str, ...]:
    """The class names a view carries (``class_names`` attribute) or ``class_0 …``."""
    names = getattr(view, "class_names", None)
    return tuple(names) if names is not None else tuple(f"class_{i}" for i in range(k))
