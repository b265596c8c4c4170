"""The docs' benchmark tables, written from one ``map-bench --json`` file.

``docs/data/map-bench.json`` is the run the docs quote. Each table generated from it sits in a
page between ``<!-- map-bench:NAME -->`` and ``<!-- /map-bench:NAME -->``; a README row is found
by its first cell. ``map-bench --docs-from FILE`` rewrites them all from ``FILE``, and
``tests/test_docs.py`` fails when a page and the file disagree, so no figure can drift from the
run it names.
"""

from __future__ import annotations

import re
from pathlib import Path

from ..pipeline import STAGES

BENCH_FILE = "docs/data/map-bench.json"
"""The run the docs quote, relative to the repository."""
PAGES = ("README.md", "docs/results.md")
_STAGE_NAMES = {"load": "load", "perceive": "perceive", "backproject": "back-project",
                "map_trust": "map trust", "integrate": "integrate", "log": "log"}  # fmt: skip


def _size(s: str) -> str:
    return s.replace("x", "×")


def pipeline_table(pipe: dict) -> str:
    """The stage table (median ms a frame, cores busy in brackets) and the targets."""
    head = ["run", "size", *(_STAGE_NAMES[s] for s in STAGES), "frames/s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def cell(r: dict, stage: str) -> str:
        ms, busy = r["median_ms"][stage], r["cores_busy"][stage]
        return f"{ms:.1f}" + ("" if busy is None else f" ({busy:.1f})")

    for r in pipe["rows"]:
        lines.append(f"| {r['run']} | {_size(r['size'])} | " + " | ".join(cell(r, s) for s in STAGES)
                     + f" | {r['frames_per_s']:.1f} |")  # fmt: skip
    lines += ["", "| target | measured | |", "|---|---|---|"]
    for name, t in pipe["targets"].items():
        value = f"{t['measured']:.2f}×" if "x kernel" in name else f"{t['measured']:.1f}"
        lines.append(f"| {name} | {value} | {'met' if t['met'] else '**not met**'} |")
    return "\n".join(lines)


def fusion_table(res: dict) -> str:
    """Fusion speed against the baselines of the same run."""
    f, b, r, bound = res["fusion"], res["baselines"], res["ratios"], res["bound"]

    def row(name: str, fps: float, pts: float, vs: str = "") -> str:
        return f"| {name} | {fps:.1f} | {pts / 1e6:.1f} | {vs} |"

    return "\n".join([
        "| | frames/s | M points/s | vs ours |", "|---|---|---|---|",
        row("`VoxelMap.integrate`, 640×480, K = 20, 5 cm", f["K20"]["frames_per_s"], f["K20"]["points_per_s"], "—"),
        row("same, K = 10", f["K10"]["frames_per_s"], f["K10"]["points_per_s"]),
        row(f"LiDAR scan, {f['lidar']['points_per_frame']:,} points, K = 20", f["lidar"]["frames_per_s"],
            f["lidar"]["points_per_s"]),
        row("torch unique + `index_add_` (baseline a)", b["torch_naive"]["frames_per_s"],
            b["torch_naive"]["points_per_s"], f"ours ×{r['vs_torch_naive']:.2f}"),
        f"| per-point pairwise Dempster into a dict (b) | {b['pairwise_loop']['frames_per_s']:.2f} | "
        f"{b['pairwise_loop']['points_per_s'] / 1e6:.3f} | ours ×{r['vs_pairwise_loop']:.0f} |",
        row("Open3D `VoxelBlockGrid` TSDF, same depth (c)", b["open3d_tsdf"]["frames_per_s"],
            b["open3d_tsdf"]["points_per_s"], f"ours ×{r['vs_open3d_tsdf']:.2f}"),
        f"| memory-bandwidth bound, {bound['bytes_per_point']:.0f} B/point (d) | {bound['frames_per_s']:.0f} | "
        f"{bound['points_per_s'] / 1e6:.0f} | ours at {100 * r['of_bandwidth_bound']:.0f} % |",
        "",
        "| target | |", "|---|---|",
        *(f"| {k} | {'met' if v else '**not met**'} |" for k, v in res["targets"].items()),
    ])  # fmt: skip


def networks_table(nets: dict) -> str:
    """Perception and end-to-end frames/s per network, size and runtime; map-build's default
    runtime in bold."""
    default = {key: v["default"] for key, v in nets["auto"].items()}
    lines = ["| network | size | runtime | perception frames/s | end-to-end frames/s |",
             "|---|---|---|---|---|"]  # fmt: skip
    for r in nets["rows"]:
        bold = "**" if default.get(f"{r['network']} {r['size']}") == r["runtime"] else ""
        lines.append(f"| {r['network']} | {_size(r['size'])} | {bold}{r['runtime']}{bold} | "
                     f"{r['perception_frames_per_s']:.1f} | {r['end_to_end_frames_per_s']:.1f} |")  # fmt: skip
    return "\n".join(lines)


def readme_rows(res: dict) -> list[str]:
    """The README's headline rows that come from map-bench (each found by its first cell)."""
    k20, pipe = res["fusion"]["K20"], res.get("pipeline") or {"rows": []}
    rows = [
        "| fusion kernel (`VoxelMap.integrate`), 640×480 frame, K = 20 | "
        f"{k20['frames_per_s']:.1f} frames/s on 2 cores, {res['ratios']['vs_torch_naive']:.1f}× a torch "
        "`index_add_` map | `map-bench` ([results](docs/results.md)) |"
    ]
    fps = {f"{r['run']} {r['size']}": r["frames_per_s"] for r in pipe["rows"]}
    if res.get("speed"):  # map-bench --only-speed: the defaults against the networks they run
        rows.append(speed_row(res["speed"]))
    elif "ade20k-int8 overlap 640x480" in fps:
        rows.append(
            "| `map-build` end to end on the kitchen, 640×480 | "
            f"{fps['ade20k-int8 overlap 640x480']:.1f} frames/s with the ADE20K int8 network (target 15), "
            f"{fps.get('replay overlap 640x480', float('nan')):.1f} replaying its saved predictions (target 60) "
            "| `map-bench` ([results](docs/results.md)) |"
        )
    return rows


def speed_row(sp: dict) -> str:
    """The README's end-to-end row from ``map-bench --only-speed``."""
    met = [v["met"] for k, v in sp["targets"].items() if k.startswith("map-build >=")]
    lidar = next((v["measured"] for k, v in sp["targets"].items() if k.startswith("LiDAR")), None)
    seg, d, rep = sp["segmenter_alone"], sp["default"], sp["replay"]
    verdict = "met" if all(met) else ("one met" if any(met) else "not met")
    return ("| `map-build` end to end on the kitchen, 640×480 | the defaults (MOSAIC, its α-Net, the geometry): "
            f"{d['frames_per_s']:.1f} frames/s, {d['frames_per_s'] / seg['frames_per_s']:.2f}× MOSAIC alone on the "
            f"same frames ({seg['frames_per_s']:.1f}; targets 15 and 0.8×: {verdict}); `--rrd` "
            f"{sp['rrd']['frames_per_s'] / d['frames_per_s']:.2f}× the run without; replay {rep['frames_per_s']:.1f} "
            f"frames/s, {rep['frames_per_s'] * sp['replay_kernel_ms'] / 1e3:.2f}× the fusion kernel alone (target 0.5×)"
            + (f"; LiDAR {lidar:.2f}× network + KNN" if lidar is not None else "")
            + " | `map-bench --only-speed` ([results](docs/results.md#fifteen-frames-a-second-where-a-frames-time-goes)) |")


def blocks(res: dict) -> dict[str, str]:
    """``{name: markdown}`` of the marked blocks."""
    out = {"fusion": fusion_table(res)}
    if res.get("networks"):
        out["networks"] = networks_table(res["networks"])
    if res.get("pipeline"):
        out["pipeline"] = pipeline_table(res["pipeline"])
    return out


def _first_cell(row: str) -> str:
    return row.split("|")[1]


def rewrite(text: str, res: dict, source: str = "page") -> str:
    """``text`` with its marked blocks and README rows regenerated from ``res``.

    Raises:
        ValueError: a block opened and not closed."""
    for name, body in blocks(res).items():
        pattern = re.compile(
            rf"(<!-- map-bench:{name} -->\n)(?:.*?\n)?(<!-- /map-bench:{name} -->)", re.S
        )
        if f"<!-- map-bench:{name} -->" in text and not pattern.search(text):
            raise ValueError(f"{source}: <!-- map-bench:{name} --> is not closed")
        text = pattern.sub(lambda m, body=body: m.group(1) + body + "\n" + m.group(2), text)
    lines = text.split("\n")
    for row in readme_rows(res):
        for i, line in enumerate(lines):
            if line.startswith("| ") and _first_cell(line) == _first_cell(row):
                lines[i] = row
    return "\n".join(lines)


def write_docs(res: dict, repo: Path) -> list[Path]:
    """Rewrite the pages of ``repo`` that quote map-bench; returns those that changed."""
    pages = {repo / page: rewrite((repo / page).read_text(), res, page) for page in PAGES}
    changed = [path for path, new in pages.items() if new != path.read_text()]
    for path in changed:  # every page is rewritten only once all of them could be
        path.write_text(pages[path])
    return changed
