"""Docs that cannot drift: every relative link and image in README and docs/ resolves, and every
``map-*`` command line in a fenced block names a real command and only options it has."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import typer

REPO = Path(__file__).resolve().parents[1]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^```[a-z]*\n(.*?)^```", re.S | re.M)
OPERATORS = {"&&", "||", "|", ";", "&", "(", ")"}


def doc_files() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]


def _commands() -> dict:
    from evmap.tools.cli import bench_app, build_app, eval_app, train_app
    from evmap.tools.cli.export import export_app
    from evmap.tools.cli.info import info_app
    from evmap.tools.cli.merge import merge_app
    from evmap.tools.cli.models import models_app

    apps = {"map-build": build_app, "map-train": train_app, "map-eval": eval_app, "map-bench": bench_app,
            "map-export": export_app, "map-info": info_app, "map-merge": merge_app,
            "map-models": models_app}  # fmt: skip
    return {name: typer.main.get_command(app) for name, app in apps.items()}


def broken_links(path: Path, text: str) -> list[str]:
    """Relative link and image targets in ``text`` (a page at ``path``) that do not exist."""
    bad = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue  # a URL or an anchor in the same page
        if not (path.parent / target.split("#")[0]).exists():
            bad.append(target)
    return bad


def command_lines(text: str) -> list[list[str]]:
    """The ``map-*`` commands of the fenced blocks in ``text``, as token lists."""
    out = []
    for block in FENCE.findall(text):
        joined = re.sub(r"\\\n", " ", block)
        for line in joined.splitlines():
            line = line.strip().removeprefix("$ ")
            if "map-" not in line:
                continue
            lex = shlex.shlex(line, posix=True, punctuation_chars="&|;()")
            lex.whitespace_split, lex.commenters = True, "#"
            try:
                tokens = list(lex)
            except ValueError:  # an unbalanced quote: not a command line
                continue
            cmd: list[str] | None = None
            for tok in tokens:
                name = tok.rsplit("/", 1)[-1]
                if tok in OPERATORS:
                    cmd = None
                elif cmd is None and name.startswith("map-"):
                    cmd = [name]
                    out.append(cmd)
                elif cmd is not None:
                    cmd.append(tok)
    return out


def bad_options(tokens: list[str], commands: dict) -> list[str]:
    """What in one command line does not exist: the command, a subcommand, an option."""
    name, args = tokens[0], tokens[1:]
    cmd = commands.get(name)
    if cmd is None:
        return [f"no command {name}"]
    if hasattr(cmd, "commands"):  # a group (typer's click may not be the installed click)
        sub = next((a for a in args if not a.startswith("-")), None)
        if sub is None or sub in ("…", "..."):
            return []
        if sub not in cmd.commands:
            return [f"{name}: no subcommand {sub}"]
        cmd = cmd.commands[sub]
    known = {"--help"} | {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}
    bad = []
    for a in args:
        if a in (">", "2>", ">>"):
            break
        opt = a.split("=", 1)[0]
        if re.match(r"^--?[A-Za-z]", opt) and opt not in known:
            bad.append(f"{name}: no option {opt}")
    return bad


@pytest.mark.parametrize("path", doc_files(), ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_and_image_resolves(path):
    assert broken_links(path, path.read_text()) == []


@pytest.mark.parametrize("path", doc_files(), ids=lambda p: str(p.relative_to(REPO)))
def test_every_command_line_names_real_commands_and_options(path):
    commands = _commands()
    lines = command_lines(path.read_text())
    bad = [f"{' '.join(t)[:80]}: {b}" for t in lines for b in bad_options(t, commands)]
    assert bad == []


def test_the_checks_fail_on_a_broken_link_and_a_renamed_option(tmp_path):
    """Break the README on purpose in a temporary copy: both checks notice."""
    text = (REPO / "README.md").read_text()
    lines = command_lines(text)
    assert any(t[0] == "map-build" for t in lines) and broken_links(REPO / "README.md", text) == []
    option = next(a for t in lines if t[0] == "map-build" for a in t if a.startswith("--") and a != "--help")  # fmt: skip
    copy = tmp_path / "README.md"
    copy.write_text(
        text.replace(option, option + "-renamed", 1) + "\n![gone](docs/img/missing.png)\n"
    )
    broken = copy.read_text()  # its links are read as the README's, beside docs/
    assert broken_links(REPO / "README.md", broken) == ["docs/img/missing.png"]
    commands = _commands()
    assert any(f"no option {option}-renamed" in b for t in command_lines(broken) for b in bad_options(t, commands))  # fmt: skip


def test_every_example_in_a_commands_help_names_real_options():
    commands = _commands()
    examples = []
    for cmd in commands.values():
        subs = cmd.commands.values() if hasattr(cmd, "commands") else [cmd]
        for sub in subs:
            for line in (sub.help or "").splitlines():
                line = line.strip()
                if line.startswith("map-"):
                    examples.append(line.split("  #")[0])
    assert len(examples) >= 4  # map-build has three, map-train one
    lines = command_lines("```\n" + "\n".join(examples) + "\n```\n")
    assert [b for t in lines for b in bad_options(t, commands)] == []


def test_map_build_help_lists_every_option_once_in_the_guides_groups():
    from evmap.tools.cli import build_app
    from typer.testing import CliRunner

    out = CliRunner().invoke(build_app, ["--help"], terminal_width=200).output
    heads = [line[:-1] for line in out.splitlines() if line and not line[0].isspace() and line.endswith(":")]  # fmt: skip
    assert heads == ["Arguments", "Input", "Input: ROS bags and MCAP", "Network", "Network: ONNX files",
                     "Network: saved predictions", "Trust", "Fusion", "Mesh", "Outputs", "Viewer (rerun)",
                     "Scale (Ray workers, shards)", "Options"]  # fmt: skip
    cmd = _commands()["map-build"]
    for p in cmd.params:
        if p.param_type_name == "option" and not p.hidden:
            row = rf"^\s+(-\w, )?{re.escape(p.opts[0])}(?=[ ,]|$)"  # its row: "-n, --max-frames <int>"
            assert len(re.findall(row, out, re.M)) == 1, p.opts[0]
    # the guide lists the same groups with the same options, in the same order
    shown, group = [], None
    for line in out.splitlines():
        if line and not line[0].isspace() and line.endswith(":"):
            group = line[:-1]
            shown.append((group, []))
        elif group != "Arguments" and (m := re.match(r"^\s{2}(?:-\w, )?(--[\w-]+)", line)):
            if m.group(1) != "--help":
                shown[-1][1].append(m.group(1))
    guide = (REPO / "docs" / "guide" / "mapping.md").read_text()
    listed = [(m.group(1), re.findall(r"`(--[\w-]+)`", m.group(2)))
              for m in re.finditer(r"^- \*\*(.+?)\*\*: (.*)$", guide, re.M)]  # fmt: skip
    assert [g for g in listed if g[0] in heads] == [g for g in shown if g[0] != "Arguments"]


def _table_keys(text: str, heading: str) -> set[str]:
    """The backticked names in the first column of the table under ``## heading``."""
    section = text.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    first = [line.split("|")[1] for line in section.splitlines() if line.startswith("| `")]
    return {name for cell in first for name in re.findall(r"`([^`]+)`", cell)}


def test_outputs_reference_lists_what_a_real_build_writes(tmp_path):
    """docs/reference/outputs.md against a real (labelled) build: every metrics.json key and
    map_metrics key is in its table, every table key is written; the PLY header shown is the one
    written (but for the vertex count), and every PLY property is in the fields table."""
    import json

    from evmap.tools.cli import build_app
    from typer.testing import CliRunner

    out = tmp_path / "o"
    res = CliRunner().invoke(
        build_app,
        ["synthetic://room?n_frames=3&width=64&height=48&seed=2", "--out", str(out), "-q", "--mesh"],
    )
    assert res.exit_code == 0, res.output
    text = (REPO / "docs/reference/outputs.md").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    documented = _table_keys(text, "metrics.json")
    assert set(metrics) <= documented and documented <= set(metrics)
    row = next(line for line in text.splitlines() if line.startswith("| `map_metrics`"))
    assert set(re.findall(r"`([^`]+)`", row.split("|")[2])) == set(metrics["map_metrics"])
    assert set(metrics["stage_seconds"]) == set(
        re.findall(
            r"`([a-z_]+)`",
            next(li for li in text.splitlines() if "`stage_seconds`" in li).split("|")[2],
        )
    )
    data = (out / "map.ply").read_bytes()
    header = data[: data.index(b"end_header\n") + len(b"end_header\n")].decode().splitlines()
    shown = text.split("```text\n", 1)[1].split("```", 1)[0].splitlines()
    vertex = [i for i, line in enumerate(header) if line.startswith("element vertex")]
    assert len(shown) == len(header) and vertex
    assert [s for i, s in enumerate(shown) if i not in vertex] == [
        h for i, h in enumerate(header) if i not in vertex
    ]
    props = {line.split()[-1] for line in header if line.startswith("property")}
    fields = {n for key in _table_keys(text, "PLY") for n in key.split()}
    assert props <= fields
    # the mesh: its header as shown (but for the counts), every property in its table, and the
    # metrics' mesh keys
    data = (out / "mesh.ply").read_bytes()
    header = data[: data.index(b"end_header\n") + len(b"end_header\n")].decode().splitlines()
    shown = text.split("## Mesh PLY\n", 1)[1].split("```text\n", 1)[1].split("```", 1)[0].splitlines()
    counts = [i for i, line in enumerate(header) if line.startswith("element")]
    assert len(shown) == len(header) and len(counts) == 2
    assert [s for i, s in enumerate(shown) if i not in counts] == [h for i, h in enumerate(header) if i not in counts]
    props = {line.split()[-1] for line in header if line.startswith("property")}
    fields = {n for key in _table_keys(text, "Mesh PLY") for n in key.split()}
    assert props <= fields and {"prob_0"} <= fields
    row = next(line for line in text.splitlines() if line.startswith("| `mesh`"))
    assert set(re.findall(r"`([a-z_]+)`", row.split("|")[2])) - {"--mesh"} == set(metrics["mesh"])


def test_benchmark_tables_are_the_committed_runs_figures():
    """README and results.md quote docs/data/map-bench.json: their marked tables and headline
    rows are what ``map-bench --docs-from`` writes from it; a figure edited by hand (or a newer
    run not written back) fails."""
    import json

    from evmap.tools.lab.bench_docs import BENCH_FILE, PAGES, blocks, readme_rows, rewrite

    res = json.loads((REPO / BENCH_FILE).read_text())
    texts = {page: (REPO / page).read_text() for page in PAGES}
    for page, text in texts.items():
        assert rewrite(text, res, page) == text, (
            f"{page} differs from {BENCH_FILE}: run map-bench --docs-from {BENCH_FILE}"
        )
    for name in blocks(res):
        assert any(f"<!-- map-bench:{name} -->" in t for t in texts.values()), name
    readme = texts["README.md"].split("\n")
    assert all(row in readme for row in readme_rows(res))
    # an edited figure is found
    k20 = f"{res['fusion']['K20']['frames_per_s']:.1f} frames/s on 2 cores"
    edited = texts["README.md"].replace(k20, "999.9 frames/s on 2 cores")
    assert edited != texts["README.md"] and rewrite(edited, res) == texts["README.md"]


def test_docs_from_a_bad_file_is_a_one_line_error(tmp_path):
    from evmap.tools.cli import bench_app
    from typer.testing import CliRunner

    (tmp_path / "part.json").write_text('{"fusion": {}}')
    for path, message in ((tmp_path / "none.json", "not a readable map-bench --json file"),
                          (tmp_path / "part.json", "not a full map-bench --json run (no 'baselines' in it)")):  # fmt: skip
        res = CliRunner().invoke(bench_app, ["--docs-from", str(path)])
        assert res.exit_code != 0 and message in res.output
        assert "Traceback" not in res.output


def _index_rows() -> list[tuple[str, str, str]]:
    text = (REPO / "docs" / "architecture.md").read_text()
    section = text.split("## Where is X\n", 1)[1].split("\n## ", 1)[0]
    return [tuple(c.strip().strip("`") for c in line.split("|")[1:4])
            for line in section.splitlines() if line.startswith("| ") and "`" in line]  # fmt: skip


def _defines(path: Path, symbol: str) -> bool:
    """``symbol`` is a class, function or name bound at the top level of ``path``."""
    import ast

    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef)) and node.name == symbol:
            return True
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        if any(isinstance(t, ast.Name) and t.id == symbol for t in targets):
            return True
        if isinstance(node, ast.Try):  # the numba switch binds its names in a try
            if any(_defines_in(stmt, symbol) for stmt in ast.walk(node)):
                return True
    return False


def _defines_in(node, symbol: str) -> bool:
    import ast

    return isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == symbol for t in node.targets)


def test_the_where_is_x_index_names_real_modules_and_symbols():
    rows = _index_rows()
    assert len(rows) >= 40
    concepts = {c for c, _, _ in rows}
    for needed in ("map trust", "the α-Net", "Dempster's rule", "a reader's registration"):
        assert needed in concepts
    missing = [(m, s) for _, m, s in rows if not (REPO / m).is_file() or not _defines(REPO / m, s)]
    assert missing == []
