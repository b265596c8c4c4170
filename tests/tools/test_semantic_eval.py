"""map-eval semantic: class maps, the scores against hand-computed and independently computed
values, the real Replica sequence, and one-line refusals of bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from evmap.mapping.class_map import ClassMap, ClassMapError, read_label_classes
from evmap.tools.cli import eval_app
from evmap.tools.lab.eval_semantic import binary_ece, confusion, iou_per_class
from PIL import Image
from typer.testing import CliRunner

runner = CliRunner()


def _classmap(tmp_path, text: str):
    p = tmp_path / "map.txt"
    p.write_text(text)
    return p


def test_class_map_tables_and_refusals(tmp_path):
    cm = ClassMap.read(_classmap(tmp_path, "# eval: net | labels\nA: a, c | x\n\nB: b | y, z  # two\n"))
    assert cm.names == ("A", "B")
    assert cm.network_lut(("a", "b", "c", "d")).tolist() == [0, 1, 0, -1]
    lut = cm.label_lut({0: "x", 1: "y", 2: "z", 7: "w"})
    assert lut[[0, 1, 2, 7, 255]].tolist() == [0, 1, 1, -1, -1]
    assert cm.unmapped_labels({0: "x", 1: "y", 2: "z", 7: "w"}) == ["w"]
    assert cm.unmapped_network(("a", "b", "c", "d")) == ["d"]
    with pytest.raises(ClassMapError, match="network class 'c' .* not one of the network's 2 classes"):
        cm.network_lut(("a", "b"))
    with pytest.raises(ClassMapError, match="label class 'z' .* not in the labels' 2 classes"):
        cm.label_lut({0: "x", 1: "y"})
    for bad, msg in (("A a | x\n", "expected 'class: network"), ("A: | x\n", "needs a name"),
                     ("A: a | x\nB: a | y\n", "network class 'a' is named twice"), ("# none\n", "names no class")):  # fmt: skip
        with pytest.raises(ClassMapError, match=msg):
            ClassMap.read(_classmap(tmp_path, bad))
    (tmp_path / "c.txt").write_text("3 wall\n5 floor\n")
    assert read_label_classes(tmp_path / "c.txt") == {3: "wall", 5: "floor"}
    (tmp_path / "c.txt").write_text("wall\nfloor\n")
    assert read_label_classes(tmp_path / "c.txt") == {0: "wall", 1: "floor"}


def test_scores_by_hand():
    # labels (rows) A A B B; predictions A B B other
    c = confusion(np.array([0, 0, 1, 1]), np.array([0, 1, 1, 2]), 2)
    assert c.tolist() == [[1, 1, 0], [0, 1, 1]]
    # A: tp 1, fn 1, fp 0 -> 1/2; B: tp 1, fn 1, fp 1 -> 1/3
    assert np.allclose(iou_per_class(c), [1 / 2, 1 / 3])
    # bins of 1/2: {0.2 wrong, 0.4 right} -> |0.5 - 0.3|; {0.9 right, 1.0 right} -> |1 - 0.95|
    assert binary_ece(np.array([0.2, 0.4, 0.9, 1.0]), np.array([0, 1, 1, 1]), 2) == pytest.approx(
        (2 * 0.2 + 2 * 0.05) / 4
    )


def _scene(tmp_path, label_shape=(8, 8)):
    """Two 8×8 RGB-D frames of a plane 1 m away (4×4 voxels of 2 cm, 2×2 pixels each), labels
    in x/y/z/w (255 void), label predictions in a/b/c; class map A: a | x, B: b | y, z."""
    seq, pred = tmp_path / "seq", tmp_path / "pred"
    (seq / "labels").mkdir(parents=True)
    pred.mkdir()
    np.savetxt(seq / "camera-intrinsics.txt", [[100, 0, 3.5], [0, 100, 3.5], [0, 0, 1]])
    rng = np.random.default_rng(3)
    labels, preds = [], []
    for i in range(2):
        stem = f"frame-{i:06d}"
        Image.fromarray(np.full((8, 8, 3), 100, np.uint8)).save(seq / f"{stem}.color.png")
        Image.fromarray(np.full((8, 8), 1000, np.uint16)).save(seq / f"{stem}.depth.png")
        np.savetxt(seq / f"{stem}.pose.txt", np.eye(4))
        lab = rng.choice([0, 1, 2, 7, 255], size=label_shape, p=[0.35, 0.25, 0.15, 0.15, 0.1])
        pr = rng.choice([0, 1, 2], size=(8, 8), p=[0.5, 0.3, 0.2])
        Image.fromarray(lab.astype(np.uint8)).save(seq / "labels" / f"{stem}.label.png")
        Image.fromarray(pr.astype(np.uint8)).save(pred / f"{stem}.png")
        labels.append(lab)
        preds.append(pr)
    (seq / "labels" / "classes.txt").write_text("0 x\n1 y\n2 z\n7 w\n")
    (pred / "classes.txt").write_text("a\nb\nc\n")
    cm = _classmap(tmp_path, "A: a | x\nB: b | y, z\n")
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(f"perception:\n  predictions: {pred}\nmapping:\n  voxel_size_m: 0.02\n")
    return seq, cm, cfg, labels, preds


def _independent_miou(pixels_per_voxel, map_label_of, share_min=0.005):
    """mIoU from per-voxel lists of evaluation labels (−2 = unmapped) and the map's labels."""
    gt, pr = [], []
    for key, labs in pixels_per_voxel.items():
        labs = [x for x in labs if x != -1]
        if not labs:
            continue
        vals, counts = np.unique(labs, return_counts=True)  # sorted: a tie takes the lowest
        major = vals[np.argmax(counts)]
        if major == -2 or major >= 2:  # unmapped majority: left out
            continue
        gt.append(major)
        pr.append(map_label_of[key])
    gt, pr = np.array(gt), np.array(pr)
    ious, n = [], len(gt)
    for c in range(2):
        if (gt == c).sum() / n < share_min:
            continue
        tp = ((gt == c) & (pr == c)).sum()
        ious.append(tp / ((gt == c) | (pr == c)).sum())
    return float(np.mean(ious)), float((gt == pr).mean())


def test_semantic_eval_matches_an_independent_computation(tmp_path):
    from evmap.mapping.voxel_map import VoxelMap

    seq, cm, cfg, labels, preds = _scene(tmp_path)
    out = tmp_path / "out"
    res = runner.invoke(eval_app, ["semantic", str(seq), "--class-map", str(cm), "--config", str(cfg),
                                   "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    line = res.output.strip().splitlines()[-1]
    assert "voxel mIoU" in line
    r = json.loads((out / "results.json").read_text())
    assert r["unmapped_label_classes"] == ["w"] and r["unmapped_network_classes"] == ["c"]
    # the independent computation: pixel (u, v) of either frame lies at x = (u − 3.5) cm
    to_eval = {0: 0, 1: 1, 2: 1, 7: -2, 255: -1}
    net_eval = {0: 0, 1: 1, 2: 2}  # c = other (2)
    vm = VoxelMap.load(out / "map.npz").decode()
    map_label = {tuple(np.floor(c / 0.02 + 1e-9).astype(int)): net_eval[int(lab)] for c, lab in zip(vm.centers, vm.labels)}  # fmt: skip
    per_voxel: dict = {}
    for lab in labels:
        for v in range(8):
            for u in range(8):
                key = (int(np.floor((u - 3.5) / 100 / 0.02)), int(np.floor((v - 3.5) / 100 / 0.02)), 50)
                per_voxel.setdefault(key, []).append(to_eval[int(lab[v, u])])
    miou, acc = _independent_miou(per_voxel, map_label)
    assert r["voxel_miou"] == pytest.approx(miou, abs=1e-12)
    assert r["voxel_accuracy"] == pytest.approx(acc, abs=1e-12)
    # pixel mIoU pooled over both frames, on the same classes
    y = np.concatenate([np.vectorize(to_eval.get)(lab).ravel() for lab in labels])
    p = np.concatenate([np.vectorize(net_eval.get)(pr).ravel() for pr in preds])
    keep = y >= 0
    ious = [((y[keep] == c) & (p[keep] == c)).sum() / ((y[keep] == c) | (p[keep] == c)).sum() for c in (0, 1)]
    assert r["pixel_miou"] == pytest.approx(np.mean(ious), abs=1e-12)
    assert r["fusion_gain"] == pytest.approx(r["voxel_miou"] - r["pixel_miou"])
    for name in ("confusion.png", "per_class_iou.png", "top_view.png"):
        assert (out / name).stat().st_size > 1000
    # the saved map scored again (--map): the same figures, the map file left as it was
    before = (out / "map.npz").read_bytes()
    res = runner.invoke(eval_app, ["semantic", str(seq), "--class-map", str(cm), "--config", str(cfg),
                                   "--map", str(out / "map.npz"), "--out", str(tmp_path / "again")])  # fmt: skip
    assert res.exit_code == 0, res.output
    again = json.loads((tmp_path / "again" / "results.json").read_text())
    assert again["voxel_miou"] == r["voxel_miou"] and again["pixel_miou"] == r["pixel_miou"]
    assert (out / "map.npz").read_bytes() == before and not (tmp_path / "again" / "map.npz").exists()


@pytest.mark.parametrize("case", ["unknown class", "wrong size", "missing label"])
def test_semantic_eval_bad_input_is_one_line(tmp_path, case):
    seq, cm, cfg, *_ = _scene(tmp_path, (6, 8) if case == "wrong size" else (8, 8))
    if case == "unknown class":
        cm.write_text("A: a | x\nB: b | sofa\n")
    if case == "missing label":
        (seq / "labels" / "frame-000001.label.png").unlink()
    res = runner.invoke(eval_app, ["semantic", str(seq), "--class-map", str(cm), "--config", str(cfg),
                                   "--out", str(tmp_path / "out")])  # fmt: skip
    assert res.exit_code == 2
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("map-eval: error:"), res.output
    want = {"unknown class": "label class 'sofa'", "wrong size": "labels are 8x6, the frame is 8x8",
            "missing label": "frame 1: no label file"}[case]  # fmt: skip
    assert want in lines[0]


def test_semantic_eval_on_replica(shared_data, shared_models, tmp_path):
    """The real sequence with the default network: the printed voxel mIoU is the one an
    independent back-projection of the labels gives for the saved map."""
    from evmap.datasets import open_sequence
    from evmap.mapping.voxel_map import VoxelMap

    seq_dir = shared_data / "replica-office0-sem"
    out = tmp_path / "rep"
    res = runner.invoke(eval_app, ["semantic", str(seq_dir), "--stride", "4", "--out", str(out)])
    assert res.exit_code == 0, res.output
    r = json.loads((out / "results.json").read_text())
    assert r["class_map"].endswith("classmap_ade20k_replica.txt") and r["frames"] == 11
    assert f"voxel mIoU {r['voxel_miou']:.3f}" in res.output
    names = dict(read_label_classes(seq_dir / "labels" / "classes.txt"))
    issue = {"wall": ["wall"], "floor": ["floor"], "ceiling": ["ceiling"], "window": ["window"],
             "cabinet": ["cabinet", "base-cabinet", "wall-cabinet"], "door": ["door"],
             "table": ["table", "desk"], "chair": ["chair"], "sofa": ["sofa"], "shelf": ["shelf"],
             "rug": ["rug", "mat"], "plant": ["indoor-plant"], "curtain": ["blinds", "curtain"],
             "bed": ["bed"], "picture": ["picture"]}  # fmt: skip
    order = list(issue)
    lab_eval = np.full(256, -2)
    for e, items in enumerate(issue.values()):
        for cid, n in names.items():
            if n in items:
                lab_eval[cid] = e
    lab_eval[255] = -1
    net = {"wall": "wall", "floor": "floor", "ceiling": "ceiling", "windowpane": "window",
           "cabinet": "cabinet", "door": "door", "table": "table", "chair": "chair", "sofa": "sofa",
           "armchair": "sofa", "shelf": "shelf", "rug": "rug", "plant": "plant", "curtain": "curtain",
           "bed": "bed", "painting": "picture"}  # fmt: skip
    vm = VoxelMap.load(out / "map.npz")
    net_eval = np.array([order.index(net[n]) if n in net else len(order) for n in vm.class_names])
    view = vm.decode()
    seq = open_sequence(str(seq_dir))
    keys, labs = [], []
    for i in range(0, len(seq), 4):
        f = seq[i]
        stem = f.meta["source"].split("/")[-1]
        y = np.asarray(Image.open(seq_dir / "labels" / f"{stem}.label.png")).astype(int)
        v, u = np.nonzero((f.depth_m > 0.1) & (f.depth_m <= 8.0))
        z = f.depth_m[v, u].astype(np.float64)
        K = f.K
        cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
        world = cam @ f.world_from_sensor[:3, :3].T + f.world_from_sensor[:3, 3]
        keys.append(np.floor(world / 0.05).astype(np.int64))
        labs.append(lab_eval[y[v, u]])
    keys, labs = np.concatenate(keys), np.concatenate(labs)
    keep = labs != -1
    keys, labs = keys[keep], labs[keep] + 2  # -2 (unmapped) -> 0, classes -> 2..
    uk, inv = np.unique(keys, axis=0, return_inverse=True)
    counts = np.zeros((len(uk), len(order) + 2), np.int64)
    np.add.at(counts, (inv.ravel(), labs), 1)
    major = counts.argmax(1) - 2
    vkeys = np.floor(view.centers / 0.05).astype(np.int64)
    idx = {tuple(k): j for j, k in enumerate(uk)}
    rows = [(idx.get(tuple(k), -1), net_eval[lab]) for k, lab in zip(vkeys, view.labels)]
    gt = np.array([major[j] if j >= 0 else -3 for j, _ in rows])
    pr = np.array([p for _, p in rows])
    ok = gt >= 0
    gt, pr = gt[ok], pr[ok]
    ious = [((gt == c) & (pr == c)).sum() / ((gt == c) | (pr == c)).sum()
            for c in range(len(order)) if (gt == c).mean() >= 0.005]  # fmt: skip
    # float rounding can put a point right at a voxel face in the other voxel: a few voxels of 10^4
    assert r["voxel_miou"] == pytest.approx(np.mean(ious), abs=0.003)
    assert r["voxels_labelled"] == pytest.approx(ok.sum(), rel=0.002)
    # the exported confidence scored by hand: ECE over 15 bins, AUROC by pairs
    conf, right = view.confidence[ok].astype(np.float64), gt == pr
    bins = np.clip(np.ceil(conf * 15).astype(int) - 1, 0, 14)
    ece = sum(abs(right[bins == b].mean() - conf[bins == b].mean()) * (bins == b).sum()
              for b in range(15) if (bins == b).any()) / len(conf)  # fmt: skip
    c = r["confidence"]
    assert c["ece"] == pytest.approx(ece, abs=0.005)
    assert c["calibration"]["segmenter"] == "mosaic" and c["calibration"]["frames"] == "0:20"
    w, rr = 1 - conf[~right], 1 - conf[right]
    pairs = ((w[:, None] > rr[None, :]).mean() + 0.5 * (w[:, None] == rr[None, :]).mean())
    assert c["fields"]["1-confidence"]["auroc"] == pytest.approx(pairs, abs=0.005)
    assert f"ECE {c['ece']:.3f}" in res.output
    for name in ("reliability.png", "risk_coverage.png"):
        assert (out / name).stat().st_size > 1000


def test_table_and_photo_sheet(tmp_path, shared_models, shared_data):
    """The table rows are the runs' own results; the photo sheet labels a real photo."""
    from evmap.tools.config import load_config
    from evmap.tools.lab.eval_semantic import photo_sheet, table

    seq, cm, cfg_file, *_ = _scene(tmp_path)
    cfg = load_config(cfg_file, {"data": {"sequence": str(seq)}})
    res = table(["predictions"], cfg, tmp_path / "t", class_map=cm)
    one = json.loads((tmp_path / "t" / "predictions" / "results.json").read_text())
    assert res["rows"]["predictions"]["voxel_miou"] == one["voxel_miou"]
    assert f"| predictions | {one['pixel_miou']:.3f} | {one['voxel_miou']:.3f} |" in (tmp_path / "t" / "table.md").read_text()
    photo = sorted((shared_data / "ade20k-tiny").glob("*.jpg"))[4]  # two armchairs
    sheet, tops = photo_sheet(["mosaic"], [photo], tmp_path)
    assert sheet.is_file() and "armchair" in tops[photo.name]["mosaic"]
