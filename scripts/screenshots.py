"""Regenerate the README pictures: the rerun view of a recording, and renders of a map.ply by
class, ignorance and conflict.

    .venv/bin/python scripts/screenshots.py runs/demo/demo.rrd runs/demo/map.ply --out docs/img

The recording is served with rerun's web viewer (``rerun --web-viewer``) and photographed by
headless Chromium with the software WebGL renderer (``--use-angle=swiftshader``, rerun renderer
``webgl``), driven by Playwright, after the wasm viewer has loaded and drawn (the plain
``chromium --screenshot`` fires before it does). Needs ``chromium`` (Debian: ``apt-get install
chromium``) and ``pip install playwright`` (no browser download: the system Chromium is used).
The PLY renders use matplotlib (no display needed).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rerun_screenshot(rrd: Path, out_png: Path, wait_s: float = 40.0, size=(1600, 900)) -> None:
    """Serve ``rrd`` with rerun's web viewer and save a screenshot of it to ``out_png``."""
    from playwright.sync_api import sync_playwright

    chromium = (
        shutil.which("chromium")
        or shutil.which("chromium-browser")
        or shutil.which("google-chrome")
    )
    if chromium is None:
        sys.exit("screenshots: no chromium on PATH (apt-get install chromium)")
    rerun = Path(sys.executable).with_name("rerun")
    port, grpc = _free_port(), _free_port()
    server = subprocess.Popen(
        [str(rerun), str(rrd), "--web-viewer", "--web-viewer-port", str(port), "--port", str(grpc),
         "--renderer", "webgl", "--hide-welcome-screen", "--expect-data-soon"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        time.sleep(3.0)
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=chromium, headless=True,
                args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                      "--no-sandbox"],
            )  # fmt: skip
            page = browser.new_page(viewport={"width": size[0], "height": size[1]})
            url = (
                f"http://127.0.0.1:{port}/?renderer=webgl&url=rerun%2Bhttp://127.0.0.1:{grpc}/proxy"
            )
            page.goto(url, wait_until="load", timeout=60_000)
            page.wait_for_selector("canvas", timeout=60_000)
            time.sleep(wait_s)  # the wasm viewer loads, receives the recording and draws
            out_png.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out_png))
            browser.close()
    finally:  # the rerun launcher starts the viewer binary as a child: stop the whole group
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=10)


def ply_renders(ply: Path, out_dir: Path, up: str = "z", prefix: str = "map") -> list[Path]:
    """Top-down renders of a map.ply coloured by class, ignorance and conflict (per column of
    voxels, the highest one), looking down the ``up`` axis (``z``, or ``-y`` for camera-style
    worlds such as 7-Scenes), written as ``<prefix>_<layer>.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import open3d as o3d

    pc = o3d.t.io.read_point_cloud(str(ply))
    xyz = pc.point.positions.numpy()
    axis, sign = "xyz".index(up[-1]), -1.0 if up.startswith("-") else 1.0
    plane = [a for a in range(3) if a != axis]
    xyz = np.stack([xyz[:, plane[0]], xyz[:, plane[1]], sign * xyz[:, axis]], 1)
    order = xyz[:, 2].argsort()  # draw low voxels first, so the top surface shows
    header = ply.read_bytes()[:4096].split(b"end_header")[0].decode(errors="replace")
    names = next(
        (
            ln.split(" ", 4)[-1]
            for ln in header.splitlines()
            if ln.startswith("comment evmap classes")
        ),
        "",
    )
    from evmap.mapping.voxel_map import palette_for

    classes = [n.split(":", 1)[1] for n in names.split()] if names else []
    out = []
    label = pc.point["label"].numpy().ravel()
    layers = {
        "class": palette_for(classes)[label] / 255.0 if classes else None,
        "ignorance": pc.point["ignorance"].numpy().ravel(),
        "conflict": pc.point["conflict"].numpy().ravel(),
    }
    voxel = float(
        next(
            (
                ln.split()[-1]
                for ln in header.splitlines()
                if ln.startswith("comment evmap voxel_size_m")
            ),
            0.05,
        )
    )
    ij = np.floor((xyz[:, :2] - xyz[:, :2].min(0)) / voxel + 0.5).astype(int)
    shape = tuple(ij.max(0) + 1)
    top = np.full(shape, -1)
    top[ij[order, 0], ij[order, 1]] = order  # the highest voxel of each column is written last
    seen = top >= 0
    extent = (xyz[:, 0].min(), xyz[:, 0].max(), xyz[:, 1].min(), xyz[:, 1].max())
    for name, values in layers.items():
        fig, ax = plt.subplots(figsize=(6, 5))
        if name == "class":
            img = np.ones((*shape, 3))
            img[seen] = values[top[seen]]
            ax.imshow(
                img.transpose(1, 0, 2), origin="lower", extent=extent, interpolation="nearest"
            )
            present = np.bincount(label[top[seen]], minlength=len(classes))
            for i in np.argsort(-present):  # the classes on view, largest first
                if present[i]:
                    ax.scatter(
                        [], [], c=[palette_for(classes)[i] / 255.0], label=classes[i], marker="s"
                    )
            ax.legend(loc="upper right", fontsize=7, markerscale=1.5)
        else:
            vmax = 1.0 if name == "ignorance" else 0.5
            img = np.full(shape, np.nan)
            img[seen] = values[top[seen]]
            sc = ax.imshow(img.T, origin="lower", extent=extent, interpolation="nearest", cmap="viridis",
                           vmin=0, vmax=vmax)  # fmt: skip
            fig.colorbar(sc, ax=ax, label=name)
        ax.set(
            aspect="equal",
            xlabel=f"{'xyz'[plane[0]]} (m)",
            ylabel=f"{'xyz'[plane[1]]} (m)",
            title=f"{ply.parent.name}/{ply.name} by {name} (top view)",
        )
        fig.tight_layout()
        path = out_dir / f"{prefix}_{name}.png"
        out_dir.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        out.append(path)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd", type=Path)
    ap.add_argument("ply", type=Path)
    ap.add_argument("--out", type=Path, default=Path("docs/img"))
    ap.add_argument(
        "--wait", type=float, default=40.0, help="seconds for the web viewer to load and draw"
    )
    ap.add_argument("--up", default="z", help="the map's up axis: z (default) or -y (7-Scenes)")
    ap.add_argument("--prefix", default="map", help="file names: PREFIX_class.png, ...")
    ap.add_argument("--rerun-png", default="rerun_demo.png", help="file name of the rerun view")
    args = ap.parse_args()
    rerun_screenshot(args.rrd, args.out / args.rerun_png, args.wait)
    for p in ply_renders(args.ply, args.out, args.up, args.prefix):
        print(f"screenshots: wrote {p}")
    print(f"screenshots: wrote {args.out / args.rerun_png}")


if __name__ == "__main__":
    main()
