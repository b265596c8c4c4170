"""``map-eval``: the experiments and evaluations (each writes JSON, a report and PNGs)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from ..config import EYES_MARGIN
from .common import (
    VersionOption,
    _fail,
    guarded,
    write_json,
)

eval_app = typer.Typer(
    add_completion=False,
    rich_markup_mode=None,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


# map-eval ----------------------------------------------------------------------------------------


@eval_app.callback()
def _eval_root(show_version: VersionOption = False) -> None:
    """Experiments and evaluations (each writes JSON, a report and PNGs)."""


@eval_app.command("paper-synthetic")
def eval_paper(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path(
        "runs/paper-synthetic"
    ),
    epochs: Annotated[
        int, typer.Option(help="alpha-net training epochs (paper: 120 at lr 1e-4; here lr 5e-2).")
    ] = 600,
    lr: Annotated[
        float, typer.Option(help="alpha-net learning rate (paper: 1e-4; see the report).")
    ] = 5e-2,
    seed: Annotated[int, typer.Option()] = 0,
    seeds: Annotated[
        int, typer.Option(help="Repeat over N seeds; adds statistics.json (t-test, Cohen's d).")
    ] = 1,
) -> None:
    """Reproduce the paper's synthetic experiment (V1-V4, calibration, formulas, alpha statistics)."""
    if seeds < 1:
        _fail("map-eval", "--seeds must be >= 1")

    def run():
        from ..lab.eval_paper import PaperExperimentConfig, run_seeds
        from ..lab.eval_paper import run as run_paper

        cfg = PaperExperimentConfig(epochs=epochs, lr=lr, seed=seed)
        if seeds == 1:
            return run_paper(cfg, out)
        res = run_seeds(cfg, out, seeds)
        st = res["statistics"]["V4_vs_V1"]["ece"]
        typer.echo(f"map-eval: over {seeds} seeds ECE V1 {st['mean_baseline']:.4f} ± {st['std_baseline']:.4f}, "
                   f"V4 {st['mean_method']:.4f} ± {st['std_method']:.4f}, p = {st['p_value']:.3g}, d = {st['cohens_d']:.2f}")  # fmt: skip
        return res["per_seed"][0]

    r = guarded("map-eval", run)
    v1, v4 = r["variants"]["V1"], r["variants"]["V4"]
    typer.echo(f"map-eval: ECE V1 {v1['ece']:.4f} -> V4 {v4['ece']:.4f}; noisy ECE {v1['ece_noisy']:.4f} -> "
               f"{v4['ece_noisy']:.4f}; alpha-noise IoU {r['alpha']['noise_iou']:.4f} (seed {seed}); "
               f"wrote {out}/{'statistics.json and seed_*/' if seeds > 1 else ''}results.json")  # fmt: skip


def eval_main() -> None:
    """Console entry point of ``map-eval``."""
    eval_app()


EvalCheckpointOption = Annotated[
    Path | None, typer.Option(help="Segmenter + alpha-net checkpoint.")
]
MaxFramesOption = Annotated[int | None, typer.Option("--max-frames", "-n")]
CorruptionSeedOption = Annotated[int, typer.Option(help="Seed of the corruptions drawn per frame.")]
SegmenterKindOption = Annotated[str, typer.Option(help="evmap | espnet | ade20k | tflite | onnx.")]
SegmenterWeightsOption = Annotated[
    Path | None, typer.Option(help="Segmenter weights (evmap default: shipped).")
]
SeedsOption = Annotated[
    int,
    typer.Option(
        help="Repeat over N seeds (seed, seed+1, ...); writes statistics.json: mean ± std, "
        "paired t-test and Cohen's d against the baseline variant."
    ),
]


def _with_seeds(
    out: Path, seeds: int, seed: int, baseline: str | None, once, variants_of, metric: str
):
    """Run ``once(seed, out)`` or, for ``seeds > 1``, over seeds with statistics; returns
    ``(result of the single run or None, statistics or None)``."""
    if seeds < 1:
        _fail("map-eval", "--seeds must be >= 1")
    if seeds == 1:
        return guarded("map-eval", lambda: once(seed, out)), None
    from ..lab.seeds import run_seeds, summary_line

    stats = guarded(
        "map-eval",
        lambda: run_seeds(lambda s, d: variants_of(once(s, d)), out, seeds, baseline, seed),
    )
    typer.echo(
        f"map-eval: over {seeds} seeds: {summary_line(stats, metric)}; wrote {out}/statistics.json"
    )
    return None, stats


@eval_app.command("perception")
def eval_perception(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path(
        "runs/eval-perception"
    ),
    sequence: Annotated[str, typer.Option(help="Rendered sequence.")] = "synthetic://room",
    checkpoint: Annotated[
        Path | None, typer.Option(help="Checkpoint whose segmenter is frozen.")
    ] = None,
    epochs: Annotated[int, typer.Option(help="alpha-net epochs per variant.")] = 15,
    eval_frames: Annotated[
        int, typer.Option(help="Held-out frames per corruption and severity.")
    ] = 12,
    seed: Annotated[int, typer.Option()] = 0,
    seeds: SeedsOption = 1,
) -> None:
    """alpha-net logistic vs cnn vs attn per corruption type and severity (Tables 3 and 6 in kind)."""

    def once(s, d):
        from ..lab.eval_perception import run as run_perception

        return run_perception(d, str(checkpoint) if checkpoint else None, sequence, epochs=epochs,
                              eval_frames=eval_frames, seed=s)  # fmt: skip

    r, _ = _with_seeds(out, seeds, seed, "baseline", once, lambda r: r["mean"], "ece")
    if r is None:
        return
    means = "; ".join(f"{n}: mIoU {m['miou']:.3f} ECE {m['ece']:.3f}" for n, m in r["mean"].items())
    typer.echo(f"map-eval: {means}; wrote {out}/results.json")


@eval_app.command("mapping")
def eval_mapping(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/eval-mapping"),
    sequence: Annotated[
        str, typer.Option(help="Labelled sequence.")
    ] = "synthetic://room?n_frames=60&width=320&height=240&seed=11",
    checkpoint: EvalCheckpointOption = None,
    max_frames: MaxFramesOption = None,
    seed: CorruptionSeedOption = 0,
    seeds: SeedsOption = 1,
) -> None:
    """Maps of one corrupted sequence under each discount and fusion rule (voxel mIoU, ECE, conflict)."""

    def once(s, d):
        from ..lab.eval_mapping import run as run_mapping

        return run_mapping(
            d, sequence, str(checkpoint) if checkpoint else None, max_frames=max_frames, seed=s
        )

    r, _ = _with_seeds(
        out, seeds, seed, "none+dempster", once, lambda r: r["variants"], "voxel_ece"
    )
    if r is None:
        return
    rows = "; ".join(
        f"{n}: mIoU {v.get('voxel_miou', float('nan')):.3f}" for n, v in r["variants"].items()
    )
    typer.echo(f"map-eval: {rows}; wrote {out}/table.md")


@eval_app.command("robustness")
def eval_robustness(
    sequence: Annotated[
        str, typer.Argument(help="Any sequence the readers open (labels optional).")
    ],
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/robustness"),
    segmenter: SegmenterKindOption = "evmap",
    checkpoint: SegmenterWeightsOption = None,
    alpha_checkpoint: Annotated[
        list[Path] | None,
        typer.Option(
            help="alpha-nets to compare (repeatable; default: the one shipped for the segmenter)."
        ),
    ] = None,
    frames: Annotated[
        str | None, typer.Option(help="START:STOP frames (e.g. held-out 100:150).")
    ] = None,
    kinds: Annotated[
        str | None, typer.Option(help="Comma-separated corruptions (default: all for the sensor).")
    ] = None,
    severities: Annotated[str, typer.Option(help="Comma-separated severities 1..5.")] = "3,4,5",
    region: Annotated[str, typer.Option(help="patches | full | mixed (per burst).")] = "patches",
    corrupted_fraction: Annotated[float, typer.Option(help="Share of frames inside bursts.")] = 0.3,
    burst_len: Annotated[int, typer.Option(help="Consecutive corrupted frames per burst.")] = 10,
    coverage: Annotated[float, typer.Option(help="Patch coverage of a corrupted frame.")] = 0.3,
    voxel_size: Annotated[float, typer.Option(help="Voxel edge in metres.")] = 0.05,
    discount: Annotated[
        str, typer.Option(help="scale | shafer | linear (how alpha discounts).")
    ] = "scale",
    ema_decay: Annotated[float, typer.Option(help="Decay of the alpha+ema variant.")] = 0.6,
    map_eyes_margin: Annotated[
        float | None,
        typer.Option(
            help="Map trust that also weighs each frame by its appearance distrust above the "
            "recording's own (the 25th percentile of its last 20 frames') by more than this: "
            "variants alpha:NET+map+eyes (what --alpha-map on does), scored beside "
            "alpha:NET+map (--alpha-map map-only)."
        ),
    ] = EYES_MARGIN,
    alpha_scales: Annotated[
        str,
        typer.Option(
            help="full | eyes: with eyes, also alpha:NET+map+eyes+scales, the variant with map "
            "trust and the eyes on the alpha the eyes choose the scale of (--alpha-scales eyes)."
        ),
    ] = "full",
    alpha_working_scale: Annotated[
        int,
        typer.Option(
            help="Also score each image alpha-net as map-build --alpha-working-scale N runs it "
            "(variants NET@N: the frames shrunk to a shorter side of N pixels for the alpha-net); 0: off."
        ),
    ] = 0,
    seed: Annotated[int, typer.Option(help="Seed of the burst schedule and corruptions.")] = 0,
    seeds: SeedsOption = 1,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """Maps of a sequence corrupted in bursts against its clean map: none / global / oracle mask /
    alpha-nets (+EMA); agreement, gap closed, voxel ECE, AUROC of 1 - alpha per pixel."""
    if alpha_working_scale and alpha_working_scale < 16:
        _fail("map-eval", f"--alpha-working-scale must be 0 (off) or at least 16, got {alpha_working_scale}")
    if alpha_scales not in ("full", "eyes"):
        _fail("map-eval", f"--alpha-scales must be full or eyes, got {alpha_scales!r}")
    if alpha_scales == "eyes" and map_eyes_margin is None:
        _fail("map-eval", "--alpha-scales eyes is measured with the eyes: keep --map-eyes-margin")

    def once(s, d):
        from ..lab.eval_robustness import run as run_robustness

        def progress(i, n):
            if not quiet and (i == n or i % 10 == 0):
                typer.echo(f"frame {i}/{n}", err=True)

        return run_robustness(d, sequence, segmenter, str(checkpoint) if checkpoint else None,
                              [str(p) for p in alpha_checkpoint] if alpha_checkpoint else None, frames,
                              tuple(x for x in kinds.split(",") if x) if kinds else None,
                              tuple(int(x) for x in severities.split(",")), region, corrupted_fraction,
                              burst_len, coverage, voxel_size, discount, 0.5, ema_decay, s, progress,
                              map_eyes_margin, alpha_scales == "eyes", alpha_working_scale)  # fmt: skip

    def variants_of(r):
        rows = {
            n: {k: v for k, v in row.items() if isinstance(v, (int, float))}
            for n, row in r["variants"].items()
        }
        for name, p in r["pixel"].items():
            rows.setdefault(f"alpha:{name}", {}).update(
                {k: v for k, v in p.items() if isinstance(v, float)}
            )
        for name, f in r.get("map_trust_frames", {}).items():  # map trust frame by frame
            rows.setdefault(f"alpha:{name}", {}).update(
                {f"map_trust_{k}": float(v) for k, v in f["summary"].items()}
            )
        return rows

    r, _ = _with_seeds(out, seeds, seed, "none", once, variants_of, "agreement_corrupted")
    if r is None:
        return
    v = r["variants"]
    parts = [f"{n}: agreement {row.get('agreement_corrupted', float('nan')):.3f}"
             + (f" (gap closed {row['gap_closed_corrupted']:.2f})" if n.startswith("alpha") and "gap_closed_corrupted" in row else "")
             for n, row in v.items() if n != "reference"]  # fmt: skip
    pix = "; ".join(f"{n}: AUROC corrupted {p.get('auroc_corrupted', float('nan')):.3f}, label changed "
                    f"{p.get('auroc_label_changed', float('nan')):.3f}, clean alpha {p.get('mean_alpha_clean_frames', float('nan')):.3f}"
                    for n, p in r["pixel"].items())  # fmt: skip
    typer.echo(f"map-eval: {'; '.join(parts)}; {pix}; wrote {out}/table.md")


@eval_app.command("trust-bounds")
def eval_trust_bounds(
    sequence: Annotated[str, typer.Argument(help="A camera sequence (labels not needed).")],
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/trust-bounds"),
    segmenter: SegmenterKindOption = "evmap",
    checkpoint: SegmenterWeightsOption = None,
    alpha_checkpoint: Annotated[
        Path | None,
        typer.Option(help="The alpha-net (default: the one shipped for the segmenter)."),
    ] = None,
    frames: Annotated[str | None, typer.Option(help="START:STOP frames.")] = None,
    kinds: Annotated[
        str | None, typer.Option(help="Comma-separated image corruptions (default: the five).")
    ] = None,
    severities: Annotated[str, typer.Option(help="Comma-separated severities 1..5.")] = "3,4,5",
    coverage: Annotated[float, typer.Option(help="Patch coverage of a corrupted frame.")] = 0.3,
    band: Annotated[int, typer.Option(help="Border band left out, pixels each side.")] = 8,
    stride: Annotated[int, typer.Option(help="Take every STRIDE-th row and column.")] = 4,
    seed: Annotated[int, typer.Option(help="Seed of the patches and corruptions.")] = 0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """How far per-pixel trust can go on patches: AUROC of 1 - alpha per kind (also away from the
    patch borders), faint patch pixels, and reference scores for the changed labels (exact mask,
    segmenter doubt, their mixes)."""
    from ..lab.eval_trust_bounds import run

    def progress(i, n):
        if not quiet and (i == n or i % 20 == 0):
            typer.echo(f"copy {i}/{n}", err=True)

    r = guarded("map-eval", lambda: run(
        out, sequence, segmenter, str(checkpoint) if checkpoint else None,
        str(alpha_checkpoint) if alpha_checkpoint else None, frames,
        tuple(x for x in kinds.split(",") if x) if kinds else None,
        tuple(int(x) for x in severities.split(",")), coverage, band, stride=stride, seed=seed,
        progress=progress))  # fmt: skip
    p, c = r["pooled"], r["changed_labels"]
    typer.echo(
        f"map-eval: AUROC corrupted {p['auroc_corrupted']:.3f} (away from borders "
        f"{p['auroc_corrupted_away_from_borders']:.3f}), label changed {c['alpha']:.3f}; exact mask "
        f"+ doubt reaches {c['exact_mask_plus_doubt']['auroc']:.3f} on changed labels; wrote {out}/table.md"
    )


@eval_app.command("selectivity")
def eval_selectivity(
    json_out: Annotated[Path, typer.Option("--json", help="Results file.")] = Path(
        "runs/selectivity.json"
    ),
    segmenter: SegmenterKindOption = "evmap",
    checkpoint: SegmenterWeightsOption = None,
    alpha_checkpoint: Annotated[
        list[Path] | None,
        typer.Option(
            help="alpha-nets to score (repeatable; default: the one shipped for the segmenter)."
        ),
    ] = None,
    shared: Annotated[
        Path, typer.Option(help="The shared data folder (its data/ holds the image sets).")
    ] = Path("../shared"),
    models: Annotated[str | None, typer.Option(help="Pretrained models folder.")] = None,
    alpha_scales: Annotated[
        str,
        typer.Option(
            help="full | eyes: with eyes, each image-only alpha-net also as --alpha-scales eyes "
            "fuses it (the recordings frame by frame in order; a photo alone keeps its own size)."
        ),
    ] = "full",
) -> None:
    """Trust on clean frames of scenes and cameras the alpha-nets never saw, at full, half and
    quarter size: 7-Scenes kitchen 100-149, the ADE20K photos, the Cityscapes frame, Replica office_0,
    a dark rendered room."""
    from ..lab.eval_selectivity import run

    if alpha_scales not in ("full", "eyes"):
        _fail("map-eval", f"--alpha-scales must be full or eyes, got {alpha_scales!r}")
    r = guarded("map-eval", lambda: run(segmenter, [str(p) for p in alpha_checkpoint] if alpha_checkpoint
                                        else None, json_out, shared, models,
                                        str(checkpoint) if checkpoint else None, alpha_scales == "eyes"))  # fmt: skip
    for variant, sets in r.items():
        typer.echo(f"map-eval: {variant}")
        for name, f in sets.items():
            ok = "met" if f["meets_clean_target"] and f["meets_resolution_target"] else "missed"
            typer.echo(f"  {name}: mean alpha {f['mean_alpha']:.3f} (half size {f['mean_alpha_half_size']:.3f}, "
                       f"quarter size {f['mean_alpha_quarter_size']:.3f}, lowest image {f['lowest_image_alpha']:.3f}); {ok}")  # fmt: skip
    typer.echo(f"map-eval: wrote {json_out}")


@eval_app.command("lidar")
def eval_lidar(
    sequence: Annotated[
        str,
        typer.Argument(
            help="A labelled LiDAR sequence (SemanticKITTI folder, synthetic://drive-lidar, synthetic://street-lidar)."
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/eval-lidar"),
    checkpoint: Annotated[
        Path | None, typer.Option(help="Range checkpoint (default: the shipped LiDAR one).")
    ] = None,
    car_samples: Annotated[
        Path | None,
        typer.Option(
            help="Folder of KITTI (64, W, 6) range-image samples with car labels: also score car IoU there."
        ),
    ] = None,
    segmenter: Annotated[
        str, typer.Option(help="auto | mininet3d | evmap (auto: map-build's choice for LiDAR scans).")
    ] = "auto",
    voxel_size: Annotated[
        float, typer.Option(help="Voxel size (m) of the fused map of a sequence of several scans.")
    ] = 0.2,
    models: Annotated[Path | None, typer.Option(help="As map-build --models.")] = None,
) -> None:
    """Per-point mIoU, ECE, IoU per class and alpha under LiDAR corruptions of a range network; a
    sequence of several scans also mapped and scored per voxel."""

    def once():
        from ..lab.eval_lidar import run

        return run(sequence, out, str(checkpoint) if checkpoint else None, car_samples=car_samples,
                   segmenter=segmenter, voxel_size_m=voxel_size, models=str(models) if models else None)  # fmt: skip

    r = guarded("map-eval", once)
    per = ", ".join(f"{n} {v:.2f}" for n, v in r["iou_per_class"].items() if v == v)
    typer.echo(f"map-eval: {r['points']} points, accuracy {r['point_accuracy']:.3f}, mIoU {r['miou']:.3f}, "
               f"ECE {r['ece']:.3f}, ignorance {r['mean_ignorance_correct']:.3f} right / {r['mean_ignorance_wrong']:.3f} wrong "
               f"(IoU: {per}); wrote {out}/results.json")  # fmt: skip
    scans = ", ".join(f"{s['miou']:.3f}" + (f" (KNN {s['knn_miou']:.3f})" if "knn_miou" in s else "") for s in r["scans"])
    typer.echo(f"map-eval: {r['segmenter']}: per-scan point mIoU {scans}; AUROC of ignorance for wrong points "
               f"{r['auroc_ignorance_wrong']:.3f}, mean alpha {r['mean_alpha']:.3f}")  # fmt: skip
    if "fused" in r:
        f = r["fused"]
        typer.echo(f"map-eval: fused map of {f['frames']} scans ({f['voxel_size_m']:g} m voxels): voxel mIoU "
                   f"{f['voxel_miou']:.3f} over {f['voxels']} voxels; read back at each scan's points: mIoU "
                   f"{f['point_miou_mean']:.3f} (each scan alone: {r['scan_miou_mean']:.3f}), accuracy "
                   f"{f['point_accuracy']:.3f} (each scan alone: {r['point_accuracy']:.3f})")  # fmt: skip
        typer.echo(f"map-eval: {r['line']}; wrote {out}/reliability.png, {out}/risk_coverage.png")
    if "car_samples" in r:
        c = r["car_samples"]
        knn = f" (KNN {c['car_iou_knn']:.3f})" if "car_iou_knn" in c else ""
        typer.echo(f"map-eval: car IoU {c['car_iou']:.3f}{knn} on the {c['samples']} samples in {c['folder']}")
    for kind, c in r["corrupted"].items():
        typer.echo(f"map-eval: {kind} severity {c['severity']}: accuracy {c['point_accuracy']:.3f}, mean alpha "
                   f"{c['mean_alpha_altered']:.3f} on altered points vs {c['mean_alpha_other']:.3f}")  # fmt: skip


@eval_app.command("semantic")
def eval_semantic(
    sequence: Annotated[str, typer.Argument(help="A posed RGB-D sequence with per-pixel labels.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/eval-semantic"),
    labels: Annotated[
        Path | None, typer.Option(help="Label images (default: SEQ/labels/), FRAME.label.png, 255 = void.")
    ] = None,
    label_classes: Annotated[
        Path | None, typer.Option(help="The labels' classes.txt ('id name' lines; default: LABELS/classes.txt).")
    ] = None,
    class_map: Annotated[
        Path | None,
        typer.Option(help="Class map 'class: network classes | label classes' (default: the shipped "
                     "map that fits, e.g. ADE20K <-> Replica; else the shared names)."),
    ] = None,
    map_file: Annotated[
        Path | None, typer.Option("--map", help="Score this map.npz instead of building one.")
    ] = None,
    segmenter: Annotated[
        str | None,
        typer.Option(help="As map-build --segmenter (default: --config's, else auto, map-build's "
                     "default); a comma-separated list scores each and writes table.md / table.json."),
    ] = None,
    speed_sequence: Annotated[
        Path | None,
        typer.Option(help="With a list: also time map-build end to end on this recording (e.g. the "
                     "640x480 kitchen)."),
    ] = None,
    speed_frames: Annotated[int, typer.Option(help="Frames of --speed-sequence to time.")] = 60,
    photos: Annotated[
        Path | None,
        typer.Option(help="With a list: a folder of photos (.jpg/.png) to label side by side (OUT/photos.png)."),
    ] = None,
    checkpoint: Annotated[Path | None, typer.Option(help="As map-build --checkpoint.")] = None,
    models: Annotated[Path | None, typer.Option(help="As map-build --models.")] = None,
    input_fit: Annotated[str | None, typer.Option(help="As map-build --input-fit (default: --config's, else auto).")] = None,
    evidence_calibration: Annotated[
        str | None, typer.Option(help="As map-build --evidence-calibration.")
    ] = None,
    discount: Annotated[str | None, typer.Option(help="As map-build --discount.")] = None,
    config: Annotated[
        Path | None, typer.Option(help="A map-build YAML config (the options above override it).")
    ] = None,
    max_frames: MaxFramesOption = None,
    stride: Annotated[int, typer.Option(help="Use every N-th frame.")] = 1,
    frames: Annotated[str | None, typer.Option(help="START:STOP positions of the frames (default: all).")] = None,
    fusion: Annotated[str | None, typer.Option(help="As map-build --fusion.")] = None,
    map_calibration: Annotated[str | None, typer.Option(help="As map-build --map-calibration (auto | off | FILE).")] = None,
) -> None:
    """Voxel mIoU of a map against per-pixel labels, beside the network's pixel mIoU on the same
    frames, and how well the map's confidence and uncertainty fields point at its wrong voxels
    (ECE, AUROC, AUPR, AURC; reliability.png, risk_coverage.png)."""

    def once():
        from ..config import load_config
        from ..lab.eval_semantic import run

        overrides = {
            "data": {"sequence": sequence, "max_frames": max_frames, "stride": stride, "frames": frames},
            "mapping": {"fusion": fusion, "map_calibration": map_calibration},
            "perception": {"segmenter": None if "," in (segmenter or "") else segmenter, "checkpoint": str(checkpoint) if checkpoint else None,
                           "models": str(models) if models else None, "input_fit": input_fit,
                           "evidence_calibration": evidence_calibration, "discount": discount},
            "output": {"out_dir": str(out)},
        }  # fmt: skip
        for section in overrides.values():
            for k in [k for k, v in section.items() if v is None]:
                del section[k]
        cfg = load_config(config, overrides)
        if "," in (segmenter or ""):
            from ..lab.eval_semantic import table

            if map_file is not None:
                raise ValueError("--map scores one map: give one --segmenter")
            names = [s.strip() for s in segmenter.split(",") if s.strip()]
            shots = sorted(p for p in photos.iterdir() if p.suffix.lower() in (".jpg", ".png")) if photos else None
            if photos and not shots:
                raise ValueError(f"{photos}: no .jpg or .png photos (--photos)")
            return table(names, cfg, out, speed_sequence, speed_frames, shots, labels=labels,
                         label_classes=label_classes, class_map=class_map)  # fmt: skip
        return run(cfg, out, labels, label_classes, class_map, map_file)

    r = guarded("map-eval", once)
    if "rows" in r:
        typer.echo(r["markdown"])
        best = max(r["rows"], key=lambda n: r["rows"][n]["voxel_miou"])
        typer.echo(f"map-eval: best voxel mIoU {r['rows'][best]['voxel_miou']:.3f} ({best}); wrote "
                   f"{out}/table.md, {out}/table.json and {out}/NAME/results.json")  # fmt: skip
        return
    pix = (f", pixel mIoU {r['pixel_miou']:.3f} (fusion gain {r['fusion_gain']:+.3f})"
           if "pixel_miou" in r else "")  # fmt: skip
    typer.echo(f"map-eval: {r['labelled_by']}: voxel mIoU {r['voxel_miou']:.3f}, voxel accuracy "
               f"{r['voxel_accuracy']:.3f}{pix} over {len(r['scored_classes'])} classes "
               f"({r['voxels_labelled']} labelled voxels, {r['frames']} frames); wrote {out}/results.json")  # fmt: skip
    from evmap.mapping.confidence import UNCALIBRATED

    cal = r["confidence"].get("calibration")
    typer.echo(f"map-eval: confidence ({'calibrated on ' + str(cal.get('sequence')) + ' frames ' + str(cal.get('frames')) if cal else 'uncalibrated: ' + UNCALIBRATED}): "
               f"{r['line']}; wrote {out}/reliability.png, {out}/risk_coverage.png")  # fmt: skip


@eval_app.command("consistency")
def eval_consistency(
    sequence: Annotated[str, typer.Argument(help="A posed RGB-D recording (no labels needed).")],
    segmenter: Annotated[
        str, typer.Option(help="Comma-separated segmenters and ensembles (as map-build --segmenter).")
    ] = "mosaic,ade20k,mosaic+ade20k",
    frames: Annotated[str | None, typer.Option(help="START:STOP frames (default: all).")] = None,
    pixel_step: Annotated[int, typer.Option(help="Keep every N-th pixel with depth.")] = 8,
    models: Annotated[Path | None, typer.Option(help="As map-build --models.")] = None,
    source_reliability: Annotated[
        str | None, typer.Option(help="NAME=R, comma-separated (as map-build): an ensemble holding NAME is "
                                 "scored once per R given for it (a sweep).")
    ] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the figures as JSON.")] = None,
) -> None:
    """Label-free cross-view consistency: the share of pixels whose label is not the majority the
    other frames give their voxel, per network or ensemble (lower is more consistent)."""
    from ..lab.eval_consistency import run, summary

    names = [n.strip() for n in segmenter.split(",") if n.strip()]
    if not names:
        _fail("map-eval", "--segmenter: name at least one segmenter")
    if pixel_step < 1:
        _fail("map-eval", "--pixel-step must be >= 1")
    rel = [x.strip() for x in (source_reliability or "").split(",") if x.strip()]
    r = guarded("map-eval", lambda: run(sequence, names, frames, pixel_step, str(models) if models else None, rel))
    if json_out is not None:
        write_json(json_out, r)
    typer.echo(summary(r))


@eval_app.command("mesh")
def eval_mesh(
    run_dir: Annotated[Path, typer.Argument(metavar="RUN", help="The output folder of a map-build --mesh run.")],
    rrd: Annotated[Path | None, typer.Option(help="The run's recording: check that it holds the mesh.")] = None,
    points_per_frame: Annotated[int, typer.Option(help="Depth points drawn from each frame.")] = 40_000,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the figures as JSON.")] = None,
    png_dir: Annotated[
        Path | None, typer.Option(help="Also draw the mesh by class, ignorance and conflict (mesh_*.png) here.")
    ] = None,
    azim: Annotated[float, typer.Option(help="--png-dir: the view's azimuth in degrees.")] = -60.0,
) -> None:
    """How well mesh.ply lies on the run's depth and covers it, and whether its vertex labels are
    the voxel map's (the targets of docs/results.md, *The semantic mesh*)."""
    from ..lab.eval_mesh import pictures, run, summary

    r = guarded("map-eval", lambda: run(run_dir, rrd, points_per_frame))
    if png_dir is not None:
        for p in guarded("map-eval", lambda: pictures(run_dir, png_dir, azim)):
            typer.echo(f"map-eval: wrote {p}")
    if json_out is not None:
        write_json(json_out, r)
    typer.echo(summary(r))


@eval_app.command("segmenter")
def eval_segmenter(
    checkpoint: Annotated[
        Path,
        typer.Option(help="Network weights (ESPNet .pth, an evmap checkpoint or an .onnx file)."),
    ],
    image: Annotated[Path, typer.Option(help="RGB image.")],
    labels: Annotated[Path, typer.Option(help="Label image (train ids, 255 = ignore).")],
    json_out: Annotated[Path, typer.Option("--json", help="Results file.")] = Path(
        "runs/eval-segmenter.json"
    ),
    segmenter: Annotated[
        str, typer.Option(help="espnet | evmap | onnx (an .onnx segmenter, e.g. an int8 export).")
    ] = "espnet",
    alpha_checkpoint: Annotated[
        list[Path] | None,
        typer.Option(help="evmap checkpoints whose alpha-nets discount (repeatable)."),
    ] = None,
    width: Annotated[int, typer.Option(help="Working width (Cityscapes weights: 1024).")] = 1024,
    height: Annotated[int, typer.Option(help="Working height (512).")] = 512,
    seed: Annotated[int, typer.Option(help="Seed of the corruption patches.")] = 0,
    seeds: Annotated[
        int,
        typer.Option(
            help="Repeat over N seeds of the corruption patches (the network is fixed); "
            "writes statistics.json beside --json, tests against 'none'."
        ),
    ] = 1,
) -> None:
    """A pretrained segmenter made evidential on a real labelled image, clean and corrupted."""
    if segmenter not in ("espnet", "evmap", "onnx"):
        _fail("map-eval", f"--segmenter must be espnet, evmap or onnx, got {segmenter!r}")

    def once(s, d):
        from ..lab.eval_segmenter import run as run_seg

        target = json_out if seeds == 1 else Path(d) / "results.json"
        return run_seg(checkpoint, image, labels, target, segmenter,
                       [str(p) for p in alpha_checkpoint] if alpha_checkpoint else None, (width, height), seed=s)  # fmt: skip

    def variants_of(r):
        from ..lab.eval_segmenter import corrupted_means

        return corrupted_means(r)

    r, _ = _with_seeds(json_out.with_suffix(""), seeds, seed, "none", once, variants_of, "ece")
    if r is None:
        return
    typer.echo(f"map-eval: pixel accuracy {r['pixel_accuracy']:.4f}, mIoU {r['miou']:.4f}, ECE {r['ece']:.4f} "
               f"(calibrated {r['calibrated']['ece']:.4f}, T {r['temperature']:.3f}); wrote {json_out}")  # fmt: skip


@eval_app.command("convergence")
def eval_convergence(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/convergence"),
    alpha: Annotated[
        float, typer.Option(help="alpha_t of the recursive update (0 < alpha < 1).")
    ] = 0.5,
    steps: Annotated[int, typer.Option(help="Observations per voxel.")] = 40,
    seed: Annotated[int, typer.Option()] = 0,
    seeds: SeedsOption = 1,
) -> None:
    """The recursive update of paper 3.5: calibration error against t with the fitted exponential bound."""
    if not 0 < alpha < 1:
        _fail("map-eval", "--alpha must lie in (0, 1)")

    def once(s, out):

        import numpy as np
        from evmap.mapping.recursive import convergence_curve

        from ..lab.plots import _plt

        res = convergence_curve(steps=steps, alpha=alpha, seed=s)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(res, indent=2))
        plt = _plt()
        fig, ax = plt.subplots(figsize=(5, 4))
        t = res["t"]
        ax.plot(t, res["error"], "o", ms=3, label="measured E_t")
        tt = np.asarray(t)
        ax.plot(tt, res["C"] * np.exp(-res["gamma"] * tt) + res["floor"], "k--",
                label=f"C exp(-{res['gamma']:.3f} t) + {res['floor']:.3f}")  # fmt: skip
        ax.set(
            xlabel="t (observations)",
            ylabel="||m_t - p||^2",
            title=f"recursive update, alpha = {alpha}",
        )
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "convergence.png", dpi=110)
        plt.close(fig)
        return res

    def variants_of(r):
        return {
            "recursive": {
                "E_final": r["error"][-1],
                "gamma": r["gamma"],
                "C": r["C"],
                "floor": r["floor"],
            }
        }

    r, _ = _with_seeds(out, seeds, seed, None, once, variants_of, "gamma")
    if r is None:
        return
    typer.echo(f"map-eval: E_0 {r['error'][0]:.4f} -> E_{steps} {r['error'][-1]:.4f}; gamma {r['gamma']:.4f}; "
               f"monotone {r['monotone']}; wrote {out}/convergence.png")  # fmt: skip


@eval_app.command("uncertainty")
def eval_uncertainty(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/uncertainty"),
    checkpoint: Annotated[
        Path | None, typer.Option(help="Evidential checkpoint (default: shipped).")
    ] = None,
    mc_passes: Annotated[int, typer.Option(help="MC-dropout passes.")] = 10,
    members: Annotated[
        int, typer.Option(help="Ensemble members (the checkpoint + trained ones).")
    ] = 3,
    member_epochs: Annotated[int, typer.Option(help="Training epochs per extra member.")] = 15,
    seed: Annotated[
        int, typer.Option(help="Seed of the held-out data, dropout masks and members.")
    ] = 0,
    seeds: SeedsOption = 1,
) -> None:
    """Evidential (with and without alpha-net) vs MC-dropout vs deep ensemble (Table 7 in kind)."""

    def once(s, d):
        from ..lab.eval_uncertainty import run as run_unc

        return run_unc(
            d, str(checkpoint) if checkpoint else None, mc_passes, members, member_epochs, seed=s
        )

    r, _ = _with_seeds(out, seeds, seed, "evidential", once, lambda r: r, "auroc_wrong")
    if r is None:
        return
    rows = "; ".join(
        f"{n}: ECE {m['ece']:.3f} AUROC {m['auroc_wrong']:.3f} {m['frames_per_s']:.1f} fps"
        for n, m in r.items()
    )
    typer.echo(f"map-eval: {rows}; wrote {out}/results.json")


@eval_app.command("temporal")
def eval_temporal(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/eval-temporal"),
    sequence: Annotated[
        str, typer.Option(help="Labelled RGB-D sequence.")
    ] = "synthetic://room?n_frames=40&width=320&height=240&seed=21",
    checkpoint: EvalCheckpointOption = None,
    alpha_gru_checkpoint: Annotated[
        Path | None, typer.Option(help="GRU fusion layer (default: shipped).")
    ] = None,
    ema_decay: Annotated[
        float, typer.Option(help="lambda of the ema variant (0 <= lambda < 1).")
    ] = 0.6,
    max_frames: MaxFramesOption = None,
    seed: CorruptionSeedOption = 0,
    seeds: SeedsOption = 1,
) -> None:
    """Temporal alpha fusion none vs ema vs gru: tECE, alpha-Var, JIT, mIoU along tracks (Table 5 in kind)."""

    def once(s, d):
        from ..lab.eval_temporal import run as run_temporal

        return run_temporal(d, sequence, str(checkpoint) if checkpoint else None,
                            str(alpha_gru_checkpoint) if alpha_gru_checkpoint else None, seed=s, max_frames=max_frames,
                            ema_decay=ema_decay)  # fmt: skip

    r, _ = _with_seeds(out, seeds, seed, "none", once, lambda r: r["variants"], "tECE")
    if r is None:
        return
    rows = "; ".join(f"{n}: tECE {v['tECE']:.4f} alpha-Var {v['alpha_var']:.5f} JIT map {v['jit_map']:.4f}"
                     for n, v in r["variants"].items())  # fmt: skip
    typer.echo(f"map-eval: {rows}; wrote {out}/table.md")


@eval_app.command("interpret")
def eval_interpret(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/interpret"),
    sequence: Annotated[
        str, typer.Option(help="Labelled RGB-D sequence.")
    ] = "synthetic://room?n_frames=40&width=320&height=240&seed=21",
    checkpoint: EvalCheckpointOption = None,
    max_frames: Annotated[int | None, typer.Option("--max-frames", "-n")] = None,
    worst: Annotated[int, typer.Option(help="Frames in the failure gallery.")] = 4,
    seed: Annotated[int, typer.Option(help="Seed of the corruptions drawn per frame.")] = 0,
    seeds: SeedsOption = 1,
) -> None:
    """alpha by per-pixel conflict with the map (Figure 11) and a failure-case gallery, as PNGs."""

    def once(s, d):
        from ..lab.eval_interpret import run_interpret

        return run_interpret(d, sequence, str(checkpoint) if checkpoint else None, seed=s,
                             max_frames=max_frames, n_worst=worst)  # fmt: skip

    def variants_of(r):
        row = {"spearman_alpha_conflict": r["spearman_alpha_conflict"]}
        row.update({f"mean_alpha_conflict_{b['conflict_from']:.2f}_{b['conflict_to']:.2f}": b["mean_alpha"]
                    for b in r["bins"]})  # fmt: skip
        return {"alpha_net": row}

    r, _ = _with_seeds(out, seeds, seed, None, once, variants_of, "spearman_alpha_conflict")
    if r is None:
        return
    means = ", ".join(
        f"{b['conflict_from']:.2f}-{b['conflict_to']:.2f}: {b['mean_alpha']:.3f}"
        for b in r["bins"]
        if b["pixels"]
    )
    typer.echo(
        f"map-eval: mean alpha by conflict {means}; Spearman {r['spearman_alpha_conflict']:.3f}; "
        f"wrote {out}/alpha_by_conflict.png and {out}/failure_gallery.png"
    )
