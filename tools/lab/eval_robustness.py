"""``map-eval robustness SEQUENCE``: does trust change the map where the sensor fails?

One pass over the frames builds, side by side and from the same segmenter outputs:

- the **reference**: the map of the *clean* sequence, undiscounted (so unlabelled recordings work);
- the variants on the sequence corrupted in **bursts** (``BurstCorruptedSequence``): ``none``
  (V1), ``global`` (V2, one α for every pixel), ``oracle`` (V3 with the exact corruption mask:
  α = 0 on corrupted pixels, 1 elsewhere — the map that never fuses them), one ``alpha:NAME``
  per α-Net and ``alpha:NAME+ema`` (the first α-Net, temporally filtered); ``alpha:NAME+ref``
  per image α-Net with a known training camera: as ``--alpha-reference recording`` fuses it, each
  run's reference read off its own sampled frames (the corrupted run's bursts included);
- ``clean+alpha:NAME``: the α-Net applied to the clean sequence (selectivity: it should agree with
  the reference on nearly every voxel);
- camera frames: ``alpha:NAME+map`` (map-aware trust on top of the α-Net: ``--alpha-map
  map-only``) and, with ``eyes_margin``, ``alpha:NAME+map+eyes`` (map trust that also weighs each
  frame by its appearance distrust against the recording's: ``--alpha-map on``; the CLI gives
  ``eyes_margin`` 0.05, its margin), each with its ``clean+`` twin; their map trust frame by
  frame goes to ``results.json → map_trust_frames``. With ``scale_choice`` also
  ``alpha:NAME+map+eyes+scales``: the same on the α the eyes choose the scale of
  (``--alpha-scales eyes``); which frames each run took smaller goes to
  ``results.json → frames_seen_smaller``.

Per variant: agreement of voxel labels with the reference over all common voxels and over the
voxels seen mostly in corrupted pixels (split by the corruption event that saw them most), voxel
ECE against the reference labels, ignorance and conflict on agreeing vs disagreeing voxels, and
**gap closed** = (variant − none) / (oracle − none). With labels (and the segmenter's classes):
voxel mIoU / ECE against them and the gap closed in mIoU. Per α-Net and per pixel of the
corrupted frames: AUROC of ``1 − α`` for corrupted pixels and for pixels whose label the
corruption changed (negatives: all other pixels, clean frames included), split by kind and
severity; mean α on clean frames and on corrupted pixels.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CAMERA_KINDS = ("gaussian_noise", "motion_blur", "fog", "dark", "overexposure", "depth_holes",
                "depth_noise")  # fmt: skip
LIDAR_KINDS = ("beam_dropout", "lidar_noise")
PIXELS_PER_FRAME = 20_000
FRAME_KEYS = ("disagreement", "reference", "frame_factor", "eyes_factor", "mean_alpha_map")
MAP_KEYS = ("agreement_all", "agreement_corrupted", "gap_closed_corrupted", "gap_closed_all",
            "voxel_ece_vs_reference", "voxel_miou", "gap_closed_miou", "voxel_ece",
            "mean_ignorance_agree", "mean_ignorance_disagree", "mean_conflict_agree",
            "mean_conflict_disagree", "mean_alpha")  # fmt: skip


@dataclass
class _Pixels:
    """Sampled pixels of corrupted frames for one α-Net."""

    score: list = field(default_factory=list)  # 1 − α
    noise: list = field(default_factory=list)
    changed: list = field(default_factory=list)
    event: list = field(default_factory=list)
    clean_sum: float = 0.0
    clean_n: int = 0


def gap_closed(variant: float, none: float, oracle: float) -> float:
    """``(variant − none) / (oracle − none)``: 0 for ``none``, 1 for ``oracle`` (NaN without a gap)."""
    gap = oracle - none
    if not np.isfinite(gap) or abs(gap) < 1e-12:
        return float("nan")
    return float((variant - none) / gap)


def compare_maps(view, ref, attribution, n_events: int) -> dict:
    """Agreement of ``view`` with the reference view ``ref`` on their common voxels that have at
    least one clean view in the corrupted run.

    ``attribution`` is a ``vote`` map whose class 0 counts clean observations and class ``1 + e``
    the observations in corrupted pixels of event ``e``.
    """
    from evmap.mapping import metrics

    common, iv, ir = np.intersect1d(view.keys, ref.keys, assume_unique=True, return_indices=True)
    found, att = attribution.query_keys(common)
    share, clean_views = np.ones(len(common)), np.zeros(len(common))
    event = np.full(len(common), -1)
    share[found] = 1 - att.probs[:, 0]
    clean_views[found] = att.probs[:, 0] * att.n_obs
    event[found] = att.probs[:, 1:].argmax(1) if n_events else -1
    # Scored: voxels with at least one clean view in the corrupted run, the same set for every
    # variant (a voxel seen only in corrupted pixels is vacuous in the oracle map: no label to score)
    keep = clean_views > 0.5
    n_unscored = int((~keep).sum())
    common, iv, ir, share, event = common[keep], iv[keep], ir[keep], share[keep], event[keep]
    agree = view.labels[iv] == ref.labels[ir]
    mostly = share > 0.5
    out = {
        "common_voxels": int(len(common)),
        "voxels_without_clean_view": n_unscored,
        "corrupted_voxels": int(mostly.sum()),
        "agreement_all": float(agree.mean()) if len(agree) else float("nan"),
        "agreement_corrupted": float(agree[mostly].mean()) if mostly.any() else float("nan"),
        "voxel_ece_vs_reference": metrics.expected_calibration_error(view.probs[iv], ref.labels[ir])
        if len(common)
        else float("nan"),
    }
    for name, values in (("ignorance", view.ignorance[iv]), ("conflict", view.conflict[iv])):
        for tag, sel in (("agree", agree), ("disagree", ~agree)):
            v = values[sel]
            ok = v[np.isfinite(v)]
            out[f"mean_{name}_{tag}"] = float(ok.mean()) if ok.size else float("nan")
    out["agreement_by_event"] = {
        int(e): float(agree[mostly & (event == e)].mean())
        for e in range(n_events)
        if (mostly & (event == e)).any()
    }
    return out


def run(
    out_dir: str | Path,
    sequence: str,
    segmenter: str = "evmap",
    checkpoint: str | None = None,
    alpha_checkpoints: list[str] | None = None,
    frames: str | None = None,
    kinds: tuple[str, ...] | None = None,
    severities: tuple[int, ...] = (3, 4, 5),
    region: str = "patches",
    corrupted_fraction: float = 0.3,
    burst_len: int = 10,
    coverage: float = 0.3,
    voxel_size_m: float = 0.05,
    discount: str = "scale",
    global_alpha: float = 0.5,
    ema_decay: float = 0.6,
    seed: int = 0,
    progress=None,
    eyes_margin: float | None = None,
    scale_choice: bool = False,
    working_scale: int = 0,
) -> dict:
    """Run the benchmark; write ``results.json``, ``table.md``, ``by_kind.png`` and ``worst_frames.png``.

    ``scale_choice`` (with ``eyes_margin``, camera frames): per image-only α-Net also
    ``alpha:NAME+map+eyes+scales``, map trust with the eyes on the α the eyes choose the scale
    of (``--alpha-scales eyes``, :mod:`evmap.perception.scale_choice`; a choice per run).
    ``working_scale`` N > 0 (camera frames): each image-only α-Net also as ``NAME@N``, run on the
    frames shrunk to a shorter side of N pixels (``map-build --alpha-working-scale N``)."""
    import torch

    bench = _Benchmark(sequence, segmenter, checkpoint, alpha_checkpoints, frames, kinds, severities,
                       region, corrupted_fraction, burst_len, coverage, voxel_size_m, discount,
                       global_alpha, ema_decay, seed, eyes_margin, scale_choice, working_scale)  # fmt: skip
    with torch.inference_mode():
        for i in range(len(bench.base)):
            bench.step(i)
            if progress is not None:
                progress(i + 1, len(bench.base))
    return bench.finish(Path(out_dir))


class _Benchmark:
    """One pass of the benchmark: the maps of every variant, built frame by frame (:meth:`step`),
    then compared (:meth:`finish`)."""

    def __init__(self, sequence, segmenter, checkpoint, alpha_checkpoints, frames, kinds, severities,
                 region, corrupted_fraction, burst_len, coverage, voxel_size_m, discount, global_alpha,
                 ema_decay, seed, eyes_margin, scale_choice, working_scale=0) -> None:  # fmt: skip
        from evmap.datasets import BurstCorruptedSequence
        from evmap.mapping.evaluation import VoxelGroundTruth
        from evmap.mapping.voxel_map import VoxelMap
        from evmap.perception.checkpoint import load_alpha_net
        from evmap.perception.perceiver import Perceiver
        from evmap.perception.temporal import AlphaEMA

        from ..config import MappingConfig
        from ..perception_loader import SegmenterOptions, load_perception

        self.depth_range = MappingConfig()  # map-build's depth limits
        self.sequence, self.segmenter, self.frames, self.discount = sequence, segmenter, frames, discount
        self.alpha_checkpoints, self.voxel_size_m = alpha_checkpoints, voxel_size_m
        base, first, lidar = _open_frames(sequence, frames)
        self.base, self.lidar = base, lidar
        self.loaded = loaded = load_perception(segmenter, checkpoint, (alpha_checkpoints or [None])[0],
                                               SegmenterOptions(lidar=lidar))  # fmt: skip
        nets: dict = {}
        if loaded.alpha_net is not None:
            nets[Path(loaded.alpha_source).stem] = loaded.alpha_net
        for path in (alpha_checkpoints or [])[1:]:
            nets[Path(path).stem] = load_alpha_net(path)[0]
        self.net_sources = dict(zip(nets, [loaded.alpha_source, *(alpha_checkpoints or [])[1:]]))
        if working_scale and not lidar:  # each image α-Net also as --alpha-working-scale runs it
            from evmap.perception.alpha_net import DualAlphaNet, WorkingScale

            for name, net in list(nets.items()):
                if not isinstance(net, DualAlphaNet):
                    nets[f"{name}@{working_scale}"] = WorkingScale(net.inner if isinstance(net, WorkingScale) else net,
                                                                   working_scale)  # fmt: skip
                    self.net_sources[f"{name}@{working_scale}"] = f"{self.net_sources[name]} at a shorter side of {working_scale}"
        self.kinds = kinds = tuple(kinds) if kinds else (LIDAR_KINDS if lidar else CAMERA_KINDS)
        self.schedule_args = {"severities": list(severities), "region": region,
                              "corrupted_fraction": corrupted_fraction, "burst_len": burst_len,
                              "coverage": coverage, "seed": seed}  # fmt: skip
        self.bursts = BurstCorruptedSequence(base, kinds, severities, corrupted_fraction, burst_len, region,
                                             coverage, seed)  # fmt: skip
        self.nets = nets
        self.events = sorted({e[:2] for e in self.bursts.schedule if e is not None})
        self.event_id = {e: j for j, e in enumerate(self.events)}
        self.k = k = len(loaded.class_names)
        self.seg = Perceiver(loaded.segmenter, None, "none")
        # each image α-Net with a shipped training camera also as --alpha-reference recording
        # fuses it (NAME+ref): the corrupted and the clean run each read their own reference off
        # their own sampled frames before the pass
        self.ref_runs = {} if lidar else self._references(nets)
        for v, (n, _, _) in self.ref_runs.items():
            nets[v] = nets[n]  # its Perceiver discounts with the α given; the net is not run
            self.net_sources[v] = f"{self.net_sources[n]} with the recording reference"
        self.rules = {"none": Perceiver(None, None, "none"),
                      "global": Perceiver(None, None, "global", global_alpha=global_alpha),
                      "oracle": Perceiver(None, None, "mask", alpha_noisy=0.0, alpha_clean=1.0)}  # fmt: skip
        self.learned = {name: Perceiver(None, net, discount) for name, net in nets.items()}
        self.ema_name = f"alpha:{next(iter(nets))}+ema" if nets and not lidar else None
        self.ema = AlphaEMA(ema_decay) if self.ema_name else None

        def new_map():
            return VoxelMap(voxel_size_m, k, "dempster", "frame_mean", loaded.class_names, track_alpha=True)

        self.reference = new_map()
        self.maps = {name: new_map() for name in (*self.rules, *(f"alpha:{n}" for n in nets))}
        if self.ema_name:
            self.maps[self.ema_name] = new_map()
        self.clean_maps = {f"clean+alpha:{n}": new_map() for n in nets}
        self.aware, self.choices = _aware_variants(nets, lidar, eyes_margin, scale_choice)
        self.seen_smaller = {v: {"corrupted_run": [], "clean_run": []} for v in self.choices}
        for v in self.aware:
            self.maps[f"alpha:{v}"] = new_map()
            self.clean_maps[f"clean+alpha:{v}"] = new_map()
        self.attribution = VoxelMap(voxel_size_m, len(self.events) + 1, "vote", "per_point")
        labelled = first.labels is not None and tuple(base.class_names or ()) == loaded.class_names
        self.gt = VoxelGroundTruth(voxel_size_m, k) if labelled else None
        self.pixels = {n: _Pixels() for n in (*nets, *self.aware)}
        self.frame_log = {v: {"corrupted_run": [], "clean_run": []} for v in self.aware}  # map trust per frame
        self.trust_ms: dict[bool, list[float]] = {False: [], True: []}  # map trust's ms a frame
        self.rng = np.random.default_rng(seed)
        self.strips: list[tuple[float, int, dict]] = []

    def project(self, frame):
        from evmap.datasets.range_image import spherical_projection
        from evmap.mapping.backproject import backproject_depth, transform_points

        if frame.depth_m is not None:
            d = self.depth_range
            return None, backproject_depth(frame.depth_m, frame.K, frame.world_from_sensor, frame.rgb,
                                           1, d.min_depth_m, d.max_depth_m)  # fmt: skip
        proj = spherical_projection(frame.points, width=2048)
        return proj, transform_points(frame.points, frame.world_from_sensor, 0.5, 100.0)

    def _references(self, nets: dict) -> dict:
        """``{NAME+ref: (NAME, corrupted run's, clean run's ReferencedAlpha)}`` of the image
        α-Nets whose training camera's statistics are known, each reference read off the
        sampled frames of its run."""
        from evmap.perception.alpha_reference import ReferencedAlpha, load_training_statistics, sample_positions

        from ..config import alpha_statistics_for

        out = {}
        positions = sample_positions(len(self.base))
        for n, net in nets.items():
            path = alpha_statistics_for(self.net_sources[n])
            if path is None or "@" in n or getattr(net, "uses_evidence", False):
                continue
            try:
                runs = [ReferencedAlpha(net, load_training_statistics(path)) for _ in range(2)]
            except ValueError:  # not an α-Net of context nets
                continue
            for ra, corrupted in zip(runs, (True, False), strict=True):
                frames = ((j, self.seg._input(self._frame(j, corrupted), None)) for j in positions)
                ra.build(frames, len(positions))
            out[f"{n}+ref"] = (n, *runs)
        return out

    def _frame(self, i: int, corrupted: bool):
        clean = self.base[i]
        return self.bursts.corrupt_frame(i, clean) if corrupted else clean

    def perceive(self, frame, proj, i: int = 0, corrupted: bool = False):
        """Evidence (grid, K), every α-Net's α (grid) and the networks' input for frame ``i`` of
        the corrupted or the clean run."""
        import torch
        from evmap.perception.alpha_net import predict_alpha

        x = self.seg._input(frame, proj)
        e = self.loaded.segmenter(x)  # (1, K, H, W)
        alphas = {n: predict_alpha(net, x, e)[0] for n, net in self.nets.items() if n not in self.ref_runs}
        for v, (_, ra_corrupted, ra_clean) in self.ref_runs.items():
            alphas[v] = (ra_corrupted if corrupted else ra_clean)(x, i)[0]
        e = e[0].movedim(0, -1)
        if proj is not None:
            rows, cols = torch.as_tensor(proj.rows), torch.as_tensor(proj.cols)
            e = e[rows, cols]
            alphas = {n: a[rows, cols] for n, a in alphas.items()}
        return e.float(), {n: a.float().numpy() for n, a in alphas.items()}, x

    def fuse(self, m, obs, bp) -> None:
        k = self.k
        m.integrate(bp.points_world, obs.bpa.reshape(-1, k + 1)[bp.pixel_index], obs.alpha.reshape(-1)[bp.pixel_index])

    def step(self, i: int) -> None:
        """Frame ``i``: clean and corrupted, perceived once, fused into every variant's map."""
        clean = self.base[i]
        frame = self.bursts.corrupt_frame(i, clean)
        event = self.bursts.schedule[i]
        proj_c, bp_c = self.project(clean)
        e_c, a_c, x_c = self.perceive(clean, proj_c, i)
        if event is None:
            bp, e_x, a_x, x_x = bp_c, e_c, dict(a_c), x_c
            for v, (_, ra_corrupted, _) in self.ref_runs.items():  # the corrupted run's own reference
                a_x[v] = ra_corrupted(x_c, i)[0].float().numpy()
        else:
            proj, bp = self.project(frame)
            e_x, a_x, x_x = self.perceive(frame, proj, i, corrupted=True)
        mask = frame.noise_mask if frame.noise_mask is not None else np.zeros(e_x.shape[:-1], bool)
        ref_obs = self.rules["none"].observe(e_c, None, None)
        self.fuse(self.reference, ref_obs, bp_c)
        if self.gt is not None:
            y = clean.labels.reshape(-1) if clean.depth_m is not None else clean.labels
            self.gt.add(bp_c.points_world, y[bp_c.pixel_index])
        for name, rule in self.rules.items():
            self.fuse(self.maps[name], rule.observe(e_x, mask, None), bp)
        seen = {}  # per α-Net: its observations of the corrupted and of the clean frame
        for name, perc in self.learned.items():
            seen[name] = (perc.observe(e_x, mask, a_x[name]), perc.observe(e_c, None, a_c[name]))
            self.fuse(self.maps[f"alpha:{name}"], seen[name][0], bp)
            self.fuse(self.clean_maps[f"clean+alpha:{name}"], seen[name][1], bp_c)
        map_alpha = self._map_aware(event, seen, (bp, bp_c), (x_x, x_c), (a_x, a_c), (e_x, e_c), mask)
        if self.ema_name:
            first_net = next(iter(self.nets))
            fused = self.ema.update(a_x[first_net], frame.depth_m, frame.K, frame.world_from_sensor)
            self.fuse(self.maps[self.ema_name], self.learned[first_net].observe(e_x, mask, fused), bp)
        self._attribute(bp, mask, event)
        self._pixel_stats(i, frame, event, ref_obs.labels, e_x.argmax(-1).numpy(), a_x, map_alpha, mask)

    def _map_aware(self, event, seen, bps, xs, alphas, evidences, mask) -> dict:
        """The map-aware variants of the frame, on the corrupted and the clean run; returns each
        variant's α times map trust on the corrupted frame."""
        import torch
        from evmap.perception.map_trust import block_cells

        k, map_alpha = self.k, {}
        for variant, (name, mt, mt_clean) in self.aware.items():
            runs = [(self.maps[f"alpha:{variant}"], mt, seen[name][0], bps[0]),
                    (self.clean_maps[f"clean+alpha:{variant}"], mt_clean, seen[name][1], bps[1])]  # fmt: skip
            distrusts = [None if mt.eyes_margin is None else 1.0 - float(np.mean(a[name])) for a in alphas]
            if variant in self.choices:  # the α each run's eyes choose the scale of
                for j, (choice, x_, a_, e_, mask_) in enumerate(
                    zip(self.choices[variant], xs, alphas, evidences, (mask, None))
                ):
                    a_sel, distrusts[j], smaller = choice.choose(x_, torch.as_tensor(a_[name]))
                    self.seen_smaller[variant][("corrupted_run", "clean_run")[j]].append(smaller)
                    if smaller:  # otherwise the α-Net's own observation of the frame stands
                        runs[j] = (*runs[j][:2], self.learned[name].observe(e_, mask_, a_sel.numpy()), runs[j][3])
            for (m, trust, obs, b), distrust in zip(runs, distrusts, strict=True):
                cells, n_cells = block_cells(tuple(obs.alpha.shape[:2]), trust.block)
                t0 = time.perf_counter()
                bpas = trust.discount(m, b.points_world, obs.bpa.reshape(-1, k + 1),
                                      b.pixel_index, cells, n_cells, distrust)  # fmt: skip
                if trust is mt and variant == f"{name}+map":  # its cost, clean or corrupted
                    self.trust_ms[event is not None].append(1e3 * (time.perf_counter() - t0))
                m.integrate(b.points_world, bpas, obs.alpha.reshape(-1)[b.pixel_index], rows=b.pixel_index)
            map_alpha[variant] = runs[0][2].alpha * mt.row_alpha.reshape(alphas[0][name].shape)
            for run_name, t in (("corrupted_run", mt), ("clean_run", mt_clean)):
                self.frame_log[variant][run_name].append({k_: t.last[k_] for k_ in FRAME_KEYS})
        return map_alpha

    def _attribute(self, bp, mask, event) -> None:
        """Which observations were corrupted, and by which event."""
        flat_mask = mask.reshape(-1)[bp.pixel_index]
        onehot = np.zeros((len(flat_mask), len(self.events) + 2), np.float32)
        onehot[:, 0] = ~flat_mask
        if event is not None:
            onehot[flat_mask, 1 + self.event_id[event[:2]]] = 1
        self.attribution.integrate(bp.points_world, onehot)

    def _pixel_stats(self, i, frame, event, labels_c, labels_x, a_x, map_alpha, mask) -> None:
        same_grid = labels_c.shape == labels_x.shape
        for name, px in self.pixels.items():
            a = map_alpha[name] if name in map_alpha else a_x[name]
            if event is None:
                px.clean_sum += float(a.sum())
                px.clean_n += int(a.size)
            pick = self.rng.choice(a.size, min(a.size, PIXELS_PER_FRAME), replace=False)
            px.score.append(1 - a.reshape(-1)[pick])
            px.noise.append(mask.reshape(-1)[pick])
            px.changed.append((labels_c != labels_x).reshape(-1)[pick] if same_grid else np.zeros(len(pick), bool))
            px.event.append(np.full(len(pick), -1 if event is None else self.event_id[event[:2]]))
        if event is not None and same_grid and frame.rgb is not None and self.nets:
            changed = float((labels_c != labels_x).mean())
            self.strips.append((changed, i, {"rgb": frame.rgb, "alpha": a_x[next(iter(self.nets))],
                                             "clean": labels_c, "corrupted": labels_x,
                                             "event": f"{event[0]}:{event[1]}:{event[2]}"}))  # fmt: skip
            self.strips = sorted(self.strips, key=lambda s: -s[0])[:4]

    def finish(self, out: Path) -> dict:
        """Every variant against the reference; writes the outputs and returns the results."""
        from ..stages.clock import finite

        out.mkdir(parents=True, exist_ok=True)
        variants = self._variant_rows()
        bursts, loaded = self.bursts, self.loaded
        result = {
            "sequence": self.sequence,
            "frames": self.frames,
            "segmenter": self.segmenter,
            "checkpoint": str(loaded.checkpoint),
            "alpha_nets": self.net_sources,
            "discount": self.discount,
            "schedule": {"kinds": list(self.kinds), **self.schedule_args,
                         "corrupted_frames": int(bursts.corrupted.sum()), "frames": len(self.base),
                         "events": [f"{k_}:{s_}" for k_, s_ in self.events],
                         "per_frame": [None if e is None else ":".join(map(str, e)) for e in bursts.schedule]},
            "variants": variants,
            "pixel": {name: _pixel_figures(px, self.events) for name, px in self.pixels.items()},
            "map_trust_frames": {n: _frame_figures(log, bursts.corrupted) for n, log in self.frame_log.items()},
            "frames_seen_smaller": {v: _smaller_figures(r, bursts.corrupted) for v, r in self.seen_smaller.items()},
            "map_trust_ms": {"clean_frames": float(np.mean(self.trust_ms[False])) if self.trust_ms[False] else None,
                             "corrupted_frames": float(np.mean(self.trust_ms[True])) if self.trust_ms[True] else None},
        }  # fmt: skip
        (out / "results.json").write_text(json.dumps(finite(result), indent=2))
        (out / "table.md").write_text(table(result))
        _plots(out, result, self.strips, loaded.class_names)
        return result

    def _variant_rows(self) -> dict[str, dict]:
        from evmap.mapping.evaluation import evaluate_map

        ref_view = self.reference.decode()
        variants: dict[str, dict] = {}
        for name, m in {**self.maps, **self.clean_maps}.items():
            view = m.decode()
            row = compare_maps(view, ref_view, self.attribution, len(self.events))
            row["voxels"] = len(view)
            row["mean_alpha"] = float(np.nanmean(view.mean_alpha)) if view.mean_alpha is not None else float("nan")
            if self.gt is not None:
                mm = evaluate_map(view, self.gt)
                row.update(voxel_miou=mm.get("voxel_miou", float("nan")), voxel_ece=mm.get("voxel_ece", float("nan")))
            variants[name] = row
        if self.gt is not None:
            mm = evaluate_map(ref_view, self.gt)
            variants["reference"] = {"voxels": len(ref_view), "voxel_miou": mm.get("voxel_miou"),
                                     "voxel_ece": mm.get("voxel_ece")}  # fmt: skip
        none, oracle = variants["none"], variants["oracle"]
        for name, row in variants.items():
            if name.startswith("clean+") or name == "reference":
                continue
            for key, metric in (("gap_closed_corrupted", "agreement_corrupted"), ("gap_closed_all", "agreement_all"),
                                ("gap_closed_miou", "voxel_miou")):  # fmt: skip
                if metric in row and row[metric] is not None:
                    row[key] = gap_closed(row[metric], none[metric], oracle[metric])
            if "agreement_by_event" in row:
                row["gap_closed_by_event"] = {
                    e: gap_closed(v, none["agreement_by_event"].get(e, np.nan), oracle["agreement_by_event"].get(e, np.nan))
                    for e, v in row["agreement_by_event"].items()
                }
        return variants


def _open_frames(sequence: str, frames: str | None):
    """``(frames, the first, LiDAR?)`` of the benchmark: pose-less scans posed by KISS-ICP, as
    map-build does."""
    from evmap.datasets import FrameRange, open_sequence, parse_frame_range

    base = open_sequence(sequence)
    if frames:
        base = FrameRange(base, *parse_frame_range(frames))
    first = base[0]
    lidar = first.points is not None and first.depth_m is None
    if lidar and not getattr(base, "has_poses", True):
        from evmap.datasets.odometry import PosedSequence, kiss_icp_poses

        poses = kiss_icp_poses(base[i].points for i in range(len(base)))
        base = PosedSequence(base, dict(enumerate(poses)))
        first = base[0]
    return base, first, lidar


def _aware_variants(nets: dict, lidar: bool, eyes_margin, scale_choice: bool):
    """The map-aware variants (camera frames): the appearance α, then the map checks the frame
    (and, with ``eyes_margin``, a second variant also weighs each frame by its appearance
    distrust against the recording's own); per variant: its α-Net, the corrupted and the clean
    run's map trust. With ``scale_choice``, the eyes choose the scale too: per variant, the
    choice of the corrupted and of the clean run."""
    from evmap.perception.map_trust import MapTrust
    from evmap.perception.scale_choice import ScaleChoice

    aware: dict[str, tuple] = {}
    for n in [] if lidar else nets:
        aware[f"{n}+map"] = (n, MapTrust(), MapTrust())
        if eyes_margin is not None:
            aware[f"{n}+map+eyes"] = (n, MapTrust(eyes_margin=eyes_margin), MapTrust(eyes_margin=eyes_margin))
    choices: dict[str, tuple] = {}
    if scale_choice and not lidar:
        if eyes_margin is None:
            raise ValueError("the scale choice is measured with map trust and the eyes: give an eyes margin")
        for n, net in nets.items():
            if not getattr(net, "uses_evidence", False):
                aware[f"{n}+map+eyes+scales"] = (n, MapTrust(eyes_margin=eyes_margin), MapTrust(eyes_margin=eyes_margin))
                choices[f"{n}+map+eyes+scales"] = (ScaleChoice(net, margin=eyes_margin),
                                                   ScaleChoice(net, margin=eyes_margin))  # fmt: skip
    return aware, choices


def _smaller_figures(flags: dict, corrupted: np.ndarray) -> dict:
    """Which frames the eyes took smaller (``flags``: per run, one bool a frame), and how many
    of the corrupted frames (``corrupted (F,)`` bool) and of the others."""
    bad = np.asarray(corrupted, bool)
    cor, clean = np.asarray(flags["corrupted_run"], bool), np.asarray(flags["clean_run"], bool)
    return {**{k: [bool(x) for x in f] for k, f in flags.items()},
            "summary": {"corrupted_frames": int(bad.sum()), "corrupted_frames_seen_smaller": int((cor & bad).sum()),
                        "clean_frames_seen_smaller": int((cor & ~bad).sum()),
                        "clean_run_frames_seen_smaller": int(clean.sum()), "frames": len(bad)}}  # fmt: skip


def _frame_figures(log: dict, corrupted: np.ndarray) -> dict:
    """Map trust frame by frame, on the corrupted run and on the clean one (``log``: the
    :attr:`MapTrust.last` figures of every frame), and how well the frame's disagreement in excess
    of its reference tells the corrupted frames (``corrupted (F,)`` bool) from the clean ones:
    its AUROC over the frames that had a reference, and the mean frame factor of each group."""
    from evmap.mapping.metrics import auroc

    out: dict = dict(log)
    cor = log["corrupted_run"]
    judged = [
        i
        for i, f in enumerate(cor)
        if f["reference"] is not None and f["disagreement"] == f["disagreement"]
    ]
    excess = np.array([cor[i]["disagreement"] - cor[i]["reference"] for i in judged])
    bad = np.asarray(corrupted, bool)
    is_bad = bad[judged]
    factor = np.array([f["frame_factor"] for f in cor])
    clean_factor = np.array([f["frame_factor"] for f in log["clean_run"]])
    out["summary"] = {
        "frames_judged": len(judged),
        "auroc_excess_disagreement_corrupted_frame": auroc(excess, is_bad) if len(judged) else float("nan"),
        "mean_frame_factor_corrupted_frames": float(factor[bad].mean()) if bad.any() else float("nan"),
        "mean_frame_factor_clean_frames": float(factor[~bad].mean()) if (~bad).any() else float("nan"),
        "mean_frame_factor_clean_run": float(clean_factor.mean()) if len(clean_factor) else float("nan"),
        "clean_run_frames_discounted": float((clean_factor < 1).mean()) if len(clean_factor) else float("nan"),
    }  # fmt: skip
    return out


def _pixel_figures(px: _Pixels, events: list) -> dict:
    from evmap.mapping.metrics import auroc

    out = {"mean_alpha_clean_frames": px.clean_sum / px.clean_n if px.clean_n else float("nan")}
    if not px.score:
        return out
    s, nz, ch, ev = (np.concatenate(v) for v in (px.score, px.noise, px.changed, px.event))
    # positives: corrupted pixels (or changed labels); negatives: every other pixel of all frames
    in_corrupted = (ev >= 0) & ~nz
    out.update(auroc_corrupted=auroc(s, nz), auroc_label_changed=auroc(s, ch),
               mean_alpha_corrupted_pixels=float(1 - s[nz].mean()) if nz.any() else float("nan"),
               mean_alpha_clean_pixels_of_corrupted_frames=float(1 - s[in_corrupted].mean())
               if in_corrupted.any() else float("nan"),
               label_changed_fraction_corrupted=float(ch[nz].mean()) if nz.any() else float("nan"),
               # labels the corruption changed outside its region (the segmenter's wide context):
               # no α of those pixels' own appearance can see them
               changed_outside_share=float((ch & ~nz).sum() / max(ch.sum(), 1)))  # fmt: skip
    by = {}
    for e, (kind, sev) in enumerate(events):
        sel = (ev == e) | (ev < 0)  # this event's frames and the clean frames
        by[f"{kind}:{sev}"] = {"auroc_corrupted": auroc(s[sel], nz[sel]),
                               "auroc_label_changed": auroc(s[sel], ch[sel]),
                               "mean_alpha_corrupted_pixels": float(1 - s[sel & nz].mean()) if (sel & nz).any() else float("nan")}  # fmt: skip
    out["by_event"] = by
    return out


def _f(v) -> str:
    return f"{v:.3f}" if isinstance(v, (int, float)) and v == v and v is not None else "n/a"


def table(result: dict) -> str:
    """Markdown: map variants, then pixel figures per α-Net, then per corruption event."""
    sched = result["schedule"]
    lines = [f"# map-eval robustness: {result['sequence']} {result['frames'] or ''}", "",
             f"segmenter {result['segmenter']} ({Path(result['checkpoint']).name}), discount {result['discount']}; "
             f"{sched['corrupted_frames']}/{sched['frames']} frames corrupted in bursts of {sched['burst_len']} "
             f"({sched['region']}, severities {sched['severities']}), events: {', '.join(sched['events'])}", ""]  # fmt: skip
    keys = [k for k in MAP_KEYS if any(k in r for r in result["variants"].values())]
    lines += ["| variant | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 1)]
    for name, r in result["variants"].items():
        lines.append(f"| {name} | " + " | ".join(_f(r.get(k)) for k in keys) + " |")
    pkeys = ["auroc_corrupted", "auroc_label_changed", "mean_alpha_clean_frames",
             "mean_alpha_corrupted_pixels", "label_changed_fraction_corrupted", "changed_outside_share"]  # fmt: skip
    lines += [
        "",
        "| alpha-net (pixels) | " + " | ".join(pkeys) + " |",
        "|" + "---|" * (len(pkeys) + 1),
    ]
    for name, p in result["pixel"].items():
        lines.append(f"| {name} | " + " | ".join(_f(p.get(k)) for k in pkeys) + " |")
    events = result["schedule"]["events"]
    if events and result["pixel"]:
        lines += ["", "| event | α-net | AUROC corrupted | AUROC label changed | mean α corrupted | "
                  "agreement none / oracle / α | gap closed |", "|---|---|---|---|---|---|---|"]  # fmt: skip
        v = result["variants"]
        for e, ev in enumerate(events):
            for name, p in result["pixel"].items():
                b = p.get("by_event", {}).get(ev, {})
                a = [
                    v[n].get("agreement_by_event", {}).get(e)
                    for n in ("none", "oracle", f"alpha:{name}")
                ]
                g = v[f"alpha:{name}"].get("gap_closed_by_event", {}).get(e)
                lines.append(f"| {ev} | {name} | {_f(b.get('auroc_corrupted'))} | {_f(b.get('auroc_label_changed'))} | "
                             f"{_f(b.get('mean_alpha_corrupted_pixels'))} | {' / '.join(_f(x) for x in a)} | {_f(g)} |")  # fmt: skip
    frames = result.get("map_trust_frames", {})
    if frames:
        lines += ["", "| map trust, per frame | AUROC excess disagreement → corrupted frame | mean frame factor: "
                  "corrupted frames / clean frames / clean run | clean-run frames discounted |", "|---|---|---|---|"]  # fmt: skip
        for name, f in frames.items():
            s = f["summary"]
            lines.append(f"| {name} | {_f(s['auroc_excess_disagreement_corrupted_frame'])} | "
                         f"{_f(s['mean_frame_factor_corrupted_frames'])} / {_f(s['mean_frame_factor_clean_frames'])} / "
                         f"{_f(s['mean_frame_factor_clean_run'])} | {_f(s['clean_run_frames_discounted'])} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def _plots(out: Path, result: dict, strips: list, class_names) -> None:
    from evmap.mapping.voxel_map import class_palette

    from .plots import _plt

    plt = _plt()
    events = result["schedule"]["events"]
    names = [n for n in result["variants"] if not n.startswith("clean+") and n != "reference"]
    if events:
        fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(events)), 4))
        width = 0.8 / max(len(names), 1)
        for j, n in enumerate(names):
            by = result["variants"][n].get("agreement_by_event", {})
            ax.bar(
                np.arange(len(events)) + j * width,
                [by.get(e, np.nan) for e in range(len(events))],
                width,
                label=n,
            )
        ax.set_xticks(np.arange(len(events)) + 0.4 - width / 2, events, rotation=20)
        ax.set_ylabel("agreement with the clean map (corrupted voxels)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "by_kind.png", dpi=100)
        plt.close(fig)
    if strips:
        palette = class_palette(len(class_names)) / 255.0
        fig, axes = plt.subplots(len(strips), 4, figsize=(12, 2.6 * len(strips)), squeeze=False)
        for row, (changed, i, s) in zip(axes, strips):
            row[0].imshow(s["rgb"])
            row[0].set_title(f"frame {i} {s['event']}", fontsize=8)
            im = row[1].imshow(s["alpha"], vmin=0, vmax=1, cmap="viridis")
            row[1].set_title(f"alpha (mean {float(np.mean(s['alpha'])):.2f})", fontsize=8)
            fig.colorbar(im, ax=row[1], fraction=0.04)
            row[2].imshow(palette[s["clean"]])
            row[2].set_title("labels, clean frame", fontsize=8)
            row[3].imshow(palette[s["corrupted"]])
            row[3].set_title(f"labels, corrupted ({100 * changed:.0f}% changed)", fontsize=8)
            for a in row:
                a.axis("off")
        fig.tight_layout()
        fig.savefig(out / "worst_frames.png", dpi=80)
        plt.close(fig)
