"""``map-eval semantic``: how right a map's classes are, against per-pixel labels.

The map is built by map-build's own pipeline (or read from ``--map``). The labels of every frame
are back-projected with the same poses, depth range, pixel stride and voxels as the evidence, and
each voxel takes the majority of the labels that fell in it. Network and label vocabularies meet
in the evaluation classes of a class map (:mod:`evmap.mapping.class_map`): a voxel whose majority
label is unmapped is left out, a network class outside every evaluation class is a wrong answer.

Reported (``results.json``, one line on stdout): voxel mIoU and accuracy, per-class IoU and the
confusion matrix, the same network's pixel mIoU on the same frames (pooled over the frames, and
the mean of per-frame figures), the fusion gain (voxel − pooled pixel mIoU), voxel ECE of the
belief ``m({label})`` and of the decoded probability, and the AUROC of ignorance and of conflict
for wrong voxels. The mean is over the evaluation classes holding at least ``min_share`` (0.5 %)
of the labelled voxels; pixel figures use the same classes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
from evmap.datasets import DatasetError
from evmap.mapping import metrics
from evmap.mapping.class_map import ClassMap, ClassMapError, read_label_classes
from evmap.mapping.confidence import UNCALIBRATED
from evmap.mapping.evaluation import VoxelGroundTruth

from ..config import BuildConfig
from ..pipeline import MapBuildPipeline

DATA = Path(__file__).resolve().parents[1] / "data"
#: Shipped class maps, tried in order: the first whose names all fit the network and the labels.
SHIPPED_CLASS_MAPS = (DATA / "classmap_ade20k150_replica.txt", DATA / "classmap_ade20k_replica.txt")
MIN_SHARE = 0.005


class LabelFolder:
    """Per-pixel label images of a sequence: ``<folder>/<frame key>.label.png`` (or ``.png``),
    uint8/uint16 class ids, 255 = void; ``classes`` = the ``classes.txt`` (``id name`` lines)."""

    def __init__(self, folder: str | Path, classes: str | Path | None = None) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise DatasetError(f"{self.folder}: no labels folder (--labels)")
        cls = Path(classes) if classes else self.folder / "classes.txt"
        if not cls.is_file():
            raise DatasetError(f"{cls}: no label classes file (--label-classes)")
        self.classes = read_label_classes(cls)

    def path_for(self, frame) -> Path:
        from evmap.perception.predictions import frame_keys

        keys = frame_keys(frame)
        for key in keys:
            for p in (self.folder / f"{key}.label.png", self.folder / f"{key}.png"):
                if p.is_file():
                    return p
        raise DatasetError(f"frame {frame.index}: no label file {self.folder / (keys[0] + '.label.png')}")

    def read(self, frame) -> npt.NDArray[np.int64]:
        """Label ids ``(H, W)`` int64 of ``frame`` (−1 = void), checked against its image size."""
        from PIL import Image

        path = self.path_for(frame)
        try:
            with Image.open(path) as im:
                y = np.asarray(im).astype(np.int64)
        except OSError as exc:
            raise DatasetError(f"{path}: cannot read the label image ({exc})") from None
        if y.ndim != 2:
            raise DatasetError(f"{path}: a label image must have one channel, got shape {y.shape}")
        shape = (frame.rgb if frame.rgb is not None else frame.depth_m).shape[:2]
        if y.shape != shape:
            raise DatasetError(f"{path}: labels are {y.shape[1]}x{y.shape[0]}, the frame is {shape[1]}x{shape[0]}")
        y[y == 255] = -1
        return y


def choose_class_map(network_names, label_classes: dict[int, str],
                     path: str | Path | None = None) -> tuple[ClassMap, np.ndarray, np.ndarray]:  # fmt: skip
    """The class map (``path``'s, else the first shipped one that fits, else the shared names)
    with its network and label look-up tables.

    Raises:
        ClassMapError: ``path`` names a class the network or the labels lack, or nothing fits.
    """
    if path is not None:
        cm = ClassMap.read(path)
        return cm, cm.network_lut(network_names), cm.label_lut(label_classes)
    for p in SHIPPED_CLASS_MAPS:
        cm = ClassMap.read(p)
        try:
            return cm, cm.network_lut(network_names), cm.label_lut(label_classes)
        except ClassMapError:
            continue
    cm = ClassMap.shared(network_names, label_classes.values())
    if not cm.names:
        raise ClassMapError("the network and the labels share no class name; give --class-map FILE")
    return cm, cm.network_lut(network_names), cm.label_lut(label_classes)


def confusion(gt: np.ndarray, pred: np.ndarray, e: int) -> npt.NDArray[np.int64]:
    """``(E, E + 1)`` counts: row = evaluation class of the label, column = of the prediction
    (column E = a network class outside every evaluation class)."""
    return metrics.confusion_matrix(pred, gt, e + 1, ignore_index=None)[:e]


def iou_per_class(conf: np.ndarray) -> npt.NDArray[np.float64]:
    """IoU of each evaluation class ``tp / (tp + fp + fn)`` from :func:`confusion` (NaN for a
    class neither labelled nor predicted)."""
    e = conf.shape[0]
    tp = np.diag(conf[:, :e]).astype(np.float64)
    fn = conf.sum(1) - tp
    fp = conf[:, :e].sum(0) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return tp / (tp + fp + fn)


binary_ece = metrics.binary_ece  # kept here for the callers that import it from the lab


@dataclass
class SemanticScorer:
    """Accumulates, frame by frame, the pixel confusion and the voxel label counts.

    Args:
        class_map: the evaluation classes; ``network_lut`` / ``label_lut`` from
            :func:`choose_class_map`; ``voxel_size_m`` the map's.
    """

    class_map: ClassMap
    network_lut: np.ndarray
    label_lut: np.ndarray
    voxel_size_m: float
    pixel_conf: np.ndarray = field(init=False)
    frame_confs: list = field(default_factory=list)
    ups: list = field(default_factory=list)

    def __post_init__(self) -> None:
        e = len(self.class_map.names)
        self.pixel_conf = np.zeros((e, e + 1), np.int64)
        # evaluation classes, plus one bucket for unmapped labels: a voxel whose majority is
        # unmapped is left out rather than scored by its mapped minority
        self.gt = VoxelGroundTruth(self.voxel_size_m, e + 1)

    @property
    def e(self) -> int:
        return len(self.class_map.names)

    def pred_eval(self, labels: np.ndarray) -> np.ndarray:
        p = self.network_lut[np.asarray(labels, np.int64)]
        return np.where(p < 0, self.e, p)

    def add_frame(self, labels: np.ndarray, predicted: np.ndarray | None, points_world: np.ndarray,
                  pixel_index: np.ndarray, world_from_camera: np.ndarray) -> None:  # fmt: skip
        """One frame: ``labels (H, W)`` ids (−1 void), the network's ``predicted (H, W)`` class
        ids (None: no pixel figures), the back-projected ``points_world (N, 3)`` of the pixels at
        flat ``pixel_index (N,)``."""
        y = self.label_lut[np.clip(labels, 0, len(self.label_lut) - 1)]
        y[labels < 0] = -1
        if predicted is not None:
            keep = y >= 0
            c = confusion(y[keep], self.pred_eval(predicted[keep]), self.e)
            self.pixel_conf += c
            self.frame_confs.append(c)
        yy = y.reshape(-1)[pixel_index]
        unmapped = (labels.reshape(-1)[pixel_index] >= 0) & (yy < 0)
        yy[unmapped] = self.e
        self.gt.add(points_world, yy)
        self.ups.append(-np.asarray(world_from_camera)[:3, 1])  # OpenCV: camera y points down

    def results(self, view, min_share: float = MIN_SHARE) -> dict:
        """The figures of the module doc for the decoded map ``view``."""
        e, names = self.e, self.class_map.names
        y = self.gt.labels_for(view.keys)
        valid = (y >= 0) & (y < e)
        pred = self.pred_eval(view.labels)
        vconf = confusion(y[valid], pred[valid], e)
        n_lab = int(valid.sum())
        if n_lab == 0:
            raise DatasetError("no map voxel carries a mapped label: check --labels and --class-map")
        share = vconf.sum(1) / n_lab
        scored = share >= min_share
        v_iou, p_iou = iou_per_class(vconf), iou_per_class(self.pixel_conf)
        correct = pred[valid] == y[valid]
        out = {
            "classes": list(names),
            "scored_classes": [n for n, s in zip(names, scored) if s],
            "min_share": min_share,
            "voxels": int(len(view.keys)),
            "voxels_labelled": n_lab,
            "voxels_unmapped": int((y == e).sum()),
            "voxel_miou": float(np.nanmean(np.where(scored, np.nan_to_num(v_iou), np.nan))),
            "voxel_accuracy": float(correct.mean()),
            "per_class": {n: {"voxel_iou": _f(v_iou[i]), "pixel_iou": _f(p_iou[i]),
                              "voxel_share": float(share[i]), "scored": bool(scored[i])}
                          for i, n in enumerate(names)},  # fmt: skip
            "voxel_confusion": vconf.tolist(),
            "pixel_confusion": self.pixel_conf.tolist(),
            "confusion_columns": [*names, "other"],
        }
        if self.frame_confs:
            n_pix = self.pixel_conf.sum()
            out["pixel_miou"] = float(np.nanmean(np.where(scored, np.nan_to_num(p_iou), np.nan)))
            out["pixel_accuracy"] = float(np.trace(self.pixel_conf[:, :e]) / max(n_pix, 1))
            per_frame = []
            for c in self.frame_confs:  # classes of the scored set present in the frame
                present = scored & ((c.sum(1) > 0) | (c[:, :e].sum(0) > 0))
                if present.any():
                    per_frame.append(float(np.nanmean(np.nan_to_num(iou_per_class(c))[present])))
            out["pixel_miou_per_frame"] = float(np.mean(per_frame)) if per_frame else float("nan")
            out["fusion_gain"] = out["voxel_miou"] - out["pixel_miou"]
        belief, probs = view.belief[valid], view.probs[valid]
        out["voxel_ece_belief"] = binary_ece(belief, correct)
        out["voxel_ece_prob"] = binary_ece(probs.max(1), correct)
        wrong = ~correct
        out["auroc_ignorance_wrong"] = metrics.auroc(np.nan_to_num(view.ignorance[valid], nan=0.0), wrong)
        out["auroc_conflict_wrong"] = metrics.auroc(np.nan_to_num(view.conflict[valid], nan=0.0), wrong)
        conf = view.confidence[valid]
        out["confidence"] = metrics.uncertainty_report(conf, correct, uncertainty_fields(view, valid))
        out["belief"] = metrics.uncertainty_report(belief, correct, {"1-belief": 1 - belief})
        out["voxel_ece_confidence"] = out["confidence"]["ece"]
        out["auroc_confidence_wrong"] = out["confidence"]["fields"]["1-confidence"]["auroc"]
        out["aurc_confidence"] = out["confidence"]["aurc"]
        self._confidence = conf
        out["mean_ignorance_right_wrong"] = [_f(np.nanmean(view.ignorance[valid][correct])) if correct.any() else None,
                                             _f(np.nanmean(view.ignorance[valid][wrong])) if wrong.any() else None]  # fmt: skip
        self._valid, self._correct, self._y = valid, correct, y
        return out


def uncertainty_fields(view, sel) -> dict[str, np.ndarray]:
    """Every exported uncertainty field of a decoded map ``view`` at the voxels ``sel``, each
    oriented so that high means "likely wrong": ``1-confidence``, ``1-belief``, ``ignorance``,
    ``conflict``, ``total_conflict``, and where tracked ``1-mean_alpha``, ``source_conflict``."""
    out = {"1-confidence": 1 - view.confidence[sel], "1-belief": 1 - view.belief[sel], "ignorance": view.ignorance[sel],
           "conflict": view.conflict[sel], "total_conflict": view.total_conflict[sel]}  # fmt: skip
    if view.mean_alpha is not None:
        out["1-mean_alpha"] = 1 - view.mean_alpha[sel]
    if view.mean_source_conflict is not None:
        out["source_conflict"] = view.mean_source_conflict[sel]
    return out


def confidence_pictures(conf: np.ndarray, correct: np.ndarray, out: Path, title: str) -> None:
    """``reliability.png`` (accuracy against confidence per bin, with the bins' counts) and
    ``risk_coverage.png`` (accuracy of the x % most confident voxels) of ``conf (N,)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = metrics.binary_reliability(conf, correct, 15)
    centres = (d.edges[:-1] + d.edges[1:]) / 2
    fig, ax = plt.subplots(figsize=(5, 5))
    full = d.count > 0
    ax.bar(centres[full], d.accuracy[full], width=1 / 15, edgecolor="k", alpha=0.7, label="accuracy per bin")
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="calibrated")
    ax.plot(d.confidence[full], d.accuracy[full], "o-", color="tab:red", ms=3, label="mean confidence → accuracy")
    ax2 = ax.twinx()
    ax2.plot(centres, d.count / max(d.count.sum(), 1), color="0.5", lw=1)
    ax2.set_ylabel("share of voxels (grey)")
    ax2.set_ylim(0, 1)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("confidence")
    ax.set_ylabel("share of voxels whose label is right")
    ax.set_title(f"{title}\nECE {metrics.binary_ece(conf, correct):.3f}", fontsize=9)
    ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "reliability.png", dpi=110)
    plt.close(fig)

    cov, acc = metrics.risk_coverage(conf, correct)
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot(cov, acc, label=f"by confidence (AURC {metrics.aurc(conf, correct):.3f})")
    c_opt, a_opt = metrics.risk_coverage(correct.astype(float), correct)
    ax.plot(c_opt, a_opt, "k:", label=f"a perfect ranking (AURC {metrics.aurc(correct.astype(float), correct):.3f})")
    ax.axhline(float(np.mean(correct)), color="0.5", lw=1, label="no ranking")
    ax.set_xlabel("coverage (share of voxels kept, most confident first)")
    ax.set_ylabel("accuracy of the voxels kept")
    ax.set_ylim(0, 1.01)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "risk_coverage.png", dpi=110)
    plt.close(fig)


def _f(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


class _EvalPipeline(MapBuildPipeline):
    """map-build's pipeline that also hands every fused frame to a :class:`SemanticScorer`
    (``fixed``: a map read from a file; frames are then only perceived and scored, and no map,
    PLY or checkpoint is written)."""

    def __init__(self, cfg: BuildConfig, labels: LabelFolder, class_map: str | None,
                 fixed=None, **kw) -> None:  # fmt: skip
        super().__init__(cfg, **kw)
        self.label_folder, self.class_map_path, self.fixed = labels, class_map, fixed
        self.fuse_map = fixed is None
        self.scorer: SemanticScorer | None = None

    def _open(self) -> None:
        super()._open()
        if self.fixed is not None and tuple(self.fixed.class_names) != tuple(self.class_names):
            raise ClassMapError(f"the map's {self.fixed.num_classes} classes are not those of the network "
                                f"({self.labelled_by}); give the --segmenter that built it")  # fmt: skip
        cm, net_lut, lab_lut = choose_class_map(self.class_names, self.label_folder.classes,
                                                self.class_map_path)  # fmt: skip
        self.scorer = SemanticScorer(cm, net_lut, lab_lut, self.cfg.mapping.voxel_size_m)

    def _fuse(self, i: int, frame, obs, times: dict[str, float], placed: tuple) -> None:
        labels = self.label_folder.read(frame)  # a bad label file stops before the frame is fused
        if self.fuse_map:
            super()._fuse(i, frame, obs, times, placed)
        bp = placed[0]  # map-build's own back-projection of the frame: the labels reuse its points
        pred = None if obs is None else obs.labels.reshape(labels.shape)
        self.scorer.add_frame(labels, pred, bp.points_world, bp.pixel_index, frame.world_from_sensor)

    def _export(self) -> None:  # a map read from a file is not written over
        if self.fuse_map:
            super()._export()

    def _save_checkpoint(self) -> None:
        if self.fuse_map:
            super()._save_checkpoint()


def run(cfg: BuildConfig, out: Path, labels: str | Path | None = None,
        label_classes: str | Path | None = None, class_map: str | Path | None = None,
        map_path: str | Path | None = None, progress=None) -> dict:  # fmt: skip
    """Build (or read) the map of ``cfg``'s sequence, score it against its labels; writes
    ``results.json`` and the pictures into ``out`` and returns the results."""
    from evmap.mapping.voxel_map import VoxelMap

    out = Path(out)
    seq = Path(cfg.data.sequence)
    folder = LabelFolder(labels or seq / "labels", label_classes)
    cfg.output.out_dir = str(out)
    fixed = None
    if map_path is not None:
        fixed = VoxelMap.load(map_path)
        cfg.mapping.voxel_size_m = float(fixed.voxel_size_m)
    pipe = _EvalPipeline(cfg, folder, str(class_map) if class_map else None, fixed=fixed,
                         progress=progress)  # fmt: skip
    build = pipe.run()
    view = (fixed if fixed is not None else pipe.map).decode()
    sc = pipe.scorer
    res = sc.results(view)
    res.update(
        sequence=str(cfg.data.sequence), frames=build["frames"], segmenter=cfg.perception.segmenter,
        labelled_by=pipe.labelled_by, class_map=sc.class_map.source,
        unmapped_label_classes=sc.class_map.unmapped_labels(folder.classes),
        unmapped_network_classes=sc.class_map.unmapped_network(pipe.class_names),
        map=str(map_path) if map_path else str(out / "map.npz"),
        mean_alpha=build.get("mean_alpha"), voxel_size_m=cfg.mapping.voxel_size_m,
        perceive_ms=build.get("stage_ms_per_frame", {}).get("perceive"),
    )
    out.mkdir(parents=True, exist_ok=True)
    from ..stages.clock import finite as _finite

    res = _finite(res)  # NaN (a class never seen) as null: strict JSON
    cal = (fixed if fixed is not None else pipe.map).calibration
    res["confidence"]["calibration"] = cal.fitted_with if cal is not None else None
    res["line"] = summary_line(res)
    (out / "results.json").write_text(json.dumps(res, indent=2))
    _pictures(res, sc, view, out)
    what = "calibrated" if cal is not None else f"uncalibrated: {UNCALIBRATED}"
    confidence_pictures(sc._confidence, sc._correct, out, f"{pipe.perception.kind}: confidence ({what})")
    return res


def summary_line(res: dict) -> str:
    """One line of a :func:`run` result: mIoU, then the confidence's calibration and ranking."""
    return (f"voxel mIoU {res['voxel_miou']:.3f}, " + metrics.report_line(res["confidence"])
            + f" [{res['voxels_labelled']} labelled voxels]")


def _pictures(res: dict, sc: SemanticScorer, view, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names, cols = res["classes"], res["confusion_columns"]
    conf = np.asarray(res["voxel_confusion"], np.float64)
    rows = conf / np.maximum(conf.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(8, 7))
    ax.imshow(rows, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(cols)), cols, rotation=90)
    ax.set_yticks(range(len(names)), names)
    ax.set_xlabel("map says")
    ax.set_ylabel("label")
    ax.set_title(f"voxel confusion (row-normalised), voxel mIoU {res['voxel_miou']:.3f}")
    for r in range(len(names)):
        for c in range(len(cols)):
            if rows[r, c] >= 0.05:
                ax.text(c, r, f"{rows[r, c]:.2f}", ha="center", va="center", fontsize=6,
                        color="white" if rows[r, c] > 0.5 else "black")  # fmt: skip
    fig.tight_layout()
    fig.savefig(out / "confusion.png", dpi=110)
    plt.close(fig)

    scored = res["scored_classes"]
    fig, ax = plt.subplots(figsize=(8, 4))
    x = np.arange(len(scored))
    v = [res["per_class"][n]["voxel_iou"] or 0.0 for n in scored]
    p = [res["per_class"][n]["pixel_iou"] or 0.0 for n in scored]
    ax.bar(x - 0.2, p, 0.4, label="pixel IoU (per frame, pooled)")
    ax.bar(x + 0.2, v, 0.4, label="voxel IoU (fused map)")
    ax.set_xticks(x, scored, rotation=45, ha="right")
    ax.set_ylim(0, 1)
    ax.legend()
    ax.set_title(res["labelled_by"])
    fig.tight_layout()
    fig.savefig(out / "per_class_iou.png", dpi=110)
    plt.close(fig)

    up = np.mean(sc.ups, 0) if sc.ups else np.array([0.0, 0.0, 1.0])
    up /= max(np.linalg.norm(up), 1e-9)
    a = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    c = view.centers
    fig, ax = plt.subplots(figsize=(7, 7))
    other = ~sc._valid
    ax.scatter(c[other] @ a, c[other] @ b, s=1, c="0.8", label="not scored", rasterized=True)
    vc = c[sc._valid]
    for sel, colour, lab in ((sc._correct, "tab:green", "right"), (~sc._correct, "tab:red", "wrong")):
        order = np.argsort(vc[sel] @ up)  # the highest voxel of a column drawn last
        pts = vc[sel][order]
        ax.scatter(pts @ a, pts @ b, s=1, c=colour, label=lab, rasterized=True)
    ax.set_aspect("equal")
    ax.legend(markerscale=8)
    ax.set_title("top view: voxels right / wrong")
    fig.tight_layout()
    fig.savefig(out / "top_view.png", dpi=110)
    plt.close(fig)


def speed(segmenter: str, sequence: str | Path, frames: int, out: Path, input_fit: str = "auto") -> dict:
    """End-to-end ``map-build`` frames/s of ``segmenter`` on the first ``frames`` frames of
    ``sequence`` (default options: overlap on, the shipped α-Net), after a 2-frame warm-up."""
    from ..config import load_config

    def cfg(n, d):
        return load_config(None, {"data": {"sequence": str(sequence), "max_frames": n},
                                  "perception": {"segmenter": segmenter, "input_fit": input_fit},
                                  "output": {"out_dir": str(out / d)}})  # fmt: skip

    MapBuildPipeline(cfg(2, "warmup")).run()
    m = MapBuildPipeline(cfg(frames, "speed")).run()
    return {"frames_per_s": m["frames_per_s"], "perceive_ms": m["stage_ms_per_frame"]["perceive"],
            "frames": m["frames"], "mean_alpha": m["mean_alpha"], "sequence": str(sequence)}  # fmt: skip


TABLE_COLUMNS = (
    ("pixel mIoU", "pixel_miou", "{:.3f}"), ("voxel mIoU", "voxel_miou", "{:.3f}"),
    ("fusion gain", "fusion_gain", "{:+.3f}"), ("voxel acc.", "voxel_accuracy", "{:.3f}"),
    ("ECE (belief)", "voxel_ece_belief", "{:.3f}"), ("AUROC ign. wrong", "auroc_ignorance_wrong", "{:.3f}"),
    ("AUROC confl. wrong", "auroc_conflict_wrong", "{:.3f}"), ("mean α", "mean_alpha", "{:.3f}"),
    ("perceive ms (this seq.)", "perceive_ms", "{:.0f}"),
)  # fmt: skip


def table(segmenters: list[str], cfg: BuildConfig, out: Path, speed_sequence: str | Path | None = None,
          speed_frames: int = 60, photos: list[Path] | None = None, **kw) -> dict:  # fmt: skip
    """:func:`run` for each segmenter (into ``out/NAME``), with the end-to-end speed on
    ``speed_sequence``, the label-free cross-view disagreement on the kitchen that each preset's
    shipped evidence rule was fitted with, and ``photos`` labelled side by side
    (:func:`photo_sheet`); writes ``table.json`` and ``table.md``."""
    import copy

    from ..config import DEFAULT_EVIDENCE

    rows = {}
    for name in segmenters:
        c = copy.deepcopy(cfg)
        c.perception.segmenter = name
        r = run(c, out / name, **kw)
        row = {k: r.get(k) for _, k, _ in TABLE_COLUMNS}
        row["labelled_by"] = r["labelled_by"]
        ev = DEFAULT_EVIDENCE.get(name)
        if ev is not None and ev.is_file():
            held = json.loads(ev.read_text()).get("held_out", {}).get("after", {})
            row["kitchen_disagree"] = held.get("disagree")
        if speed_sequence is not None:
            s = speed(name, speed_sequence, speed_frames, out / name, c.perception.input_fit)
            row["end_to_end_frames_per_s"] = s["frames_per_s"]
            row["speed_perceive_ms"] = s["perceive_ms"]
        rows[name] = row
    head = ["network", *(t for t, _, _ in TABLE_COLUMNS), "kitchen: disagree with other views",
            "end to end frames/s"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, row in rows.items():
        cells = [name] + [fmt.format(row[k]) if row.get(k) is not None else "–" for _, k, fmt in TABLE_COLUMNS]
        cells.append(f"{100 * row['kitchen_disagree']:.1f} %" if row.get("kitchen_disagree") is not None else "–")
        cells.append(f"{row['end_to_end_frames_per_s']:.1f}" if "end_to_end_frames_per_s" in row else "–")
        lines.append("| " + " | ".join(cells) + " |")
    res = {"sequence": str(cfg.data.sequence), "speed_sequence": str(speed_sequence) if speed_sequence else None,
           "speed_frames": speed_frames, "rows": rows, "markdown": "\n".join(lines)}  # fmt: skip
    if photos:
        path, tops = photo_sheet(segmenters, photos, out, cfg.perception.models)
        res["photos"], res["photo_classes"] = str(path), tops
    (out / "table.json").write_text(json.dumps(res, indent=2))
    (out / "table.md").write_text(res["markdown"] + "\n")
    return res


def photo_sheet(segmenters: list[str], photos: list[Path], out: Path,
                models: str | None = None) -> tuple[Path, dict[str, dict[str, list[str]]]]:  # fmt: skip
    """A picture to judge by eye: each photo (rows) and each segmenter's labels on it (columns,
    ADE20K's palette), with each network's three largest classes; writes ``out/photos.png``.

    Returns:
        The picture's path and, per photo name and segmenter, its three largest classes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch
    from evmap.mapping.voxel_map import palette_for
    from PIL import Image

    from ..perception_loader import SegmenterOptions, load_segmenter

    nets = {n: load_segmenter(n, None, SegmenterOptions(models=models))[:2] for n in segmenters}
    tops: dict[str, dict[str, list[str]]] = {}
    fig, axes = plt.subplots(len(photos), len(nets) + 1, figsize=(2.6 * (len(nets) + 1), 2.2 * len(photos)),
                             squeeze=False)  # fmt: skip
    for r, photo in enumerate(photos):
        rgb = np.asarray(Image.open(photo).convert("RGB"))
        axes[r, 0].imshow(rgb)
        axes[r, 0].set_title(Path(photo).name, fontsize=7)
        x = torch.from_numpy(rgb.copy()).permute(2, 0, 1)[None].float() / 255
        for c, (name, (seg, names)) in enumerate(nets.items(), 1):
            with torch.no_grad():
                lab = seg.logits(x).argmax(1)[0].numpy()
            share = np.bincount(lab.ravel(), minlength=len(names)) / lab.size
            order = np.argsort(share)[::-1][:3]
            tops.setdefault(Path(photo).name, {})[name] = [names[i] for i in order]
            top = ", ".join(f"{names[i]} {share[i]:.2f}" for i in order)
            axes[r, c].imshow(palette_for(names)[lab])
            axes[r, c].set_title(f"{name}: {top}", fontsize=6)
    for ax in axes.ravel():
        ax.axis("off")
    fig.tight_layout()
    path = Path(out) / "photos.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path, tops
