"""Distributed ``map-build`` on Ray: chunks of frames perceived and fused by worker actors, sub-maps
merged exactly by a tree reduction.

The additive Dempster state of :class:`~evmap.mapping.voxel_map.VoxelMap` makes a map the sum of
the maps of any partition of its observations, so a build splits into chunks (consecutive frames
of one sequence), each fused into its own sub-map by a :class:`ChunkWorker` actor (the networks
loaded once per worker, torch threads set per worker), and the sub-maps are summed pairwise in
``⌈log₂ C⌉`` rounds of Ray tasks. The result equals the one-process map up to the order of float
additions (probabilities agree to ~1e-6); ground-truth counts and run counters merge the same way.

- Order-dependent rules (``fusion: recursive``) are refused.
- A temporal α filter (EMA, GRU) restarts at each chunk: the ``warmup`` frames before the chunk are
  perceived to build the filter's state but not fused, so the α of a chunk's first frames equals
  the one-process α only as far as the filter forgets its older history within ``warmup`` frames.
- Map-aware trust (``--alpha-map``) and the eyes' scale choice (``--alpha-scales eyes``) judge
  each frame against what its own chunk saw before it: they too start afresh at each chunk.
- Every finished chunk is written atomically to ``OUT/chunks/chunk-NNNNN.npz`` (with the
  fingerprint of the settings it was made with); ``resume=True`` reuses the chunks that match, so a
  driver that died loses only the chunks in flight. On a multi-node cluster OUT must be a shared
  filesystem for that.
- A worker process that dies mid-chunk is restarted by Ray and the chunk retried from its start
  (``max_restarts`` / ``max_task_retries``); a chunk's result does not depend on the attempt.
  A shard process that dies is restarted too and rebuilds its tiles from the chunk files.
- Progress comes from a small :class:`ProgressBoard` actor that the workers report to; rerun
  logging stays in the driver (a snapshot of the merged map as chunks finish), never in workers.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import resource
import shutil
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import BuildConfig, to_dict
from .pipeline import MapBuildPipeline, PipelineError, RunStats
from .stages.clock import restore_stats
from .stages.fuse import map_arrays, part

KILL_ONCE_ENV = "EVMAP_TEST_KILL_ONCE"
"""Fault-injection hook for the tests: a marker path; the worker of chunk 0 kills its own process
(SIGKILL) after its first fused frame when the marker does not exist yet (and creates it)."""
KILL_SHARD_ONCE_ENV = "EVMAP_TEST_KILL_SHARD_ONCE"
"""The same for the shards: shard 0 kills its process once it has applied two chunks."""


@dataclass(frozen=True)
class Chunk:
    """Positions ``[start, stop)`` of sequence ``sequence``'s frame list, fused by one task; the
    ``warmup`` positions before ``start`` are perceived (temporal α state) but not fused."""

    id: int
    sequence: int
    start: int
    stop: int
    warmup: int = 0

    @property
    def frames(self) -> int:
        return self.stop - self.start


@dataclass
class DistributedOptions:
    """How a distributed build runs (``map-build --workers …``)."""

    workers: int = 2
    ray_address: str | None = None
    """``None`` starts (or reuses) a local Ray cluster; else ``ray.init(address=…)``."""
    chunk_frames: int | None = None
    """Frames per chunk (default ``⌈frames / (4 · workers)⌉``)."""
    warmup_frames: int = 5
    """Temporal α only: frames perceived before each chunk to build the filter's state."""
    resume: bool = False
    skip_bad_frames: bool = False
    threads_per_worker: int | None = None
    """torch threads of each worker (default: the machine's cores shared out)."""
    shards: int = 0
    """> 0: the map is held by this many shard actors, each owning spatial tiles, and written as
    a tiled map (``OUT/tiles``) — for maps larger than one node."""
    tile_size_m: float = 5.0
    """Edge of a tile in metres (rounded to whole voxels)."""
    max_voxels_per_shard: int = 5_000_000
    """A shard holding more voxels spills its largest tiles to disk (merged into the tile files)."""


def plan_chunks(lengths: list[int], chunk_frames: int, warmup: int = 0) -> list[Chunk]:
    """Chunks of ``chunk_frames`` consecutive positions over sequences of ``lengths`` frames, in
    order; each chunk's warm-up is cut to the frames its sequence has before it."""
    if chunk_frames < 1:
        raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}")
    out: list[Chunk] = []
    for s, n in enumerate(lengths):
        for start in range(0, n, chunk_frames):
            out.append(Chunk(len(out), s, start, min(start + chunk_frames, n), min(warmup, start)))
    return out


# Sub-map results: plain arrays (``map/…``, ``gt/…``, ``stats``, ``chunks``), as in checkpoints ------


def result_arrays(
    voxel_map, gt, stats: RunStats, chunk_ids: list[int], meta: dict | None = None
) -> dict:
    """A chunk's (or a merge's) result as the plain arrays a ``.npz`` and Ray both carry."""
    arrays = map_arrays(voxel_map, gt)
    arrays["stats"] = np.array(json.dumps(dataclasses.asdict(stats)))
    arrays["chunks"] = np.array(sorted(chunk_ids), np.int64)
    arrays["meta"] = np.array(json.dumps(meta or {}))
    return arrays


def _stats_from(text: str) -> RunStats:
    return restore_stats(RunStats(), json.loads(text))


def merge_stats(a: RunStats, b: RunStats) -> RunStats:
    """Counters summed, stage times summed, warnings of both (each once, in order)."""
    out = RunStats()
    for f in dataclasses.fields(RunStats):
        if f.name in ("stage_ns", "stage_cpu_ns"):
            da, db = getattr(a, f.name), getattr(b, f.name)
            setattr(out, f.name, {k: da.get(k, 0) + db.get(k, 0) for k in da | db})
        elif f.name == "warnings":
            out.warnings = list(dict.fromkeys([*a.warnings, *b.warnings]))
        else:
            setattr(out, f.name, getattr(a, f.name) + getattr(b, f.name))
    return out


#: A chunk result's ``[TSDF integration seconds, frames integrated]`` (``--mesh``).
MESH_TIME = "mesh_time"


def merge_results(a: dict, b: dict) -> dict:
    """The result of fusing both results' observations: maps and ground-truth counts merged
    exactly (:meth:`VoxelMap.merge`), TSDFs by weighted sums (``--mesh``), stats summed."""
    from evmap.mapping.voxel_map import VoxelMap

    ma = VoxelMap.from_arrays(part(a, "map/"), "sub-map")
    ma.merge(VoxelMap.from_arrays(part(b, "map/"), "sub-map"))
    out = map_arrays(ma)
    ga, gb = part(a, "gt/"), part(b, "gt/")
    if ga or gb:
        counts = VoxelMap.from_arrays(ga or gb, "ground truth")
        if ga and gb:
            counts.merge(VoxelMap.from_arrays(gb, "ground truth"))
        out.update({f"gt/{k}": v for k, v in counts.to_arrays().items()})
    ta, tb = part(a, "tsdf/"), part(b, "tsdf/")
    if ta or tb:  # --mesh: the chunks' TSDFs, by weighted sums
        from evmap.mapping.tsdf import merge_arrays

        out.update({f"tsdf/{k}": v for k, v in (merge_arrays([ta, tb]) if ta and tb else ta or tb).items()})
    if MESH_TIME in a or MESH_TIME in b:  # the chunks' TSDF seconds and frames, summed
        out[MESH_TIME] = sum(x[MESH_TIME] for x in (a, b) if MESH_TIME in x)
    stats = merge_stats(_stats_from(str(a["stats"])), _stats_from(str(b["stats"])))
    out["stats"] = np.array(json.dumps(dataclasses.asdict(stats)))
    out["chunks"] = np.union1d(a["chunks"], b["chunks"]).astype(np.int64)
    out["meta"] = a["meta"]
    return out


def fingerprint(cfg: BuildConfig, sequences: list[str], chunk: Chunk) -> str:
    """What a chunk's result depends on: the settings (not outputs, logging or worker count),
    the sequences and the chunk's frames."""
    d = to_dict(cfg)
    d.pop("rerun", None)
    d.pop("output", None)
    d.pop("distributed", None)  # how the work is spread, not what it computes
    d["data"].pop("sequence", None)
    d["data"].pop("poses", None)  # a KISS-ICP pose file is a function of the rest
    text = json.dumps([d, sequences, dataclasses.asdict(chunk)], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# Ray actors --------------------------------------------------------------------------------------


class ProgressBoard:
    """Latest report of every worker: ``{worker: {chunk, done, frames, fps, voxels, pid}}``."""

    def __init__(self) -> None:
        self.reports: dict[int, dict] = {}

    def report(self, worker: int, report: dict) -> None:
        self.reports[worker] = report

    def snapshot(self) -> dict[int, dict]:
        return dict(self.reports)


class ChunkWorker:
    """Perceives and fuses chunks: one pipeline per sequence, the networks loaded once."""

    def __init__(self, worker: int, cfgs: list[BuildConfig], skip_bad_frames: bool, threads: int,
                 board: str, chunk_dir: str, shards: list[str] | None = None,
                 tile_voxels: int = 0) -> None:  # fmt: skip
        import ray
        import torch

        torch.set_num_threads(max(1, threads))
        self.worker, self.cfgs, self.skip_bad_frames = worker, cfgs, skip_bad_frames
        # actors by name, not as handle arguments: a restarted worker finds them again
        self.board, self.chunk_dir = ray.get_actor(board), Path(chunk_dir)
        self.shards = [ray.get_actor(n) for n in shards or []]
        self.tile_voxels = tile_voxels
        self.cache: dict = {}
        self.pipes: dict[int, MapBuildPipeline] = {}

    def pid(self) -> int:
        return os.getpid()

    def _pipe(self, s: int) -> MapBuildPipeline:
        if s not in self.pipes:
            pipe = MapBuildPipeline(
                self.cfgs[s], skip_bad_frames=self.skip_bad_frames, perception_cache=self.cache
            )
            pipe._open()
            self.pipes[s] = pipe
        return self.pipes[s]

    def run(self, chunk: Chunk, fingerprint_: str) -> dict:
        """Fuse ``chunk`` into a fresh sub-map, write it to the chunk folder and return it."""
        import torch
        from evmap.mapping.map_files import save_npz

        pipe = self._pipe(chunk.sequence)
        pipe.map, pipe.gt, pipe.stats = pipe.fusion.new_map(), pipe.fusion.new_ground_truth(), RunStats()
        pipe.frame_trust.filter = pipe.frame_trust.new_filter()  # each chunk starts the filter afresh
        pipe.mesh.reset()  # and a fresh TSDF (--mesh)
        kill = os.environ.get(KILL_ONCE_ENV)
        t0 = time.perf_counter()
        with torch.inference_mode():
            for pos in range(chunk.start - chunk.warmup, chunk.start):
                pipe._process(pipe.source.indices[pos], fuse=False)
            for pos in range(chunk.start, chunk.stop):
                pipe._process(pipe.source.indices[pos])
                done = pos - chunk.start + 1
                if kill and chunk.id == 0 and not Path(kill).exists():
                    Path(kill).write_text(str(os.getpid()))
                    os.kill(os.getpid(), signal.SIGKILL)
                rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
                self.board.report.remote(self.worker, {
                    "chunk": chunk.id, "done": done, "frames": chunk.frames, "pid": os.getpid(),
                    "fps": done / max(time.perf_counter() - t0, 1e-9), "voxels": len(pipe.map),
                    "peak_rss_mb": rss_mb})  # fmt: skip
        meta = {"fingerprint": fingerprint_, "chunk": dataclasses.asdict(chunk),
                "checkpoint": str(pipe.checkpoint_path), "alpha_source": pipe.alpha_source}  # fmt: skip
        arrays = result_arrays(pipe.map, pipe.gt, pipe.stats, [chunk.id], meta)
        arrays.update(pipe.mesh.arrays())
        if pipe.mesh.active:
            arrays[MESH_TIME] = np.array([pipe.mesh.integrate_s, pipe.mesh.integrated], np.float64)
        save_npz(self.chunk_dir / f"chunk-{chunk.id:05d}.npz", arrays)
        if self.shards:  # the map goes to the shards; the driver gets the counters only
            route(arrays, chunk.id, self.shards, self.tile_voxels)
            return _without_map(arrays)
        return arrays


def _merge_task(a: dict, b: dict) -> dict:
    return merge_results(a, b)


def shard_of(tile: tuple[int, int, int], shards: int) -> int:
    """The shard that owns ``tile`` (a fixed spatial hash, the same in every process)."""
    tx, ty, tz = tile
    return ((tx * 73856093) ^ (ty * 19349663) ^ (tz * 83492791)) % shards


class ShardActor:
    """Owns the tiles :func:`shard_of` assigns it: merges the pieces workers send, keeps at most
    ``max_voxels`` voxels in memory (the largest tiles spill to their files on disk, merged with
    what is there), and at the end writes every tile to ``folder``. A chunk's pieces are applied
    once: a retried chunk sends them again and they are ignored.

    With ``chunk_dir``, a shard starts from the finished chunks already there: it deletes its own
    tile files and applies its pieces of every chunk file. A shard process that dies and is
    restarted by Ray (``max_restarts``) so rebuilds exactly the state it lost — every chunk is
    written to its file before its pieces are sent — and the calls in flight are retried on it
    (``max_task_retries``), their chunks then already applied. The first start uses the same path
    for the chunks a ``--resume`` reuses."""

    def __init__(self, shard: int, folder: str, max_voxels: int, shards: int = 1,
                 tile_voxels: int = 0, chunk_dir: str | None = None) -> None:  # fmt: skip
        self.shard, self.folder, self.max_voxels = shard, Path(folder), int(max_voxels)
        self.n_shards, self.tile_voxels = int(shards), int(tile_voxels)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.tiles: dict = {}
        self.on_disk: set = set()
        self.applied: set[int] = set()
        self.in_memory = 0  # voxels of the tiles in self.tiles
        self.peak_voxels = 0
        self.spills = 0
        self.replayed = 0
        if chunk_dir is not None:
            self._rebuild(Path(chunk_dir))

    def ready(self) -> int:
        """The chunks taken from their files at the start (the call returns once they are)."""
        return self.replayed

    def _mine(self, tile: tuple[int, int, int]) -> bool:
        return shard_of(tile, self.n_shards) == self.shard

    def _rebuild(self, chunk_dir: Path) -> None:
        """Delete this shard's tile files, then apply its pieces of every readable chunk file."""
        from evmap.mapping.map_files import MapFileError, load_npz
        from evmap.mapping.tiles import split_by_tile

        for path in self.folder.glob("tile_*.npz"):
            try:
                tile = tuple(int(v) for v in path.stem.split("_")[1:4])
            except ValueError:
                continue
            if len(tile) == 3 and self._mine(tile):
                path.unlink()
        for path in sorted(chunk_dir.glob("chunk-*.npz")):
            try:
                arrays = load_npz(path)
                chunk_id = int(json.loads(str(arrays["meta"]))["chunk"]["id"])
            except (MapFileError, KeyError, OSError, ValueError):
                continue  # a chunk that is not finished: its worker sends it when it is
            pieces = split_by_tile(part(arrays, "map/"), self.tile_voxels)
            self.add(chunk_id, {t: p for t, p in pieces.items() if self._mine(t)})
            self.replayed += 1

    def add(self, chunk_id: int, pieces: dict) -> int:
        """Merge one chunk's pieces ``{tile: map arrays}``; returns the voxels now in memory."""
        from evmap.mapping.voxel_map import VoxelMap

        if chunk_id in self.applied:
            return self.in_memory
        for tile, arrays in pieces.items():
            vm = VoxelMap.from_arrays(arrays, f"tile {tile}")
            if tile in self.tiles:
                before = len(self.tiles[tile])
                self.tiles[tile].merge(vm)
                self.in_memory += len(self.tiles[tile]) - before
            else:
                self.tiles[tile] = vm
                self.in_memory += len(vm)
        self.applied.add(chunk_id)
        self.peak_voxels = max(self.peak_voxels, self.in_memory)
        kill = os.environ.get(KILL_SHARD_ONCE_ENV)
        if kill and self.shard == 0 and len(self.applied) >= 2 and not Path(kill).exists():
            Path(kill).write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        if self.in_memory > self.max_voxels:  # spill the largest tiles until half the bound is free
            for tile in sorted(self.tiles, key=lambda t: -len(self.tiles[t])):
                self._spill(tile)
                if self.in_memory <= self.max_voxels // 2:
                    break
        return self.in_memory

    def _spill(self, tile) -> None:
        from evmap.mapping.tiles import merge_into_file, tile_name

        vm = self.tiles.pop(tile)
        self.in_memory -= len(vm)
        merge_into_file(self.folder / tile_name(tile), vm)
        self.on_disk.add(tile)
        self.spills += 1

    def finish(self) -> dict:
        """Write every tile; returns the index entries and the sums the run's metrics need."""
        from evmap.mapping.evaluation import summary_sums
        from evmap.mapping.tiles import tile_entry, tile_name
        from evmap.mapping.voxel_map import VoxelMap

        for tile in list(self.tiles):
            self._spill(tile)
        entries, sums = [], {"bytes": 0}
        for tile in sorted(self.on_disk):
            vm = VoxelMap.load(self.folder / tile_name(tile))
            entries.append(tile_entry(tile, vm))
            for k, v in summary_sums(vm.decode()).items():
                sums[k] = sums.get(k, 0) + v
            sums["bytes"] += vm.nbytes
        return {
            "entries": entries,
            "sums": sums,
            "peak_voxels": self.peak_voxels,
            "spills": self.spills,
            "replayed": self.replayed,
        }


def route(arrays: dict, chunk_id: int, shards: list, tile_voxels: int) -> None:
    """Send a chunk result's map to the shards that own its tiles (blocks until applied)."""
    import ray
    from evmap.mapping.tiles import split_by_tile

    pieces: dict[int, dict] = {}
    for tile, piece in split_by_tile(part(arrays, "map/"), tile_voxels).items():
        pieces.setdefault(shard_of(tile, len(shards)), {})[tile] = piece
    ray.get([shards[s].add.remote(chunk_id, p) for s, p in pieces.items()])


def _without_map(arrays: dict) -> dict:
    return {k: v for k, v in arrays.items() if not k.startswith(("map/", "gt/"))}


# The driver ---------------------------------------------------------------------------------------


def init_ray(opts: DistributedOptions) -> None:
    """Join ``opts.ray_address``, or start a local cluster of ``max(workers, cores)`` CPUs, unless
    Ray already runs in this process."""
    import ray

    if ray.is_initialized():
        return
    kwargs = {"include_dashboard": False, "logging_level": logging.ERROR, "log_to_driver": False}
    if opts.ray_address:
        ray.init(address=opts.ray_address, **kwargs)
    else:
        ray.init(num_cpus=max(opts.workers, os.cpu_count() or 1), **kwargs)


def _load_chunk(path: Path, expected: str) -> dict | None:
    """A finished chunk's arrays when the file is intact and made with the same settings."""
    from evmap.mapping.map_files import MapFileError, load_npz

    try:
        arrays = load_npz(path)
        meta = json.loads(str(arrays["meta"]))
    except (MapFileError, KeyError, OSError, ValueError):
        return None
    return arrays if meta.get("fingerprint") == expected else None


def pairwise(items: list, combine: Callable):
    """A tree reduction: ``combine`` neighbours pairwise in rounds (``⌈log₂ n⌉`` of them), an odd
    last item going up as it is; returns the one item left."""
    while len(items) > 1:
        nxt = [combine(items[i], items[i + 1]) for i in range(0, len(items) - 1, 2)]
        if len(items) % 2:
            nxt.append(items[-1])
        items = nxt
    return items[0]


def tree_merge(refs: list):
    """Merge results (Ray refs) by :func:`pairwise` rounds of Ray tasks; returns one ref."""
    import ray

    return pairwise(refs, ray.remote(num_cpus=1)(_merge_task).remote)


def build_distributed(
    cfg: BuildConfig,
    sequences: list[str],
    opts: DistributedOptions,
    progress: Callable[..., None] | None = None,
) -> dict:
    """Build one map of ``sequences`` with ``opts.workers`` Ray actors; writes what ``map-build``
    writes (``map.npz`` or the tiled ``tiles/``, ``map.ply``, ``metrics.json``, ``config.yaml``)
    and returns the metrics.

    ``progress(done, total, frames_per_s, map_mb, detail)`` receives the frames fused so far and a
    line per worker. Raises :class:`PipelineError` (one line) when a chunk fails; the chunks
    finished before it are merged and exported first.
    """
    return DistributedBuild(cfg, sequences, opts, progress).run()


class DistributedBuild:
    """One distributed run; ``run()`` reads as its table of contents."""

    def __init__(self, cfg: BuildConfig, sequences: list[str], opts: DistributedOptions,
                 progress: Callable[..., None] | None = None) -> None:  # fmt: skip
        self.cfg, self.sequences, self.opts, self.progress = cfg, list(sequences), opts, progress
        self.out = Path(cfg.output.out_dir)
        self.done: dict[
            int, object
        ] = {}  # chunk id -> result (a Ray ref, or arrays read from disk)
        self.reused = 0
        self.error: str | None = None
        self.interrupted = False
        self.workers: list = []
        self.shards: list = []
        self.shard_names: list[str] = []
        self.tile_voxels = 0
        self.reports: dict = {}
        self.worker_start_s = 0.0
        self.frames_done = 0

    def run(self) -> dict:
        self._check()
        t0 = time.perf_counter()
        self._open()
        self._plan()
        self._reuse_finished_chunks()
        self._start_actors()
        try:
            self._fuse_chunks(t0)
        except KeyboardInterrupt:
            self.interrupted = True
        finally:
            self._stop_actors()
        extra = self._collect()
        return self._write(time.perf_counter() - t0, extra)

    # Steps ----------------------------------------------------------------------------------------

    def _check(self) -> None:
        o, m = self.opts, self.cfg.mapping
        if o.workers < 1:
            raise PipelineError(f"--workers must be >= 1, got {o.workers}")
        if m.fusion == "recursive":
            raise PipelineError(
                "fusion recursive depends on the order of the frames: it cannot be split over workers"
            )
        if m.max_voxels:
            raise PipelineError(
                "--max-voxels bounds a one-process map; a distributed build does not take it"
            )
        if o.shards and (o.shards < 1 or o.max_voxels_per_shard < 1 or not o.tile_size_m > 0):
            raise PipelineError("--shards, --max-voxels-per-shard and --tile-size must be positive")

    def _open(self) -> None:
        """The driver opens every sequence (frame lists; KISS-ICP poses once, written for the
        workers) with one copy of the networks; the first pipeline writes the outputs."""
        self.out.mkdir(parents=True, exist_ok=True)
        cache: dict = {}
        self.shells, self.worker_cfgs = [], []
        quiet = dataclasses.replace(self.cfg.rerun, rrd=None, spawn=False)
        for s, seq in enumerate(self.sequences):
            c = dataclasses.replace(self.cfg, data=dataclasses.replace(self.cfg.data, sequence=seq))
            if s:
                c = dataclasses.replace(c, rerun=quiet)
            name = "poses.txt" if len(self.sequences) == 1 else f"poses-{s}.txt"
            pipe = MapBuildPipeline(c, perception_cache=cache, poses_name=name)
            pipe._open()
            self.shells.append(pipe)
            poses = str(pipe.source.poses_file) if pipe.source.poses_file else c.data.poses
            self.worker_cfgs.append(
                dataclasses.replace(c, data=dataclasses.replace(c.data, poses=poses), rerun=quiet)
            )
        self.main = self.shells[0]
        self.main.sinks.write_config()

    def _plan(self) -> None:
        lengths = [len(p.source.indices) for p in self.shells]
        self.total = sum(lengths)
        if self.total == 0:
            raise PipelineError(f"{', '.join(self.sequences)}: no frames to map")
        self.size = self.opts.chunk_frames or max(
            1, math.ceil(self.total / (4 * self.opts.workers))
        )
        self.warmup = self.opts.warmup_frames if self.cfg.perception.alpha_temporal != "none" else 0
        self.chunks = plan_chunks(lengths, self.size, self.warmup)
        self.prints = [fingerprint(self.cfg, self.sequences, ch) for ch in self.chunks]
        self.chunk_dir = self.out / "chunks"
        self.chunk_dir.mkdir(exist_ok=True)

    def _reuse_finished_chunks(self) -> None:
        """``--resume``: chunk files made with the same settings are reused; others are removed."""
        for ch, fp in zip(self.chunks, self.prints):
            path = self.chunk_dir / f"chunk-{ch.id:05d}.npz"
            arrays = _load_chunk(path, fp) if self.opts.resume and path.is_file() else None
            if arrays is not None:
                self.done[ch.id] = arrays
                self.reused += 1
            else:
                path.unlink(missing_ok=True)
        for stale in self.chunk_dir.glob("chunk-*.npz"):  # chunks of an earlier, longer plan
            if int(stale.stem.split("-")[1]) >= len(self.chunks):
                stale.unlink()

    def _start_actors(self) -> None:
        import ray

        o = self.opts
        init_ray(o)
        self.threads = o.threads_per_worker or max(1, (os.cpu_count() or 1) // o.workers)
        self.board_name = f"evmap-progress-{os.getpid()}-{time.time_ns()}"
        self.board = ray.remote(num_cpus=0)(ProgressBoard).options(name=self.board_name).remote()
        if o.shards:
            self._start_shards()
        self.todo = [ch for ch in self.chunks if ch.id not in self.done]
        env = {k: os.environ[k] for k in (KILL_ONCE_ENV, "EVMAP_CACHE_DIR") if k in os.environ}
        actor = ray.remote(num_cpus=1, max_restarts=2, max_task_retries=2)(ChunkWorker)
        n = min(o.workers, len(self.todo))
        self.workers = [actor.options(runtime_env={"env_vars": env} if env else None).remote(
            w, self.worker_cfgs, o.skip_bad_frames, self.threads, self.board_name, str(self.chunk_dir),
            self.shard_names, self.tile_voxels) for w in range(n)]  # fmt: skip
        t = time.perf_counter()
        try:  # constructors done: imports, networks, pipelines
            ray.get([wk.pid.remote() for wk in self.workers])
        except (ray.exceptions.RayActorError, ray.exceptions.RayTaskError) as exc:
            self._stop_actors()
            raise PipelineError(
                f"a worker could not start ({' '.join(str(exc).split())[:300]})"
            ) from None
        self.worker_start_s = time.perf_counter() - t

    def _start_shards(self) -> None:
        import ray

        o = self.opts
        self.tile_voxels = max(1, round(o.tile_size_m / self.cfg.mapping.voxel_size_m))
        self.tiles_dir = self.out / "tiles"
        if self.tiles_dir.is_dir():
            shutil.rmtree(
                self.tiles_dir
            )  # tiles are rebuilt from the chunks (finished ones reused)
        shard_actor = ray.remote(num_cpus=0, scheduling_strategy="SPREAD", max_restarts=2,
                                 max_task_retries=2)(ShardActor)  # fmt: skip
        env = {k: os.environ[k] for k in (KILL_SHARD_ONCE_ENV,) if k in os.environ}
        for i in range(o.shards):
            self.shard_names.append(f"evmap-shard-{os.getpid()}-{time.time_ns()}-{i}")
            self.shards.append(shard_actor.options(
                name=self.shard_names[-1], runtime_env={"env_vars": env} if env else None).remote(
                i, str(self.tiles_dir), o.max_voxels_per_shard, o.shards, self.tile_voxels,
                str(self.chunk_dir)))  # fmt: skip
        # the shards took the reused chunks from their files; the driver keeps their counters
        ray.get([s.ready.remote() for s in self.shards])
        for cid, arrays in list(self.done.items()):
            self.done[cid] = _without_map(arrays)

    def _fuse_chunks(self, t0: float) -> None:
        """Keep every worker busy with the next chunk; on a failure, finish the running ones."""
        import ray

        frames_done = sum(ch.frames for ch in self.chunks if ch.id in self.done)
        running: dict = {}  # ref -> (chunk, worker index)
        queue = list(self.todo)
        logging_on = self.main.cfg.rerun.rrd or self.main.cfg.rerun.spawn
        preview = (
            self.main.fusion.new_map() if logging_on and not self.shards else None
        )  # sharded: never on one node

        def submit(w: int) -> None:
            if queue and self.error is None:
                ch = queue.pop(0)
                running[self.workers[w].run.remote(ch, self.prints[ch.id])] = (ch, w)

        for w in range(len(self.workers)):
            submit(w)
        while running:
            ready, _ = ray.wait(list(running), num_returns=1, timeout=0.5)
            for ref in ready:
                ch, w = running.pop(ref)
                try:
                    arrays = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    cause = exc.cause if getattr(exc, "cause", None) is not None else exc
                    self.error = self.error or " ".join(str(cause).split())[:500]
                    continue
                except ray.exceptions.RayActorError as exc:
                    self.error = (
                        self.error
                        or f"chunk {ch.id}: worker {w} died and could not be restarted ({type(exc).__name__})"
                    )
                    continue
                self.done[ch.id] = ref
                frames_done += ch.frames
                if preview is not None:
                    from evmap.mapping.voxel_map import VoxelMap

                    preview.merge(VoxelMap.from_arrays(part(arrays, "map/"), "sub-map"))
                    self.main.logger.log_map(frames_done, preview)  # time axis: frames fused so far
                submit(w)
            if self.progress is not None:
                self._report(frames_done, {c.id for c, _ in running.values()}, t0)
        self.frames_done = frames_done

    def _report(self, frames_done: int, running: set[int], t0: float) -> None:
        import ray

        reports = ray.get(self.board.snapshot.remote())
        live = sum(r["done"] for r in reports.values() if r["chunk"] in running)
        rate = (frames_done + live) / max(time.perf_counter() - t0, 1e-9)
        detail = "; ".join(f"w{w} chunk {r['chunk']} {r['done']}/{r['frames']} {r['fps']:.1f} f/s "
                           f"{r['voxels']} vox" for w, r in sorted(reports.items()))  # fmt: skip
        self.progress(frames_done + live, self.total, rate, 0.0, detail)

    def _stop_actors(self) -> None:
        import ray

        if self.workers:
            self.reports = ray.get(self.board.snapshot.remote())
        for wk in self.workers:
            ray.kill(wk)
        self.workers = []
        ray.kill(self.board)

    def _collect(self) -> dict:
        """Merge the finished chunks (tree of Ray tasks, or the shards' tiles); the run's stats."""
        import ray
        from evmap.mapping.voxel_map import VoxelMap

        main = self.main
        self.finished = [self.done[ch.id] for ch in self.chunks if ch.id in self.done]
        extra = {}
        if self.shards:
            stats = RunStats()
            for r in self.finished:
                r = ray.get(r) if isinstance(r, ray.ObjectRef) else r
                stats = merge_stats(stats, _stats_from(str(r["stats"])))
            extra = _finish_shards(
                self.shards, self.tiles_dir, main, self.tile_voxels, stats.frames, self.opts
            )
        else:
            if self.finished:
                refs = [r if isinstance(r, ray.ObjectRef) else ray.put(r) for r in self.finished]
                merged = ray.get(tree_merge(refs))
            else:
                merged = result_arrays(main.fusion.new_map(), main.fusion.new_ground_truth(), RunStats(), [])
            main.map = VoxelMap.from_arrays(part(merged, "map/"), "merged map")
            if main.mesh.active and part(merged, "tsdf/"):
                main.mesh.adopt(part(merged, "tsdf/"), "merged TSDF")
                if MESH_TIME in merged:  # the workers' integration time, for metrics.json → mesh
                    main.mesh.integrate_s, main.mesh.integrated = float(merged[MESH_TIME][0]), int(merged[MESH_TIME][1])
            if main.gt is not None and part(merged, "gt/"):
                main.gt.counts = VoxelMap.from_arrays(part(merged, "gt/"), "merged ground truth")
            stats = _stats_from(str(merged["stats"]))
        for (
            pipe
        ) in self.shells:  # warnings of opening (KISS-ICP, intrinsics): the driver's pipelines
            stats.warnings = list(dict.fromkeys([*pipe.stats.warnings, *stats.warnings]))
        main.stats = stats
        return extra

    def _write(self, wall: float, extra: dict) -> dict:
        main, st = self.main, self.main.stats
        if not self.shards:
            main.logger.log_map(self.frames_done, main.map, final=True)
            if main.mesh.active and main.logger.wants_mesh:
                main.logger.log_mesh(self.frames_done, main.mesh.mesh(main.map), final=True)
            main._export()
        main.logger.close()
        busy = sum(st.stage_ns.values()) / 1e9
        rss = {str(w): r.get("peak_rss_mb") for w, r in sorted(self.reports.items())}
        main.extra_metrics = {
            "sequence": self.sequences[0]
            if len(self.sequences) == 1
            else ", ".join(self.sequences),
            "sequences": self.sequences,
            "frames_per_s": st.frames / wall if wall else 0.0,
            "worker_frames_per_s": st.frames / busy if busy else 0.0,
            "distributed": {
                "workers": len(self.reports) or min(self.opts.workers, len(self.todo)),
                "chunks": len(self.chunks),
                "chunk_frames": self.size,
                "chunks_fused": len(self.finished) - self.reused,
                "chunks_reused": self.reused,
                "chunks_missing": len(self.chunks) - len(self.finished),
                "warmup_frames": self.warmup,
                "threads_per_worker": self.threads,
                "worker_start_s": self.worker_start_s,
                "worker_peak_rss_mb": rss,
            },  # fmt: skip
            **extra,
        }
        metrics = main.sinks.write_metrics(main, wall, self.interrupted, self.error)
        n = len(self.finished)
        if self.interrupted:
            from .pipeline import Interrupted

            raise Interrupted(
                f"interrupted; map of the {n} finished chunks saved to {self.out} (--resume continues)"
            )
        if self.error is not None:
            raise PipelineError(f"{self.error} (map of the {n} chunks finished before it saved to "
                                f"{self.out}; --resume continues)")  # fmt: skip
        return metrics


def _finish_shards(shards: list, tiles_dir: Path, main: MapBuildPipeline, tile_voxels: int,
                   frames: int, opts: DistributedOptions) -> dict:  # fmt: skip
    """Write the shards' tiles, the index and a PLY streamed tile by tile; the metrics fields of a
    sharded run (the map itself never meets one node, so no map metrics)."""
    import ray
    from evmap.mapping.evaluation import summary_from_sums
    from evmap.mapping.tiles import write_index, write_tiled_ply

    done = ray.get([s.finish.remote() for s in shards])
    for s in shards:
        ray.kill(s)
    entries = [e for d in done for e in d["entries"]]
    keys = {k for d in done for k in d["sums"]}
    sums = {k: sum(d["sums"].get(k, 0) for d in done) for k in keys}
    main.map = main.fusion.new_map()  # empty: the figures below come from the tiles
    main.gt = None
    index = write_index(tiles_dir, main.map, tile_voxels, frames, entries)
    n = sum(e["voxels"] for e in entries)
    if n:
        write_tiled_ply(tiles_dir, main.out / "map.ply", main.cfg.output.ply_with_probs)
    return {
        "voxels": n,
        "map_bytes": sums.get("bytes", 0),
        **summary_from_sums(sums),
        "tiles": {
            "index": str(index),
            "count": len(entries),
            "tile_voxels": tile_voxels,
            "tile_size_m": tile_voxels * main.cfg.mapping.voxel_size_m,
            "shards": len(shards),
            "max_voxels_per_shard": opts.max_voxels_per_shard,
            "shard_peak_voxels": [d["peak_voxels"] for d in done],
            "shard_spills": [d["spills"] for d in done],
            "shard_chunks_from_files": [d["replayed"] for d in done],
        },  # fmt: skip
    }
