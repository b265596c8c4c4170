"""``map-eval lidar``: a range-image checkpoint on labelled LiDAR scans, per point.

The checkpoint's classes are matched to the sequence's by name (SemanticKITTI's 19 classes → the
shipped model's 10; points of the other classes are left out). Per point: accuracy, mIoU over the
classes present in the labels, IoU per class, ECE of the tempered probabilities, mean ignorance on
correct and wrong points, predicted vs true class shares; with ``car_samples`` the car IoU on KITTI
range-image samples. Then each LiDAR corruption (whole scan,
severity 3, in sectors of the scan): accuracy, and the α-Net's mean α on the points it altered vs the rest with AUROC.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def read_car_sample(path: Path):
    """A KITTI range-image sample ``(64, W, 6)`` (x, y, z, intensity, range, label) as a ``Frame``
    of its returns, with ``labels`` 1 on car points and 0 elsewhere."""
    from evmap.datasets import DatasetError, Frame

    try:
        a = np.load(path)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: not a readable .npy array ({exc})") from None
    if a.ndim != 3 or a.shape[0] != 64 or a.shape[2] != 6 or not np.isfinite(a).all():
        raise DatasetError(f"{path}: expected a finite (64, W, 6) range image, got {a.shape}")
    returns = a[a[..., 4] > 0]  # (N, 6), the pixels with a return
    return Frame(index=0, timestamp_s=0.0, points=np.ascontiguousarray(returns[:, :3]),
                 intensity=np.ascontiguousarray(returns[:, 3]), world_from_sensor=np.eye(4),
                 labels=(returns[:, 5] == 1).astype(np.int32))  # fmt: skip


def _knn_point_labels(frame, obs, proj, k: int) -> np.ndarray:
    """Each point's label after 3D-MiniNet's KNN post-processing of ``obs``'s labels (``proj``:
    the scan's projection the observation was made on)."""
    from evmap.perception.mininet3d import knn_labels

    image = proj.to_image(obs.labels.astype(np.int64) + 1)  # 0 = no point; 1 … k the classes
    r = np.linalg.norm(frame.points, axis=1).astype(np.float32)
    return knn_labels(proj.range_m, r, image, proj.rows, proj.cols, k + 1) - 1


def _knn_scores(frame, obs, proj, y, keep, k: int) -> tuple[float, float]:
    """mIoU and accuracy of 3D-MiniNet's labels after its KNN post-processing."""
    from evmap.mapping import metrics

    lab = _knn_point_labels(frame, obs, proj, k)
    return metrics.mean_iou(lab[keep], y[keep], k, present="gt")[0], float((lab[keep] == y[keep]).mean())


def fused_map_scores(sequence: str, kind: str, checkpoint, models, voxel_size_m: float, out: Path,
                     names: tuple[str, ...]) -> dict:  # fmt: skip
    """The sequence mapped as map-build maps it (poses of the sequence, or KISS-ICP), scored per
    voxel against the majority of its points' labels: voxel mIoU over the classes present, IoU
    and mean conflict per class, and the voxels' confidence against being right (``confidence``:
    :func:`evmap.mapping.metrics.uncertainty_report`)."""
    from evmap.mapping import metrics

    from ..config import load_config
    from ..pipeline import MapBuildPipeline
    from ..stages.fuse import mapped as _mapped

    cfg = load_config(None, {"data": {"sequence": str(sequence)},
                             "perception": {"segmenter": kind, "checkpoint": str(checkpoint) if checkpoint else None,
                                            "models": models},
                             "mapping": {"voxel_size_m": voxel_size_m}, "output": {"out_dir": str(out)}})  # fmt: skip
    pipe = MapBuildPipeline(cfg)
    m = pipe.run()
    view = pipe.map.decode()
    y = pipe.gt.labels_for(view.keys) if pipe.gt is not None else np.full(len(view.keys), -1)
    has = y >= 0
    miou, per = metrics.mean_iou(view.labels[has], y[has], len(names), present="gt")
    conflict = np.nan_to_num(view.conflict[has])
    from .eval_semantic import uncertainty_fields

    correct = view.labels[has] == y[has]
    conf = view.confidence[has]
    report = metrics.uncertainty_report(conf, correct, uncertainty_fields(view, has))
    report["calibration"] = pipe.map.calibration.fitted_with if pipe.map.calibration is not None else None

    # the fused map read back at every scan's points: point-weighted, as the per-scan figures
    at_points, hits, n_points = [], 0, 0
    for i in pipe.source.indices:
        frame = pipe.source.sequence[i]
        bp = pipe.backproject(frame)
        found, q = pipe.map.query(bp.points_world)
        yy = _mapped(pipe.fusion.label_map, frame.labels)[bp.pixel_index][found]
        keep = yy >= 0
        at_points.append(metrics.mean_iou(q.labels[keep], yy[keep], len(names), present="gt")[0])
        hits, n_points = hits + int((q.labels[keep] == yy[keep]).sum()), n_points + int(keep.sum())
    return {"voxels": int(has.sum()), "voxel_size_m": voxel_size_m, "frames": m["frames"],
            "voxel_miou": float(miou), "voxel_accuracy": float(correct.mean()),
            "point_miou_per_scan": [float(v) for v in at_points],
            "point_miou_mean": float(np.mean(at_points)), "confidence": report,
            "point_accuracy": hits / max(n_points, 1),
            "_confidence_correct": (conf, correct),
            "iou_per_class": {n: float(v) for n, v in zip(names, per)},
            "mean_conflict_per_class": {n: float(conflict[y[has] == j].mean()) for j, n in enumerate(names)
                                        if (y[has] == j).any()},
            "warnings": m["warnings"]}  # fmt: skip


def car_iou(folder: str | Path, perceiver, names: tuple[str, ...], knn: bool = False) -> dict:
    """Car IoU (car vs everything else) on the KITTI samples in ``folder``, per sample and pooled
    (``knn``: also after 3D-MiniNet's KNN post-processing, ``car_iou_knn``)."""
    from evmap.datasets import DatasetError
    from evmap.datasets.range_image import spherical_projection

    files = sorted(Path(folder).glob("*.npy"))
    if not files:
        raise DatasetError(f"{folder}: no .npy range-image samples")
    if "car" not in names:
        raise ValueError(f"the checkpoint has no class 'car' ({names})")
    car = names.index("car")
    inter = union = ik = uk = 0
    per = {}
    for f in files:
        frame = read_car_sample(f)
        proj = spherical_projection(frame.points, width=2048)
        obs = perceiver.perceive(frame, proj)
        pred = obs.labels == car
        gt = frame.labels == 1
        i, u = int((pred & gt).sum()), int((pred | gt).sum())
        per[f.stem] = i / max(u, 1)
        inter, union = inter + i, union + u
        if knn:
            lab = _knn_point_labels(frame, obs, proj, len(names)) == car
            ik, uk = ik + int((lab & gt).sum()), uk + int((lab | gt).sum())
    out = {"samples": len(files), "car_iou": inter / max(union, 1), "car_iou_per_sample": per}
    if knn:
        out["car_iou_knn"] = ik / max(uk, 1)
    return out


def _open(sequence: str, segmenter: str, checkpoint, models):
    """``(sequence, network, note, loaded perception, label lookup)`` of a LiDAR evaluation."""
    from evmap.datasets import open_sequence

    from ..perception_loader import SegmenterOptions, load_perception, resolve_segmenter
    from ..stages.fuse import label_lookup

    seq = open_sequence(sequence)
    net, note = resolve_segmenter(segmenter, checkpoint, sequence, lidar=True, models=models)
    loaded = load_perception(net, checkpoint, None, SegmenterOptions(backend="torch", lidar=True, models=models))
    if loaded.segmenter.input_kind != "range":
        raise ValueError(f"{loaded.checkpoint}: not a range-image (LiDAR) checkpoint")
    lut = label_lookup(tuple(seq.class_names or ()), loaded.class_names)
    if lut is None:
        raise ValueError(
            f"{sequence}: its classes neither hold nor are held by the checkpoint's {loaded.class_names}"
        )
    return seq, net, note, loaded, lut


def _scan_pass(seq, lut, perceive, k: int, knn: bool, kinds, severity: int):
    """Every scan perceived clean and under each corruption of ``kinds``: the clean points'
    ``(probs, labels, ignorance)``, each scan's α and row, and the corruption tallies."""
    from evmap.datasets import corrupt
    from evmap.mapping import metrics

    from ..stages.fuse import mapped as _mapped

    probs, labels, ign, alphas, scans = [], [], [], [], []
    corrupted = {kind: {"correct": 0, "n": 0, "alpha": [], "mask": []} for kind in kinds}
    for i in range(len(seq)):
        frame = seq[i]
        y = _mapped(lut, frame.labels)
        obs, raw, proj = perceive(frame)
        keep = y >= 0
        probs.append(raw.probs[keep])
        labels.append(y[keep])
        ign.append(raw.ignorance[keep])
        alphas.append(obs.alpha)
        scan = {"points": int(keep.sum()),
                "miou": metrics.mean_iou(raw.labels[keep], y[keep], k, present="gt")[0],
                "accuracy": float((raw.labels[keep] == y[keep]).mean()), "mean_alpha": float(obs.alpha.mean())}  # fmt: skip
        if knn:  # its labels after the KNN post-processing
            scan["knn_miou"], scan["knn_accuracy"] = _knn_scores(frame, raw, proj, y, keep, k)
        scans.append(scan)
        for kind in kinds:
            bad = corrupt(frame, kind, severity, "patches", seed=i)
            y_bad = _mapped(lut, bad.labels)
            o_bad, r_bad, _ = perceive(bad)
            sel = y_bad >= 0
            c = corrupted[kind]
            c["correct"] += int((r_bad.labels[sel] == y_bad[sel]).sum())
            c["n"] += int(sel.sum())
            c["alpha"].append(o_bad.alpha)
            c["mask"].append(
                bad.noise_mask if bad.noise_mask is not None else np.zeros(len(y_bad), bool)
            )
    return (np.concatenate(probs), np.concatenate(labels), np.concatenate(ign)), alphas, scans, corrupted


def _point_scores(p: np.ndarray, y: np.ndarray, u: np.ndarray, names: tuple[str, ...]) -> dict:
    """The clean points' figures: accuracy, mIoU and per class, ECE, ignorance against errors,
    true and predicted class shares."""
    from evmap.mapping import metrics

    k = len(names)
    pred = p.argmax(-1)
    miou, per_class = metrics.mean_iou(pred, y, k, present="gt")
    correct = pred == y
    return {
        "points": int(len(y)),
        "point_accuracy": float(correct.mean()),
        "miou": float(miou),
        "iou_per_class": {n: float(v) for n, v in zip(names, per_class)},
        "ece": metrics.expected_calibration_error(p, y),
        "mean_ignorance_correct": float(u[correct].mean()) if correct.any() else float("nan"),
        "mean_ignorance_wrong": float(u[~correct].mean()) if (~correct).any() else float("nan"),
        "auroc_ignorance_wrong": metrics.auroc(u, ~correct),
        "true_share": {n: float((y == j).mean()) for j, n in enumerate(names)},
        "predicted_share": {n: float((pred == j).mean()) for j, n in enumerate(names)},
    }


def _corruption_scores(corrupted: dict, severity: int) -> dict:
    """Per corruption: accuracy, and α on the altered points against the others."""
    from evmap.mapping import metrics

    out = {}
    for kind, c in corrupted.items():
        a, m = np.concatenate(c["alpha"]), np.concatenate(c["mask"])
        out[kind] = {
            "severity": severity,
            "point_accuracy": c["correct"] / max(c["n"], 1),
            "mean_alpha_altered": float(a[m].mean()) if m.any() else float("nan"),
            "mean_alpha_other": float(a[~m].mean()) if (~m).any() else float("nan"),
            "auroc_altered": metrics.auroc(1 - a, m) if m.any() and (~m).any() else float("nan"),
        }
    return out


def run(sequence: str, out_dir: str | Path, checkpoint: str | None = None,
        kinds: tuple[str, ...] = ("beam_dropout", "lidar_noise"), severity: int = 3,
        car_samples: str | Path | None = None, segmenter: str = "auto",
        voxel_size_m: float = 0.2, models: str | None = None) -> dict:  # fmt: skip
    """Evaluate, write ``results.json`` and return it (with ``car_samples``: also the car IoU on
    those KITTI range-image samples). ``segmenter``: ``evmap`` (a range checkpoint),
    ``mininet3d`` (3D-MiniNet-tiny, also scored after its KNN post-processing), or ``auto``
    (map-build's choice for the sequence). Each scan is read by map-build's rule
    (:func:`~evmap.datasets.lidar_presets.scan_reading`: its sensor, projection, remission scale,
    and the trust of a scan of another sensor). A recorded sequence (one scan or more) is also
    mapped as map-build maps it (``voxel_size_m``) and its fused map scored per voxel, with the
    voxels' confidence (``reliability.png``, ``risk_coverage.png``)."""
    from evmap.datasets.lidar_presets import scan_reading
    from evmap.mapping import metrics
    from evmap.perception.perceiver import Perceiver

    from ..config import PerceptionConfig
    from ..stages.clock import finite as _finite
    from ..stages.trust import FrameTrust

    seq, net, note, loaded, lut = _open(sequence, segmenter, checkpoint, models)
    names = loaded.class_names
    perc = Perceiver(loaded.segmenter, loaded.alpha_net, "scale", loaded.temperature)
    plain = Perceiver(loaded.segmenter, None, "none", loaded.temperature)
    trust = FrameTrust(PerceptionConfig(), perc)  # map-build's defaults: a scan of another sensor trusted less
    sensors: list[str | None] = []

    def perceive(frame):
        # map-build's rule (datasets.lidar_presets.scan_reading): the sensor, the projection, the
        # remission's scale; then map-build's frame trust
        r = scan_reading(frame, "auto", 2048, estimate=net == "mininet3d")
        sensors.append(r.mismatch)
        obs = trust.apply(frame.index, r.frame, perc.perceive(r.frame, r.projection), r.mismatch)
        return obs, plain.perceive(r.frame, r.projection), r.projection

    (p, y, u), alphas, scans, corrupted = _scan_pass(seq, lut, perceive, len(names), net == "mininet3d",
                                                     kinds, severity)  # fmt: skip
    points = _point_scores(p, y, u, names)
    res = {
        "sequence": sequence,
        "segmenter": net,
        "note": note,
        "checkpoint": str(loaded.checkpoint),
        "temperature": loaded.temperature,
        "class_names": list(names),
        **{key: points[key] for key in ("points", "point_accuracy", "miou", "iou_per_class", "ece",
                                        "mean_ignorance_correct", "mean_ignorance_wrong", "auroc_ignorance_wrong")},
        "mean_alpha": float(np.concatenate(alphas).mean()),
        "scans": scans,
        "scan_miou_mean": float(np.mean([s["miou"] for s in scans])),
        "true_share": points["true_share"],
        "predicted_share": points["predicted_share"],
        "corrupted": _corruption_scores(corrupted, severity),
    }  # fmt: skip
    if scans and "knn_miou" in scans[0]:
        res["scan_knn_miou_mean"] = float(np.mean([s["knn_miou"] for s in scans]))
    if car_samples is not None:
        res["car_samples"] = {"folder": str(car_samples), **car_iou(car_samples, plain, names, net == "mininet3d")}
    out = Path(out_dir)
    mismatched = sorted({m for m in sensors if m is not None})
    res["sensor_mismatch"] = mismatched[0] if mismatched else None
    out.mkdir(parents=True, exist_ok=True)
    if not str(sequence).startswith("synthetic://"):
        res["fused"] = fused_map_scores(sequence, net, checkpoint, models, voxel_size_m, out / "map", names)
        conf_correct = res["fused"].pop("_confidence_correct")
        res["line"] = (f"fused map at {voxel_size_m:g} m: voxel accuracy {res['fused']['voxel_accuracy']:.3f}, "
                       + metrics.report_line(res["fused"]["confidence"]))  # fmt: skip
        from .eval_semantic import confidence_pictures

        confidence_pictures(*conf_correct, out, f"{net}: voxel confidence")
    (out / "results.json").write_text(json.dumps(_finite(res), indent=2))
    return res
