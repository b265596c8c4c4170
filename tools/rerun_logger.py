"""Visual logging: ``RerunLogger`` (rerun-sdk) and ``NullLogger`` share one interface; pick once.

A default blueprint comes with the recording: a large 3D view with one map layer per tab (class,
ignorance, conflict, mean α — switching is one click), the camera frustum and its trajectory;
beside it RGB, labels over RGB, α and ignorance side by side, a legend, and one plot per scalar.

Entity layout (world z up for synthetic scenes; the camera sub-tree uses OpenCV's RDF):

- ``world`` — class annotation context (static); ``legend`` — class colours and scales (an image);
- ``world/camera`` — pose per frame; ``world/camera/image`` — pinhole; ``…/image/rgb`` (JPEG),
  ``…/image/labels`` (segmentation), ``…/image/depth`` (millimetres; only with ``log_depth``);
- ``world/trajectory`` — the camera centres so far;
- ``trust/alpha``, ``trust/ignorance`` — values, not pictures: depth images of the value
  quantised to 1/255 (``meter`` = 255, so hovering shows the value itself, in the viewer's "m"),
  with the viridis colour map over the stated range [0, 1], at half resolution (2×2 means);
  ``trust/map`` likewise, with ``--alpha-map on``: the weight map-aware trust gave each pixel;
- ``world/map/class``, ``world/map/confidence`` (the calibrated probability that the label is
  right), ``world/map/ignorance``, ``world/map/conflict``, ``world/map/alpha`` — the
  fused voxels as points of radius voxel/2 (colours from viridis over the stated ranges, the value
  itself attached for hovering), class every ``map_every`` frames, all layers at the end (with
  ``--mesh`` only when ``map_points`` is on);
- ``world/mesh/class``, ``world/mesh/confidence``, ``world/mesh/ignorance``, ``world/mesh/conflict`` — with ``--mesh``, the
  semantic mesh (``Mesh3D``, vertex colours by class or through viridis, each vertex's label and
  value attached for hovering), every ``mesh_every`` frames and at the end; its tabs come first;
  ``world/lidar`` — LiDAR points per frame;
- ``metrics/*`` — scalars: mean α, mean conflict, voxels, frames/s (over the last 10 frames),
  and mean map trust with ``--alpha-map on``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from evmap.mapping.backproject import rigid_transform

#: Stated ranges of the colour maps (value → viridis).
RANGES = {"alpha": (0.0, 1.0), "ignorance": (0.0, 1.0), "conflict": (0.0, 0.5), "confidence": (0.0, 1.0)}
_IMAGE_RANGES = {**RANGES, "map": (0.0, 1.0), "sources": (0.0, 1.0)}  # the per-frame trust images


class NullLogger:
    """Does nothing; the pipeline calls it exactly like :class:`RerunLogger`."""

    wants_mesh = False
    """Whether a mesh should be extracted for it (never: nothing is logged)."""

    def log_mesh(self, frame_index: int, mesh, final: bool = False) -> None:
        pass

    def log_static(self, class_names, palette) -> None:
        pass

    def log_frame(self, frame, obs, scalars: dict[str, float], row_alpha=None) -> None:
        pass

    def log_map(self, frame_index: int, voxel_map, final: bool = False) -> None:
        pass

    def close(self) -> None:
        pass


def viridis(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """RGB ``(..., 3)`` uint8 of ``values`` through viridis over ``[lo, hi]`` (NaN → grey)."""
    from matplotlib import colormaps

    v = np.asarray(values, float)
    t = np.clip((np.nan_to_num(v, nan=lo) - lo) / max(hi - lo, 1e-9), 0, 1)
    rgb = (colormaps["viridis"](t)[..., :3] * 255).astype(np.uint8)
    rgb[np.isnan(v)] = 128
    return rgb


def _half(values: np.ndarray) -> np.ndarray:
    """2×2 mean pooling (the trust maps are logged at half resolution: a quarter of the bytes; the
    α-Nets themselves see the image at a quarter of its resolution)."""
    h, w = (values.shape[0] // 2) * 2, (values.shape[1] // 2) * 2
    v = np.asarray(values[:h, :w], np.float32)
    return 0.25 * (v[0::2, 0::2] + v[1::2, 0::2] + v[0::2, 1::2] + v[1::2, 1::2])


def legend_image(class_names, palette) -> np.ndarray:
    """The legend panel as an RGB image ``(H, W, 3)``: a swatch and name per class, and a viridis
    bar per scale with its stated range."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = len(class_names)
    fig, ax = plt.subplots(figsize=(4.2, 0.28 * (k + 6) + 0.3), dpi=100)
    ax.set_axis_off()
    ax.set_xlim(0, 1)
    ax.set_ylim(0, k + 6)
    for i, (name, c) in enumerate(zip(class_names, palette)):
        y = k + 5 - i
        ax.add_patch(plt.Rectangle((0.02, y - 0.4), 0.1, 0.8, color=np.asarray(c) / 255.0))
        ax.text(0.16, y, f"{i}  {name}", va="center", fontsize=9)
    grad = np.linspace(0, 1, 128)[None]
    for j, (name, (lo, hi)) in enumerate(RANGES.items()):
        y = 4 - j
        ax.imshow(grad, extent=(0.3, 0.85, y - 0.35, y + 0.35), cmap="viridis", aspect="auto")
        ax.text(0.02, y, name, va="center", fontsize=9)
        ax.text(0.27, y, f"{lo:g}", va="center", ha="right", fontsize=8)
        ax.text(0.87, y, f"{hi:g}", va="center", fontsize=8)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img


def default_blueprint(
    log_depth: bool = False,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    map_trust: bool = False,
    sources: bool = False,
    mesh: bool = False,
    points: bool = True,
):
    """The layout described in the module docstring; with the map's ``bounds`` (min, max corner,
    metres) the 3D views look down on the map from above one long side; ``map_trust``: a view of
    the map-trust image and a plot of its mean too; ``sources``: a view of the conflict between
    an ensemble's networks and a plot of its mean; ``mesh``: the semantic mesh's tabs first;
    ``points``: the voxel layers' tabs."""
    import rerun.blueprint as rrb

    common = ["world/camera/**", "world/trajectory", "world/lidar"]
    if not log_depth:
        common = [*common, "- world/camera/image/depth"]
    eye = None
    if bounds is not None:
        lo, hi = (np.asarray(b, float) for b in bounds)
        c, size = (lo + hi) / 2, float(np.max(hi - lo))
        eye = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, look_target=[c[0], c[1], lo[2]],
                                position=[c[0], c[1] - 0.6 * size, hi[2] + 1.1 * size], eye_up=[0, 0, 1])  # fmt: skip
    layers = [rrb.Spatial3DView(name=f"mesh: {layer}", origin="world", contents=[f"world/mesh/{layer}", *common],
                                eye_controls=eye)
              for layer in (("class", "confidence", "ignorance", "conflict") if mesh else ())]  # fmt: skip
    layers += [rrb.Spatial3DView(name=f"map: {layer}", origin="world", contents=[f"world/map/{layer}", *common],
                                 eye_controls=eye)
               for layer in (("class", "confidence", "ignorance", "conflict", "alpha")
                             if points or not mesh else ())]  # fmt: skip
    images = [
        rrb.Spatial2DView(name="RGB", origin="world/camera/image", contents=["$origin/rgb"]),
        rrb.Spatial2DView(
            name="labels over RGB",
            origin="world/camera/image",
            contents=["$origin/rgb", "$origin/labels"],
        ),  # fmt: skip
        rrb.Spatial2DView(name="trust α", origin="trust/alpha"),
        rrb.Spatial2DView(name="ignorance", origin="trust/ignorance"),
    ]
    if map_trust:
        images.append(rrb.Spatial2DView(name="map trust", origin="trust/map"))
    if sources:
        images.append(rrb.Spatial2DView(name="networks' conflict", origin="trust/sources"))
    if log_depth:
        images.append(
            rrb.Spatial2DView(name="depth", origin="world/camera/image", contents=["$origin/depth"])
        )
    plots = [
        rrb.TimeSeriesView(name=n, origin=f"metrics/{n}")
        for n in ("frames_per_s", "voxels", "mean_alpha", "mean_conflict")
        + (("mean_alpha_map",) if map_trust else ())
        + (("mean_source_conflict",) if sources else ())
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Tabs(*layers), rrb.Horizontal(*plots), row_shares=[4, 1]),
            rrb.Vertical(
                rrb.Grid(*images),
                rrb.Spatial2DView(name="legend", origin="legend"),
                row_shares=[3, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class RerunLogger:
    """Logs to a ``.rrd`` file (``rrd``) and/or a spawned viewer (``spawn``).

    Args:
        rrd: recording file (headless).
        spawn: open a viewer.
        log_depth: also log depth images (rerun then also shows them as a point cloud).
        every: log per-frame images every N-th frame (lighter recordings).
        jpeg_quality: of the RGB images.
        map_trust: the run weighs frames by map-aware trust (its image and mean get a view).
        sources: the run's network is an ensemble (its networks' conflict gets a view).
        mesh: the run has a TSDF: its semantic mesh is logged (:meth:`log_mesh`).
        points: log the map's voxels as points (:meth:`log_map`).
    """

    def __init__(self, rrd: str | Path | None = None, spawn: bool = False, application_id: str = "evmap",
                 log_depth: bool = False, every: int = 1, jpeg_quality: int = 85,
                 map_trust: bool = False, sources: bool = False, mesh: bool = False,
                 points: bool = True) -> None:  # fmt: skip
        import rerun as rr

        self.rr, self.log_depth, self.every, self.quality = (
            rr,
            log_depth,
            max(int(every), 1),
            jpeg_quality,
        )
        self.map_trust, self.sources, self.wants_mesh, self.points = map_trust, sources, mesh, points
        rr.init(application_id, spawn=spawn)
        blueprint = default_blueprint(log_depth, map_trust=map_trust, sources=sources, mesh=mesh, points=points)
        if rrd is not None:
            Path(rrd).parent.mkdir(parents=True, exist_ok=True)
            rr.save(str(rrd), default_blueprint=blueprint)
        else:
            rr.send_blueprint(blueprint)
        self.trajectory: list[np.ndarray] = []
        self.times: list[float] = []
        self._last_map = None

    def log_static(self, class_names, palette) -> None:
        rr = self.rr
        rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        ctx = [(i, name, tuple(int(c) for c in palette[i])) for i, name in enumerate(class_names)]
        rr.log("world", rr.AnnotationContext(ctx), static=True)
        rr.log("legend", rr.Image(legend_image(class_names, palette)), static=True)

    def log_frame(self, frame, obs, scalars: dict[str, float], row_alpha=None) -> None:
        """One frame: pose, images, the trust images and the scalars; ``row_alpha (C,)``: the
        map-trust weight of each row of the observation's BPA table (a pixel, or a network
        cell), where map-aware trust weighed the frame."""
        rr = self.rr
        rr.set_time("frame", sequence=int(frame.index))
        self.times.append(time.perf_counter())
        if len(self.times) > 1:  # frames/s over the last 10 frames, not a mean since start-up
            window = self.times[-11:]
            scalars = {
                **scalars,
                "frames_per_s": (len(window) - 1) / max(window[-1] - window[0], 1e-9),
            }
        if frame.world_from_sensor is not None:
            T = frame.world_from_sensor
            rr.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            self.trajectory.append(T[:3, 3].astype(np.float32))
            rr.log(
                "world/trajectory",
                rr.LineStrips3D([np.array(self.trajectory)], colors=[(255, 140, 0)], radii=0.01),
            )
        full = int(frame.index) % self.every == 0
        if frame.K is not None and frame.rgb is not None and full:
            h, w = frame.rgb.shape[:2]
            rr.log("world/camera/image", rr.Pinhole(image_from_camera=frame.K, resolution=[w, h],
                                                    camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.4))  # fmt: skip
        if frame.rgb is not None and full:
            rr.log(
                "world/camera/image/rgb", rr.Image(frame.rgb).compress(jpeg_quality=self.quality)
            )
        if frame.depth_m is not None and self.log_depth and full:
            mm = np.round(np.nan_to_num(frame.depth_m) * 1000).clip(0, 65535).astype(np.uint16)
            rr.log("world/camera/image/depth", rr.DepthImage(mm, meter=1000.0))
        if obs is not None and obs.labels.ndim == 2 and full:
            rr.log(
                "world/camera/image/labels",
                rr.SegmentationImage(
                    obs.labels.astype(np.uint8 if obs.labels.max() < 256 else np.uint16)
                ),
            )
            images = [("alpha", obs.alpha), ("ignorance", obs.ignorance)]
            if getattr(obs, "source_conflict", None) is not None:  # an ensemble's networks
                images.append(("sources", obs.source_conflict))
            if row_alpha is not None:  # each pixel's row
                images.append(("map", row_alpha.reshape(obs.cell_bpa.shape[:2]) if obs.cells is None
                                      else row_alpha[obs.cells]))  # fmt: skip
            for name, values in images:
                lo, hi = _IMAGE_RANGES[name]
                q = np.round(np.clip(np.nan_to_num(_half(values)), 0, 1) * 255).astype(np.uint8)
                rr.log(
                    f"trust/{name}",
                    rr.DepthImage(
                        q, meter=255.0, colormap="viridis", depth_range=[255 * lo, 255 * hi]
                    ),
                )
        if frame.points is not None and obs is not None and obs.labels.ndim == 1 and full:
            T = frame.world_from_sensor if frame.world_from_sensor is not None else np.eye(4)
            p = frame.points
            pts = rigid_transform(p[:, 0], p[:, 1], p[:, 2], T)
            rr.log("world/lidar", rr.Points3D(pts, class_ids=obs.labels, radii=0.03))
        for name, value in scalars.items():
            if value is not None and np.isfinite(value):
                rr.log(f"metrics/{name}", rr.Scalars(float(value)))

    def log_map(self, frame_index: int, voxel_map, final: bool = False) -> None:
        """Decode and log the fused map (only this logger pays for the decode): the class layer,
        and at the end every layer. Logging the same state twice is skipped."""
        rr = self.rr
        state = (len(voxel_map), frame_index, final)
        if state == self._last_map:
            return
        self._last_map = state
        rr.set_time("frame", sequence=int(frame_index))
        view = voxel_map.decode()
        if len(view) == 0:
            return
        r = voxel_map.voxel_size_m / 2
        pts = view.centers.astype(np.float32)
        if final:  # look down on the finished map
            rr.send_blueprint(default_blueprint(self.log_depth, (pts.min(0), pts.max(0)), self.map_trust,
                                                self.sources, self.wants_mesh, self.points))  # fmt: skip
        seen = view.conflict[view.n_obs > 1]
        if seen.size and np.isfinite(seen).any():  # the map's mean conflict, as in metrics.json
            rr.log("metrics/mean_conflict", rr.Scalars(float(np.nanmean(seen))))
        if not self.points:
            return
        rr.log(
            "world/map/class", rr.Points3D(pts, class_ids=view.labels.astype(np.uint16), radii=r)
        )
        if not final:
            return
        layers = {
            "confidence": view.confidence,
            "ignorance": view.ignorance,
            "conflict": view.conflict,
            "alpha": view.mean_alpha,
        }
        for name, values in layers.items():
            if values is None:
                continue
            lo, hi = RANGES[name]
            rr.log(f"world/map/{name}", rr.Points3D(pts, colors=viridis(values, lo, hi), radii=r),
                   rr.AnyValues(**{name: np.asarray(values, np.float32)}))  # fmt: skip

    def log_mesh(self, frame_index: int, mesh, final: bool = False) -> None:
        """The semantic mesh (:class:`~evmap.mapping.mesh.SemanticMesh`): by class, and at the
        end by ignorance and conflict too (vertex colours; label and value attached)."""
        rr = self.rr
        if len(mesh.triangles) == 0:
            return
        rr.set_time("frame", sequence=int(frame_index))
        layers = {"class": (mesh.class_colors(), None)}
        if final:
            layers |= {name: (viridis(getattr(mesh, name), *RANGES[name]), getattr(mesh, name))
                       for name in ("confidence", "ignorance", "conflict")}  # fmt: skip
        for name, (colors, values) in layers.items():
            extra = {"label": mesh.labels} if values is None else {"label": mesh.labels, name: values}
            rr.log(f"world/mesh/{name}", rr.Mesh3D(vertex_positions=mesh.vertices, triangle_indices=mesh.triangles,
                                                   vertex_colors=colors),
                   rr.AnyValues(**extra))  # fmt: skip

    def close(self) -> None:
        self.rr.disconnect()


def make_logger(
    rrd: str | Path | None,
    spawn: bool,
    log_depth: bool = False,
    every: int = 1,
    map_trust: bool = False,
    sources: bool = False,
    mesh: bool = False,
    points: bool = True,
) -> NullLogger | RerunLogger:
    """``RerunLogger`` when a recording or viewer is asked for, else ``NullLogger``."""
    return (
        RerunLogger(rrd, spawn, log_depth=log_depth, every=every, map_trust=map_trust, sources=sources,
                    mesh=mesh, points=points)
        if (rrd or spawn)
        else NullLogger()
    )
