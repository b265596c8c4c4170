"""``map-train``: the segmenter, the α-Nets (with or without labels), temperatures, operating points, temporal α."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import (
    DEMO_CORRUPTIONS,
    PanelledCommand,
    VersionOption,
    _fail,
    guarded,
)

train_app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_enable=False)


# map-train ---------------------------------------------------------------------------------------


def _synthetic_options(sequence: str, n_frames: int, width: int, height: int) -> dict:
    """map-train's --n-frames/--width/--height, which apply to synthetic sequences only."""
    if sequence.startswith(("synthetic://street-lidar", "synthetic://drive-lidar")):
        return {"n_frames": n_frames}  # a scan's size is the LiDAR's (64 beams x azimuth steps)
    if sequence.startswith("synthetic://"):
        return {"n_frames": n_frames, "width": width, "height": height}
    return {}


class _TrainCommand(PanelledCommand):
    """map-train's options: the common ones, then those of --target and of self_train."""

    panels = {"Options": "Training"}
    order = ("Training", "Alpha targets", "Self-training")


_DEMO = ",".join(DEMO_CORRUPTIONS)

# train's options, one alias each (its signature then lists one per line)

_Out = Annotated[Path, typer.Option("--out", help="Checkpoint file to write.")]

_Sequence = Annotated[str, typer.Option(help="Training sequence.")]

_NFrames = Annotated[int, typer.Option(help="Frames of a synthetic sequence.")]

_Width = Annotated[int, typer.Option(help="Image width of a synthetic sequence.")]

_Height = Annotated[int, typer.Option(help="Image height of a synthetic sequence.")]

_Mode = Annotated[
        str,
        typer.Option(
            help="joint | alpha_only | segmenter | map_calibrate (fit the map calibration that "
            "decodes each voxel's confidence on the labelled, posed RGB-D --sequence, e.g. Replica, "
            "frames --frames, with map-build's defaults and --segmenter; writes a JSON for map-build "
            "--map-calibration) | temporal_gru (the GRU alpha fusion layer on a frozen "
            "checkpoint) | temporal_ema (fit the EMA decay; writes a map-build config) | calibrate "
            "(refit --init-checkpoint's temperature on --sequence; writes a copy) | alpha_calibrate "
            "(fit --init-checkpoint alpha's operating point so that clean frames keep --clean-alpha; "
            "on its own held-out frames, or on --sequence/--also with --frames) | alpha_max (one "
            "alpha checkpoint whose alpha is the per-pixel largest of the --alpha-part checkpoints' "
            "alpha, each kept as it is; with --part-scale, each seen at those fractions of the "
            "image's size too) | evidence_calibrate "
            "(fit --segmenter's evidence rule without labels on the posed RGB-D --sequence: the other "
            "views' labels of each pixel's voxel; --frames START:STOP trains, the rest is held out; "
            "writes a JSON for map-build --evidence-calibration) | self_train (label-free, LiDAR: map "
            "--sequence with --init-checkpoint, label the points of the voxels the map is sure of, "
            "fine-tune, --rounds times)."
        ),
    ]

_AlphaVariant = Annotated[
        str | None,
        typer.Option(
            help="logistic | cnn | attn | context | context_dir | context_wide | context_refine | context_chroma | context_chroma_dir (default: cnn; with --target: context)."
        ),
    ]

_InputKind = Annotated[
        str, typer.Option(help="rgb | rgbd | dual (RGB and depth branches) | range (LiDAR).")
    ]

_InitCheckpoint = Annotated[
        Path | None,
        typer.Option(
            help="Frozen segmenter for alpha_only; frozen segmenter + alpha-net for temporal_gru; "
            "the checkpoint joint/segmenter/self_train start from (fine-tuning)."
        ),
    ]

_Epochs = Annotated[int, typer.Option()]

_BatchSize = Annotated[int, typer.Option()]

_Lr = Annotated[float, typer.Option()]

_Corruptions = Annotated[
        str, typer.Option(help="Comma-separated corruptions drawn per frame.")
    ]

_CorruptionProbability = Annotated[float, typer.Option()]

_Severities = Annotated[str, typer.Option(help="Comma-separated severities 1..5.")]

_Seed = Annotated[int, typer.Option()]

_GruHidden = Annotated[int, typer.Option(help="temporal_gru: hidden channels.")]

_GruClipLen = Annotated[
        int, typer.Option(help="temporal_gru/ema: frames per training clip.")
    ]

_GruSmoothWeight = Annotated[
        float, typer.Option(help="temporal_gru/ema: weight of |alpha_t - warp(alpha_t-1)|.")
    ]

_GruLr = Annotated[float, typer.Option(help="temporal_gru: Adam learning rate.")]

_Target = Annotated[
        str | None,
        typer.Option(
            help="alpha_only: consistency (no labels: label kept under corruption) | mask (no labels: "
            "the corruption mask) | correctness (labels), or several comma-separated (one checkpoint "
            "each, OUT-TARGET.pt, from the same samples); writes alpha checkpoints for a frozen "
            "--segmenter. Without it alpha_only runs the joint loss on labelled frames.",
            rich_help_panel="Alpha targets",
        ),
    ]

_Segmenter = Annotated[
        str,
        typer.Option(
            help="--target, evidence_calibrate: evmap | espnet | onnx | tflite | ade20k.",
            rich_help_panel="Alpha targets",
        ),
    ]

_Checkpoint = Annotated[
        Path | None,
        typer.Option(
            help="--target: the segmenter's weights (evmap default: shipped).",
            rich_help_panel="Alpha targets",
        ),
    ]

_Frames = Annotated[
        str | None,
        typer.Option(
            help="--target: START:STOP frames of each sequence.", rich_help_panel="Alpha targets"
        ),
    ]

_AlphaPart = Annotated[
        list[Path] | None,
        typer.Option(
            "--alpha-part",
            help="alpha_max: an image-only alpha checkpoint to combine (repeat: two or more).",
        ),
    ]

_PartScale = Annotated[
        list[float] | None,
        typer.Option(
            "--part-scale",
            help="alpha_max: see every --alpha-part at this fraction of the image's own size "
            "too (repeat; 1 = as recorded, 0.5 = half size; default: 1 only).",
        ),
    ]

_OldAlphaScale = Annotated[
        list[float] | None, typer.Option("--alpha-scale", hidden=True)  # --part-scale's old name
    ]

_ExtraSequence = Annotated[
        list[str] | None,
        typer.Option(
            "--also",
            help="--target: more sequences to train on (repeatable).",
            rich_help_panel="Alpha targets",
        ),
    ]

_EvidenceInput = Annotated[
        bool,
        typer.Option(
            help="--target: the alpha-net also sees the segmenter's doubt.",
            rich_help_panel="Alpha targets",
        ),
    ]

_ConfidenceWeight = Annotated[
        bool,
        typer.Option(
            help="--target consistency: weight pixels by the clean confidence.",
            rich_help_panel="Alpha targets",
        ),
    ]

_SamplesPerFrame = Annotated[
        int,
        typer.Option(help="--target: corrupted draws per frame.", rich_help_panel="Alpha targets"),
    ]

_Augment = Annotated[
        bool,
        typer.Option(
            help="--target: mirror training windows and scale their brightness by 0.8-1.25.",
            rich_help_panel="Alpha targets",
        ),
    ]

_ValGap = Annotated[
        int,
        typer.Option(
            help="--target: frames of each sequence left out between the training frames and "
            "the held-out last 10 % (so those are new views, not near-copies of the last "
            "training frames).",
            rich_help_panel="Alpha targets",
        ),
    ]

_WorkSize = Annotated[
        int | None,
        typer.Option(
            help="--target: train at one working scale, the shorter image side in pixels (e.g. 240); "
            "the alpha-net then runs at that scale on every camera. alpha_calibrate: run the "
            "checkpoint's net at this scale, its operating point fitted there.",
            rich_help_panel="Alpha targets",
        ),
    ]

_Zoom = Annotated[
        float,
        typer.Option(
            help="--target with --augment: show each frame as cameras of 1/ZOOM to ZOOM times its "
            "resolution record it (log-uniform per frame; 1: off), so the alpha-net learns that "
            "clean surfaces spanning more or fewer pixels are clean.",
            rich_help_panel="Alpha targets",
        ),
    ]

_IgnoreFaint = Annotated[
        float,
        typer.Option(
            help="--target mask: corrupted pixels whose 5x5 mean grey-level change is below this "
            "(of 255) get no weight (e.g. motion blur on a flat wall; 0: off).",
            rich_help_panel="Alpha targets",
        ),
    ]

_CleanAlpha = Annotated[
        float,
        typer.Option(
            help="alpha_calibrate: mean alpha wanted on clean frames.",
            rich_help_panel="Alpha targets",
        ),
    ]

_FrameContext = Annotated[
        bool,
        typer.Option(
            help="alpha_calibrate: also fit the frame-level trust for --segmenter (a frame with many "
            "distrusted pixels is distrusted as a whole).",
            rich_help_panel="Alpha targets",
        ),
    ]

_Rounds = Annotated[
        int,
        typer.Option(
            help="self_train: map, label, fine-tune rounds.", rich_help_panel="Self-training"
        ),
    ]

_RoundEpochs = Annotated[
        int,
        typer.Option(
            help="self_train: fine-tuning epochs per round.", rich_help_panel="Self-training"
        ),
    ]

_SyntheticFrames = Annotated[
        int,
        typer.Option(
            help="self_train: synthetic://drive-lidar scans mixed into each round.",
            rich_help_panel="Self-training",
        ),
    ]

_Quiet = Annotated[bool, typer.Option("--quiet", "-q")]


@train_app.command(cls=_TrainCommand)
def train(
    out: _Out,
    sequence: _Sequence = "synthetic://room",
    n_frames: _NFrames = 80,
    width: _Width = 160,
    height: _Height = 120,
    mode: _Mode = "joint",
    alpha_variant: _AlphaVariant = None,
    input_kind: _InputKind = "rgb",
    init_checkpoint: _InitCheckpoint = None,
    epochs: _Epochs = 40,
    batch_size: _BatchSize = 8,
    lr: _Lr = 3e-3,
    corruptions: _Corruptions = _DEMO,
    corruption_probability: _CorruptionProbability = 0.8,
    severities: _Severities = "1,2,3,4,5",
    seed: _Seed = 0,
    gru_hidden: _GruHidden = 8,
    gru_clip_len: _GruClipLen = 6,
    gru_smooth_weight: _GruSmoothWeight = 0.5,
    gru_lr: _GruLr = 1e-2,
    target: _Target = None,
    segmenter: _Segmenter = "evmap",
    checkpoint: _Checkpoint = None,
    frames: _Frames = None,
    alpha_part: _AlphaPart = None,
    part_scale: _PartScale = None,
    old_alpha_scale: _OldAlphaScale = None,
    extra_sequence: _ExtraSequence = None,
    evidence_input: _EvidenceInput = True,
    confidence_weight: _ConfidenceWeight = False,
    samples_per_frame: _SamplesPerFrame = 2,
    augment: _Augment = False,
    val_gap: _ValGap = 0,
    work_size: _WorkSize = None,
    zoom: _Zoom = 1.0,
    ignore_faint: _IgnoreFaint = 0.0,
    clean_alpha: _CleanAlpha = 0.95,
    frame_context: _FrameContext = False,
    rounds: _Rounds = 2,
    round_epochs: _RoundEpochs = 8,
    synthetic_frames: _SyntheticFrames = 24,
    quiet: _Quiet = False,
    build_config: Annotated[
        Path | None, typer.Option(help="map_calibrate: a map-build YAML config the labelled frames are mapped with.")
    ] = None,
    global_calibration: Annotated[
        bool, typer.Option(help="map_calibrate: one curve for every class (default: an offset and weights per class too).")
    ] = False,
    show_version: VersionOption = False,
) -> None:
    """Train the evidential segmenter and/or the alpha-net; fits and stores a temperature.

    Example (the shipped checkpoint is made by the two commands in docs/guide/networks.md):

      map-train --out seg.pt --mode segmenter --corruption-probability 0.3
    """

    if alpha_variant is None:
        alpha_variant = "context" if target is not None else "cnn"
    if target is not None:
        if mode != "alpha_only":
            _fail("map-train", f"--target trains an alpha-net on a frozen segmenter: use --mode alpha_only, not {mode}")
        _train_alpha_target(out, [sequence, *(extra_sequence or [])], frames, target, segmenter,
                            checkpoint, alpha_variant, evidence_input, confidence_weight, corruptions,
                            corruption_probability, severities, samples_per_frame, epochs, batch_size,
                            lr, seed, quiet, val_gap, augment, ignore_faint, work_size, zoom)  # fmt: skip
        return
    if mode == "self_train":
        _self_train(out, sequence, init_checkpoint, rounds, round_epochs, synthetic_frames, seed, quiet)
        return
    if mode == "evidence_calibrate":
        _calibrate_evidence(out, sequence, frames, segmenter, checkpoint)
        return
    if mode == "map_calibrate":
        _calibrate_map(out, sequence, frames, segmenter, checkpoint, build_config, not global_calibration)
        return
    if mode == "alpha_max":
        if old_alpha_scale:
            typer.echo("map-train: warning: --alpha-scale is now --part-scale (not to be confused "
                       "with map-build --alpha-scales; the old spelling goes in the next release)", err=True)  # fmt: skip
        _alpha_max(out, alpha_part or [], part_scale or old_alpha_scale or [1.0])
        return
    if mode == "alpha_calibrate":
        _calibrate_alpha(out, init_checkpoint, [sequence, *(extra_sequence or [])], frames, segmenter,
                         checkpoint, clean_alpha, samples_per_frame, frame_context, work_size)  # fmt: skip
        return
    if mode == "calibrate":
        _calibrate(out, sequence, n_frames, width, height, init_checkpoint, corruptions,
                   corruption_probability, severities, seed)  # fmt: skip
        return
    if mode == "temporal_ema":
        _fit_ema(out, sequence, n_frames, width, height, init_checkpoint, corruptions,
                 corruption_probability, severities, seed, gru_clip_len, gru_smooth_weight)  # fmt: skip
        return
    if mode == "temporal_gru":
        gru = {"hidden": gru_hidden, "clip_len": gru_clip_len, "smooth_weight": gru_smooth_weight, "lr": gru_lr}
        _train_gru(out, sequence, n_frames, width, height, init_checkpoint, epochs, corruptions,
                   corruption_probability, severities, seed, quiet, gru)  # fmt: skip
        return

    _train_network(out, sequence, n_frames, width, height, mode, alpha_variant, input_kind, init_checkpoint,
                   epochs, batch_size, lr, corruptions, corruption_probability, seed, severities, quiet)  # fmt: skip


def _train_network(out, sequence, n_frames, width, height, mode, alpha_variant, input_kind, init_checkpoint,
                   epochs, batch_size, lr, corruptions, corruption_probability, seed, severities, quiet) -> None:  # fmt: skip
    """``--mode joint | segmenter | alpha_only``: a network on labelled frames (:func:`evmap.perception.train.train`)."""
    def run():
        from evmap.perception.train import TrainConfig
        from evmap.perception.train import train as run_train

        opts = _synthetic_options(sequence, n_frames, width, height)
        cfg = TrainConfig(sequence=sequence, sequence_options=opts, mode=mode, alpha_variant=None if mode == "segmenter" else alpha_variant,
                          input_kind=input_kind, init_checkpoint=str(init_checkpoint) if init_checkpoint else None,
                          epochs=epochs, batch_size=batch_size, lr=lr,
                          corruptions=[c for c in corruptions.split(",") if c],
                          corruption_probability=corruption_probability, seed=seed,
                          severities=[int(s) for s in severities.split(",")])  # fmt: skip

        def progress(epoch, total, record):
            if not quiet:
                vals = " ".join(f"{k}={v:.3f}" for k, v in record.items() if k != "epoch")
                typer.echo(f"epoch {epoch}/{total} {vals}", err=True)

        return run_train(cfg, out, progress)

    res = guarded("map-train", run)
    typer.echo(f"map-train: wrote {res.checkpoint} in {res.seconds:.0f} s; temperature {res.temperature:.4f}; "
               + ", ".join(f"val {k} {v:.4f}" for k, v in res.val.items()))  # fmt: skip


def _train_alpha_target(out, sequences, frames, target, segmenter, checkpoint, variant, evidence_input,
                        confidence_weight, corruptions, probability, severities, samples_per_frame,
                        epochs, batch_size, lr, seed, quiet, val_gap=0, augment=False,
                        ignore_faint=0.0, work_size=None, zoom=1.0) -> None:  # fmt: skip
    """``map-train --mode alpha_only --target …``: an alpha checkpoint for a frozen segmenter."""
    if not zoom >= 1.0:
        _fail("map-train", f"--zoom must be 1 (off) or more, got {zoom}")
    if zoom > 1.0 and (work_size or not augment):
        _fail(
            "map-train",
            "--zoom needs --augment and no --work-size (a working scale fixes the camera)",
        )

    def run():
        import dataclasses

        from evmap.perception.trust_train import AlphaTrainConfig, train_alpha

        from ..perception_loader import load_segmenter

        seg, names, _, _, path, _ = load_segmenter(segmenter, checkpoint)
        cfg = AlphaTrainConfig(sequences=list(sequences), frames=frames, target=target, alpha_variant=variant,
                               evidence_input=evidence_input, confidence_weight=confidence_weight,
                               corruptions=[c for c in corruptions.split(",") if c],
                               severities=[int(v) for v in severities.split(",")],
                               corruption_probability=probability, samples_per_frame=samples_per_frame,
                               epochs=epochs, batch_size=batch_size, lr=lr, seed=seed,
                               val_gap=val_gap, augment=augment, ignore_faint=ignore_faint,
                               work_size=work_size, zoom=zoom)  # fmt: skip

        def progress(what, i, n, record):
            if quiet:
                return
            if what == "epoch":
                typer.echo(f"epoch {i}/{n} loss={record['loss']:.4f}", err=True)
            elif i == n or i % 20 == 0:
                typer.echo(f"{what} {i}/{n}", err=True)

        targets = [t for t in target.split(",") if t]
        results, samples = [], None
        for t in targets:
            path_t = out if len(targets) == 1 else out.with_name(f"{out.stem}-{t}{out.suffix}")
            cfg_t = dataclasses.replace(cfg, target=t)
            res = train_alpha(
                cfg_t, seg, path_t, f"{segmenter}:{Path(path).name}", progress, samples=samples
            )
            samples = res.pop("samples")  # made once, shared by the next target
            results.append(res)
        return results

    for res in guarded("map-train", run):
        val = res["figures"]["val"] or res["figures"]["train"]
        figs = ", ".join(f"{k} {v:.3f}" for k, v in val.items())
        typer.echo(f"map-train: wrote the alpha checkpoint {res['path']} ({res['parameters']} parameters) in "
                   f"{res['seconds']:.0f} s; held-out {figs}")  # fmt: skip


def _calibrate_map(out, sequence, frames, segmenter, checkpoint, build_config=None, per_class=True) -> None:
    """``map-train --mode map_calibrate``: the map calibration of ``segmenter``'s maps, fitted
    on the labelled frames ``frames`` of ``sequence`` (:mod:`evmap.tools.lab.map_calibrate`)."""

    def run():
        from ..config import load_config
        from ..lab.map_calibrate import run as fit

        cfg = load_config(build_config, {"data": {"sequence": str(sequence), "frames": frames},
                                 "perception": {"segmenter": segmenter,
                                                "checkpoint": str(checkpoint) if checkpoint else None}})  # fmt: skip
        return fit(cfg, out, per_class=per_class)

    r = guarded("map-train", run)
    typer.echo(f"map-train: map calibration of {r['fitted_with']['segmenter']} on {r['fitted_with']['n_frames']} "
               f"frames, features {', '.join(r['features']) or 'none'}{' + class' if r['per_class'] else ''}; "
               f"on the fitting frames: {r['line']}; wrote {out}")  # fmt: skip


def _calibrate_evidence(out, sequence, frames, segmenter, checkpoint) -> None:
    """``map-train --mode evidence_calibrate``: the ``confidence`` evidence rule of a softmax
    segmenter, fitted on the recording's own cross-view consistency; figures on held-out frames."""

    def run():
        from evmap.datasets import open_sequence, parse_frame_range
        from evmap.perception.evidence_calibration import calibrate_recording

        from ..perception_loader import SegmenterOptions, load_segmenter

        seg, *_ = load_segmenter(
            segmenter, checkpoint, SegmenterOptions(evidence_calibration="none")
        )
        if seg is None:
            raise ValueError(f"segmenter {segmenter!r} has no logits to calibrate")
        seq = open_sequence(sequence)
        n = len(seq)
        lidar = n > 0 and seq[0].points is not None and seq[0].depth_m is None
        if lidar and not getattr(seq, "has_poses", True):  # scans without poses: KISS-ICP first
            from evmap.datasets.odometry import PosedSequence, kiss_icp_poses

            seq = PosedSequence(seq, dict(enumerate(kiss_icp_poses((seq[i].points for i in range(n)), max_range_m=100.0))))
        step = 1 if lidar else 2  # a few scans, each with many points: every scan
        lo, hi = parse_frame_range(frames) if frames else (0, (2 * n) // 3)
        hi = min(hi if hi is not None else n, n)
        if not 0 <= lo < hi < n:
            raise ValueError(
                f"--frames {frames}: need START:STOP with frames left after STOP (of {n})"
            )
        train_frames = range(lo, hi, step)
        held = [i for i in range(0, n, step) if not lo <= i < hi]
        em, report = calibrate_recording(seg, seq, train_frames, held,
                                         *((4, 0.2) if lidar else ()))  # fmt: skip
        em.save(out, fitted_on=f"{sequence} frames {lo}:{hi}" + (" (every 2nd)" if step == 2 else ""), segmenter=segmenter,
                held_out=report)  # fmt: skip
        return em, report

    em, r = guarded("map-train", run)
    b, a = r["before"], r["after"]
    typer.echo(f"map-train: evidence rule T {em.temperature:.3f} shift {em.shift:.3f} gamma {em.gamma:.3f}; "
               f"held-out pixels {a['pixels']} ({100 * a['disagree']:.1f} % disagree with the other views): "
               f"ECE {b['ece']:.3f} -> {a['ece']:.3f}, AUROC of ignorance {b['auroc_ignorance_disagree']:.3f} -> "
               f"{a['auroc_ignorance_disagree']:.3f}, mean ignorance {b['mean_ignorance']:.3f} -> "
               f"{a['mean_ignorance']:.3f}; wrote {out}")  # fmt: skip


def _alpha_max(out: Path, parts: list[Path], scales: list[float]) -> None:
    """``map-train --mode alpha_max``: an α checkpoint of the per-pixel largest α of ``parts``
    (image-only α checkpoints, each with its own operating point and working scale), each seen
    at every fraction ``scales`` of the image's own size."""
    if any(not (0 < s <= 1) for s in scales) or len(set(scales)) != len(scales):
        _fail("map-train", f"--part-scale takes distinct fractions in (0, 1], got {scales}")
    if len(parts) * len(scales) < 2:
        _fail("map-train", "--mode alpha_max needs two or more --alpha-part checkpoints "
              "(or one seen at two or more --part-scale)")  # fmt: skip

    def run():
        from evmap.perception.alpha_net import MaxAlpha, at_scale
        from evmap.perception.checkpoint import load_alpha_net, save_alpha_checkpoint

        loaded = [load_alpha_net(p) for p in parts]
        for p, (n, _) in zip(parts, loaded, strict=True):
            if getattr(n, "uses_evidence", False):
                raise ValueError(f"{p}: reads the segmenter's evidence; an alpha max combines "
                                 "image-only alpha-nets")  # fmt: skip
        nets, variants = [], []
        for s in scales:
            for n, m in loaded:
                nets += [n if s == 1 else at_scale(n, s)]
                variants += [m["alpha_variant"]]
        net = MaxAlpha(nets, variants)
        save_alpha_checkpoint(out, net, "max", extra={"part_files": [str(p) for p in parts],
                                                      "scales": list(scales)})  # fmt: skip
        return loaded

    loaded = guarded("map-train", run)
    names = ", ".join(
        f"{p.name} ({m['alpha_variant']})" for p, (_, m) in zip(parts, loaded, strict=True)
    )
    at = f" at {', '.join(f'{s:g}' for s in scales)} of the image's size" if scales != [1.0] else ""
    typer.echo(f"map-train: alpha = the per-pixel largest alpha of {names}{at}; wrote {out}")


def _calibrate_alpha(out, init_checkpoint, sequences, frames, segmenter, checkpoint, clean_alpha,
                     samples_per_frame, frame_context=False, work_size=None) -> None:  # fmt: skip
    """``map-train --mode alpha_calibrate``: an α checkpoint's operating point (clean frames keep
    ``clean_alpha``, corrupted pixels get as little as the re-map allows); with ``work_size`` the
    net is run, and its operating point fitted, at that working scale."""
    if init_checkpoint is None:
        _fail(
            "map-train",
            "--mode alpha_calibrate needs --init-checkpoint (the alpha checkpoint to calibrate)",
        )

    def run():
        from evmap.perception.trust_train import (
            AlphaTrainConfig,
            calibrate_alpha_checkpoint,
            split_frames,
        )

        from ..perception_loader import load_segmenter

        seg, _, _, _, path, _ = load_segmenter(segmenter, checkpoint)
        # the user's frames (all of them: nothing is trained here), else the checkpoint's held-out ones
        chosen = (split_frames(AlphaTrainConfig(sequences=list(sequences), frames=frames, val_fraction=0.0))[0]
                  if frames else None)  # fmt: skip
        return calibrate_alpha_checkpoint(init_checkpoint, out, seg, f"{segmenter}:{Path(path).name}",
                                          chosen, clean_alpha, samples_per_frame, frame_context,
                                          work_size)  # fmt: skip

    r = guarded("map-train", run)
    typer.echo(f"map-train: alpha operating point scale {r['scale']:.3f} shift {r['shift']:.3f} on {r['frames']} frames; "
               f"mean alpha on clean frames {r['before']['mean_alpha_clean']:.3f} -> {r['mean_alpha_clean']:.3f}, "
               f"on corrupted pixels {r['before']['mean_alpha_corrupted']:.3f} -> {r['mean_alpha_corrupted']:.3f}; wrote {out}")  # fmt: skip
    f = r.get("frame")
    if f is not None:
        typer.echo(f"map-train: frame context weight {f['weight']:g} center {f['center']:g} lift {f['lift']:.3f}; "
                   f"AUROC corrupted {f['before']['auroc_corrupted']:.3f} -> {f['auroc_corrupted']:.3f}, "
                   f"label changed {f['before']['auroc_changed']:.3f} -> {f['auroc_changed']:.3f}")  # fmt: skip


def _calibrate(out, sequence, n_frames, width, height, init_checkpoint, corruptions, probability,
               severities, seed) -> None:  # fmt: skip
    """``map-train --mode calibrate``: the temperature (logit scaling) refitted on labelled frames."""
    if init_checkpoint is None:
        _fail("map-train", "--mode calibrate needs --init-checkpoint (the checkpoint to calibrate)")

    def run():
        from evmap.perception.train import recalibrate

        return recalibrate(init_checkpoint, out, sequence, _synthetic_options(sequence, n_frames, width, height),
                           [c for c in corruptions.split(",") if c], probability,
                           [int(v) for v in severities.split(",")], seed)  # fmt: skip

    r = guarded("map-train", run)
    typer.echo(f"map-train: temperature {r['temperature']:.4f} on {r['frames']} frames (ECE {r['ece_before']:.4f} "
               f"-> {r['ece_after']:.4f}); wrote {out}")  # fmt: skip


def _fit_ema(out, sequence, n_frames, width, height, init_checkpoint, corruptions, probability,
             severities, seed, clip_len, smooth_weight) -> None:  # fmt: skip
    """``map-train --mode temporal_ema``: pick the EMA decay on training clips (the GRU's
    objective) and write a map-build config that uses it."""

    def run():
        import yaml
        from evmap.base.files import atomic_write
        from evmap.perception.temporal_gru import fit_ema_decay, training_clips

        from ..config import DEFAULT_CHECKPOINT

        opts = _synthetic_options(sequence, n_frames, width, height)
        clips = training_clips(init_checkpoint or DEFAULT_CHECKPOINT, sequence, opts,
                               tuple(c for c in corruptions.split(",") if c), probability,
                               tuple(int(s) for s in severities.split(",")), seed, clip_len)  # fmt: skip
        decay, losses = fit_ema_decay(clips, smooth_weight)
        text = yaml.safe_dump(
            {"perception": {"alpha_temporal": "ema", "alpha_ema_decay": float(decay)}}
        )
        with atomic_write(out, "w") as fh:
            fh.write("# map-train --mode temporal_ema: the decay with the lowest clip loss\n")
            fh.write(
                "# loss by decay: " + ", ".join(f"{k}: {v:.4f}" for k, v in losses.items()) + "\n"
            )
            fh.write(text)
        return decay, losses

    decay, losses = guarded("map-train", run)
    typer.echo(
        f"map-train: EMA decay {decay} (clip loss {losses[decay]:.4f}; no fusion {losses[0.0]:.4f}); "
        f"wrote {out} (use: map-build … --config {out})"
    )


def _train_gru(out, sequence, n_frames, width, height, init_checkpoint, epochs, corruptions,
               probability, severities, seed, quiet, gru: dict) -> None:  # fmt: skip
    """``map-train --mode temporal_gru``: fit the GRU α fusion layer and write it to ``out``."""

    def run():
        import time

        from evmap.perception.temporal_gru import fit_on_sequence, save_alpha_gru

        from ..config import DEFAULT_CHECKPOINT

        opts = _synthetic_options(sequence, n_frames, width, height)

        def progress(epoch, total, loss):
            if not quiet:
                typer.echo(f"epoch {epoch}/{total} loss={loss:.4f}", err=True)

        t = time.perf_counter()
        net, meta = fit_on_sequence(init_checkpoint or DEFAULT_CHECKPOINT, sequence, opts,
                                    tuple(c for c in corruptions.split(",") if c), probability,
                                    tuple(int(s) for s in severities.split(",")), seed, epochs=epochs,
                                    progress=progress, **gru)  # fmt: skip
        save_alpha_gru(out, net, meta)
        return time.perf_counter() - t, meta

    seconds, meta = guarded("map-train", run)
    typer.echo(
        f"map-train: wrote the alpha GRU layer {out} in {seconds:.0f} s ({meta['frames']} frames)"
    )


def train_main() -> None:
    """Console entry point of ``map-train``."""
    train_app()


def _self_train(out, sequence, init_checkpoint, rounds, round_epochs, synthetic_frames, seed, quiet) -> None:  # fmt: skip
    """``map-train --mode self_train``: a range network taught by its own maps of ``sequence``."""

    def run():
        from ..config import DEFAULT_RANGE_CHECKPOINT
        from ..self_train import SelfTrainConfig, self_train

        def progress(info):
            if not quiet:
                typer.echo(f"round {info['round']}: {info['confident_voxels']} of {info['voxels']} voxels sure, "
                           f"{info['points_labelled']:.1%} of the points labelled; synthetic val mIoU "
                           f"{info['synthetic_val']['miou']:.3f} ({info['seconds']:.0f} s)", err=True)  # fmt: skip

        cfg = SelfTrainConfig(recording=sequence, checkpoint=str(init_checkpoint or DEFAULT_RANGE_CHECKPOINT),
                              rounds=rounds, epochs=round_epochs, n_synthetic=synthetic_frames, seed=seed)  # fmt: skip
        return self_train(cfg, out, progress)

    res = guarded("map-train", run)
    typer.echo(f"map-train: wrote {res['checkpoint']} after {len(res['rounds'])} rounds; each round's map, "
               f"checkpoint and figures in {res['work_dir']}")  # fmt: skip
