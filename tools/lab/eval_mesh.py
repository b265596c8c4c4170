"""``map-eval mesh RUN``: how well a ``map-build --mesh`` run's ``mesh.ply`` fits the depth it was
built from, and whether its vertices say what the voxel map says.

- **On the depth**: each vertex's distance to the nearest back-projected depth point of the run's
  frames (median, 95th percentile), in TSDF voxels.
- **Covers the depth**: the share of depth points with a vertex within one TSDF voxel.
- **Labels**: the share of vertices whose label is the label of the nearest ``map.ply`` voxel
  centre (a k-d tree over the voxel centres, independent of the mesh's own vertex rule), and the
  share that lie in a map voxel at all.
- **Recording**: whether the run's ``.rrd`` holds ``world/mesh/class`` as a ``Mesh3D``.

Depth points: every frame of the run (its ``config.yaml``: sequence, stride, max frames, depth
range), at most ``points_per_frame`` pixels of each, drawn with a fixed seed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: The issue's targets (#48), in TSDF voxels and shares.
TARGETS = {"median_vertex_to_depth_voxels": 0.5, "q95_vertex_to_depth_voxels": 2.0, "coverage": 0.80,
           "triangles": 20_000, "label_agreement": 0.90}  # fmt: skip


def depth_points(cfg, points_per_frame: int = 40_000, seed: int = 0) -> tuple[np.ndarray, int]:
    """The run's depth points in the world ``(N, 3)`` and the frames read."""
    from evmap.datasets import open_sequence
    from evmap.mapping.backproject import backproject_depth

    d, m = cfg.data, cfg.mapping
    seq = open_sequence(d.sequence, d.format)
    indices = list(range(0, len(seq), d.stride))[: d.max_frames]
    rng = np.random.default_rng(seed)
    parts = []
    for i in indices:
        f = seq[i]
        if f.depth_m is None or f.world_from_sensor is None:
            continue
        bp = backproject_depth(f.depth_m, f.K, f.world_from_sensor, None, 1, m.min_depth_m, m.max_depth_m)
        p = bp.points_world
        if len(p) > points_per_frame:
            p = p[rng.choice(len(p), points_per_frame, replace=False)]
        parts.append(np.asarray(p, np.float64))
    if not parts:
        raise ValueError(f"{d.sequence}: no frame with depth and a pose")
    return np.concatenate(parts), len(indices)


def recording_holds_mesh(rrd: Path) -> bool:
    from rerun.chunk import RrdReader

    for chunk in RrdReader(str(rrd)).stream():
        if chunk.entity_path == "/world/mesh/class" and "Mesh3D:triangle_indices" in chunk.to_record_batch().schema.names:
            return True
    return False


def run(run_dir: Path, rrd: Path | None = None, points_per_frame: int = 40_000) -> dict:
    """The figures of the module docstring for the run in ``run_dir``."""
    import open3d as o3d
    from evmap.mapping.voxel_map import VoxelMap
    from scipy.spatial import cKDTree

    from ..config import load_config

    run_dir = Path(run_dir)
    for name in ("config.yaml", "mesh.ply", "map.npz"):
        if not (run_dir / name).is_file():
            raise ValueError(f"{run_dir / name}: not found (a run of map-build --mesh?)")
    cfg = load_config(run_dir / "config.yaml")
    voxel = cfg.mesh.mesh_voxel_size_m
    mesh = o3d.io.read_triangle_mesh(str(run_dir / "mesh.ply"))
    vertices = np.asarray(mesh.vertices, np.float64)
    labels = o3d.t.io.read_point_cloud(str(run_dir / "mesh.ply")).point["label"].numpy().reshape(-1)
    points, frames = depth_points(cfg, points_per_frame)
    to_depth, _ = cKDTree(points).query(vertices, workers=-1)
    to_vertex, _ = cKDTree(vertices).query(points, distance_upper_bound=voxel, workers=-1)
    vm = VoxelMap.load(run_dir / "map.npz")
    view = vm.decode()
    _, nearest = cKDTree(view.centers).query(vertices, workers=-1)
    inside, _ = vm.query(vertices)
    out = {
        "run": str(run_dir), "frames": frames, "depth_points": len(points), "vertices": len(vertices),
        "triangles": len(mesh.triangles), "tsdf_voxel_size_m": voxel,
        "median_vertex_to_depth_voxels": float(np.median(to_depth) / voxel),
        "q95_vertex_to_depth_voxels": float(np.quantile(to_depth, 0.95) / voxel),
        "coverage": float(np.isfinite(to_vertex).mean()),
        "label_agreement": float((labels == view.labels[nearest]).mean()),
        "vertices_in_a_map_voxel": float(inside.mean()),
        "recording_holds_mesh": None if rrd is None else recording_holds_mesh(Path(rrd)),
    }  # fmt: skip
    out["targets_met"] = {
        "median_vertex_to_depth_voxels": out["median_vertex_to_depth_voxels"] <= TARGETS["median_vertex_to_depth_voxels"],
        "q95_vertex_to_depth_voxels": out["q95_vertex_to_depth_voxels"] <= TARGETS["q95_vertex_to_depth_voxels"],
        "coverage": out["coverage"] >= TARGETS["coverage"],
        "triangles": out["triangles"] >= TARGETS["triangles"],
        "label_agreement": out["label_agreement"] >= TARGETS["label_agreement"],
    }  # fmt: skip
    return out


def summary(r: dict) -> str:
    """The figures on a few lines."""
    met = lambda k: "met" if r["targets_met"][k] else "NOT met"  # noqa: E731
    rec = "" if r["recording_holds_mesh"] is None else f"; the recording holds the mesh: {r['recording_holds_mesh']}"
    return "\n".join([
        f"map-eval mesh: {r['run']}: {r['frames']} frames, {r['vertices']} vertices, {r['triangles']} triangles "
        f"({met('triangles')}: >= {TARGETS['triangles']}){rec}",
        f"  vertex to depth: median {r['median_vertex_to_depth_voxels']:.2f} voxels ({met('median_vertex_to_depth_voxels')}: "
        f"<= 0.5), 95 % within {r['q95_vertex_to_depth_voxels']:.2f} voxels ({met('q95_vertex_to_depth_voxels')}: <= 2)",
        f"  depth covered within one voxel: {r['coverage']:.1%} ({met('coverage')}: >= 80 %) of {r['depth_points']} depth points",
        f"  vertex label = nearest map voxel's: {r['label_agreement']:.1%} ({met('label_agreement')}: >= 90 %); "
        f"vertices inside a map voxel: {r['vertices_in_a_map_voxel']:.1%}",
    ])  # fmt: skip


def pictures(run_dir: Path, out_dir: Path, azim: float = -60.0, elev: float = 35.0) -> list[Path]:
    """``mesh_class.png``, ``mesh_confidence.png``, ``mesh_ignorance.png`` and
    ``mesh_conflict.png`` of the run's mesh (each value picture with its colour bar)
    (:func:`~evmap.tools.lab.plots.mesh_picture`), the world's up taken from the floor's vertex
    normals (the mean of those facing the cameras' up side), else from the cameras."""
    import open3d as o3d
    from evmap.mapping.voxel_map import VoxelMap, palette_for

    from ..rerun_logger import RANGES, viridis
    from .plots import mesh_picture

    run_dir, out_dir = Path(run_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mesh = o3d.io.read_triangle_mesh(str(run_dir / "mesh.ply"))
    mesh.compute_vertex_normals()
    props = o3d.t.io.read_point_cloud(str(run_dir / "mesh.ply")).point
    names = VoxelMap.load(run_dir / "map.npz").class_names
    labels = props["label"].numpy().reshape(-1)
    up = _up(run_dir, np.asarray(mesh.vertex_normals), labels, names)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    pal = np.vstack([palette_for(names), [[128, 128, 128]]])
    layers = {"class": (pal[np.where(labels >= 0, labels, len(names))], None)}
    for name in ("confidence", "ignorance", "conflict"):
        if name in props:  # meshes written before confidence was exported lack it
            layers[name] = (viridis(props[name].numpy().reshape(-1), *RANGES[name]), (name, *RANGES[name]))
    written = []
    for name, (colors, scale) in layers.items():
        path = out_dir / f"mesh_{name}.png"
        mesh_picture(path, v, f, colors, up, elev=elev, azim=azim, scale=scale)
        written.append(path)
    return written


def _up(run_dir: Path, normals: np.ndarray, labels: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    from evmap.datasets import open_sequence
    from evmap.perception.geometry_source import camera_up

    from ..config import load_config

    cfg = load_config(run_dir / "config.yaml")
    seq = open_sequence(cfg.data.sequence, cfg.data.format)
    cams = camera_up([seq[i].world_from_sensor for i in range(0, len(seq), max(len(seq) // 10, 1))])
    floor = labels == names.index("floor") if "floor" in names else np.zeros(len(labels), bool)
    if floor.sum() < 100:
        return cams
    n = normals[floor] * np.sign(normals[floor] @ cams)[:, None]
    up = np.median(n, 0)
    return up / np.linalg.norm(up)
