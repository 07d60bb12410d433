"""README.md and docs/: every code block runs, every included docstring is current, every link resolves.

Fences: ```python blocks run in order, one namespace per page (a page reads top to bottom), in a
temporary directory. ```console blocks hold ``$ matbp ...`` commands, each run in-process; the lines
after a command, if any, are its expected output. Every other fence (```bash, ```text, ```math ...)
is shown, not run: long training runs and set-up commands go there.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import importlib
import importlib.util
import inspect
import io
import re
import shlex
import subprocess
import sys
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from matbp_envs.cli import main as matbp_main

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
PAGE_IDS = [str(p.relative_to(ROOT)) for p in PAGES]
FENCE = re.compile(r"^```\s*(\S*)")  # the language is the first word of the info string
DOCSTRING = re.compile(
    r"^<!-- begin docstring (?P<name>[\w.]+:[\w.]*) -->\n(?P<body>.*?)^<!-- end docstring -->$",
    re.DOTALL | re.MULTILINE,
)
LINK = re.compile(r"\]\(([^)\s]+)\)")


def code_blocks(path: Path) -> list[tuple[str, int, str]]:
    """(language, first line number, text) of every fenced block of a Markdown page."""
    blocks, lang, start, lines = [], None, 0, []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        match = FENCE.match(line)
        if lang is None and match:
            lang, start, lines = match[1], number + 1, []
        elif lang is not None and line.rstrip() == "```":
            blocks.append((lang, start, "\n".join(lines) + "\n"))
            lang = None
        elif lang is not None:
            lines.append(line)
    assert lang is None, f"{path}: the fence opened at line {start - 1} is never closed"
    return blocks


def console_commands(text: str) -> list[tuple[str, list[str]]]:
    """(command, expected output lines) of a console block."""
    commands = []
    for line in text.splitlines():
        if line.startswith("$ "):
            commands.append((line[2:], []))
        else:
            assert commands, f"console block starts with output, not a command: {line!r}"
            commands[-1][1].append(line.rstrip())
    return commands


def test_the_pages_hold_runnable_blocks():
    # The runner below must find what it is meant to run (a fence syntax it missed would pass silently).
    langs = {p.name: {lang for lang, _, _ in code_blocks(p)} for p in PAGES}
    assert "python" in langs["README.md"]
    assert "console" in langs["cli.md"]
    assert sum(lang == "python" for p in PAGES for lang, _, _ in code_blocks(p)) >= 8


@pytest.mark.parametrize("page", PAGES, ids=PAGE_IDS)
def test_code_blocks_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace = {"__name__": "__docs__"}
    for lang, line, text in code_blocks(page):
        where = f"{page.relative_to(ROOT)}:{line}"
        if lang == "python":
            exec(compile(text, where, "exec"), namespace)  # noqa: S102 (running the pages is the point)
        elif lang == "console":
            for command, expected in console_commands(text):
                argv = shlex.split(command)
                assert argv[0] == "matbp", f"{where}: console blocks run matbp commands only, got {command!r}"
                out = io.StringIO()
                with contextlib.redirect_stdout(out):
                    status = matbp_main(argv[1:])
                assert status == 0, f"{where}: {command!r} exited with {status}"
                if expected:
                    got = [s.rstrip() for s in out.getvalue().rstrip("\n").split("\n")]
                    assert got == expected, f"{where}: output of {command!r} differs from the page"


def _docstring(name: str) -> str:
    module, _, qualname = name.partition(":")
    obj = importlib.import_module(module)
    for part in filter(None, qualname.split(".")):  # "module:" is the module's docstring
        obj = getattr(obj, part)
    return inspect.getdoc(obj)


def test_env_pages_include_the_env_docstrings():
    included = {m["name"] for p in PAGES for m in DOCSTRING.finditer(p.read_text())}
    assert {"matbp_envs.envs.scheduling_v0:SchedulingEnv", "matbp_envs.envs.consensus_v0:ConsensusEnv"} <= included


@pytest.mark.parametrize("page", PAGES, ids=PAGE_IDS)
def test_docstring_blocks_are_current(page):
    stale = [m["name"] for m in DOCSTRING.finditer(page.read_text()) if m["body"] != _docstring(m["name"]) + "\n"]
    assert not stale, f"{page.relative_to(ROOT)}: stale docstring blocks {stale}; run python docs/sync.py"


def test_sync_script_rewrites_a_stale_block(tmp_path):
    page = tmp_path / "page.md"
    name = "matbp_envs.envs.scheduling_v0:SchedulingEnv"
    page.write_text(f"# t\n\n<!-- begin docstring {name} -->\nold text\n<!-- end docstring -->\n\nafter\n")
    sync = [sys.executable, str(ROOT / "docs" / "sync.py")]
    check = subprocess.run([*sync, "--check", str(page)], capture_output=True, text=True, check=False)
    assert check.returncode == 1 and name in check.stdout
    assert "old text" in page.read_text()
    subprocess.run([*sync, str(page)], check=True, capture_output=True)
    text = page.read_text()
    assert DOCSTRING.search(text)["body"] == _docstring(name) + "\n"
    assert text.startswith(f"# t\n\n<!-- begin docstring {name} -->\n") and text.endswith("\n\nafter\n")


def anchors(path: Path) -> set[str]:
    """GitHub's heading anchors of a page (fenced blocks skipped, repeats numbered)."""
    seen: dict[str, int] = {}
    in_fence = False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            in_fence = not in_fence
        elif not in_fence and (match := re.match(r"#{1,6} (.+)", line)):
            slug = re.sub(r"[^\w\- ]", "", match[1].strip().lower()).replace(" ", "-")
            seen[slug] = seen.get(slug, -1) + 1
            if seen[slug]:
                seen[f"{slug}-{seen[slug]}"] = 0
    return set(seen)


@pytest.mark.parametrize("page", PAGES, ids=PAGE_IDS)
def test_relative_links_resolve(page):
    broken = []
    for href in LINK.findall(page.read_text()):
        if re.match(r"[a-z]+:", href):
            continue
        file, _, fragment = href.partition("#")
        path = (page.parent / file).resolve() if file else page
        if not path.exists() or (fragment and path.suffix == ".md" and fragment not in anchors(path)):
            broken.append(href)
    assert not broken, f"{page.relative_to(ROOT)}: broken links {broken}"


def test_the_index_lists_every_page():
    index = ROOT / "docs" / "index.md"
    linked = {(index.parent / t.split("#")[0]).resolve() for t in LINK.findall(index.read_text())}
    unlisted = [str(p.relative_to(ROOT)) for p in PAGES if p.parent != ROOT and p != index and p not in linked]
    assert not unlisted, f"docs/index.md does not link {unlisted}"


MD_NAME = re.compile(r"\b([\w-]+\.md)\b")
UP_PATH = re.compile(r"(?:\.\./)+[\w./-]*")
REPO_PAGES = {p.name for p in ROOT.rglob("*.md") if not {".venv", "site", ".git"} & set(p.relative_to(ROOT).parts)}


def outside_citations(text: str, folder: Path) -> list[str]:
    """What a page cites that the repository does not hold: a path up from the page's folder to
    nothing in the repository, or a Markdown file that is none of its pages (an upper-case name
    is a placeholder: PAGE.md)."""
    targets = {m: (folder / m).resolve() for m in UP_PATH.findall(text)}
    found = [m for m, t in targets.items() if ROOT not in t.parents or not t.exists()]
    found += [n for n in MD_NAME.findall(text) if n not in REPO_PAGES and not n[:-3].isupper()]
    return found


def test_outside_citations_are_found():
    text = "see ../../../outside/notes.md, ../outside/, design-notes.md, [a](../README.md) and write PAGE.md"
    found = ["../../../outside/notes.md", "../outside/", "notes.md", "design-notes.md"]
    assert outside_citations(text, ROOT / "docs") == found


@pytest.mark.parametrize("page", PAGES, ids=PAGE_IDS)
def test_pages_cite_only_what_the_repository_holds(page):
    assert not outside_citations(page.read_text(), page.parent), page


def markdown_table(text: str, header: str) -> dict[str, list[str]]:
    """The first table of a page whose header row starts with ``| header``: first cell -> other cells."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"| {header}"))
    rows = {}
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if not set(cells[0]) <= set("-"):
            rows[cells[0]] = cells[1:]
    return rows


def committed_rows(path: str) -> list[dict]:
    with open(ROOT / path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize(
    "header, figure, column",
    [("alpha (p = 0.2)", "fig2-capacity", "alpha"), ("p (alpha = 0.45)", "fig2-erasure", "erasure")],
)
def test_fig2_medians_are_those_of_the_committed_csv(header, figure, column):
    table = markdown_table((ROOT / "docs" / "results.md").read_text(), f"{header} |")
    rows = committed_rows(f"docs/figures/{figure}.csv")
    points = table[header]
    assert len(points) == len(table["median cost"]) == len({r[column] for r in rows})
    for point, shown in zip(points, table["median cost"]):
        costs = [float(r["mean_cost"]) for r in rows if float(r[column]) == float(point)]
        assert len(costs) == 100, (figure, point)
        assert f"{np.median(costs):.1f}" == shown, (figure, point)


def test_rl_tables_are_those_of_the_committed_baselines():
    rows = committed_rows("docs/baselines/results.csv")

    def row(problem, policy, n_agents):
        # the consensus problem is labelled with its scheduler, e.g. "consensus (MATB-P)"
        return next(
            r
            for r in rows
            if r["problem"].split(" ")[0] == problem and (r["policy"], r["n_agents"]) == (policy, n_agents)
        )

    # the gap table of the results page is that of the comparison (tested against its CSV)
    header = "policy | N = 10 (C = 3) | N = 100 (C = 25) |"
    results = (ROOT / "docs" / "results.md").read_text()
    committed = (ROOT / "docs" / "baselines" / "results.md").read_text()
    assert markdown_table(results, header) == markdown_table(committed, header)
    lb = {n: float(row("scheduling", "LB", n)["mean_cost"]) for n in ("10", "100", "900", "10000")}
    table = markdown_table(results, header)
    for n, cell in zip(lb, table["whittle"]):
        r = row("scheduling", "whittle", n)
        assert cell == f"{float(r['gap_to_lb']):+.2f}% +- {100 * float(r['ci95']) / lb[n]:.2f}%"

    header = "N | C | controller | mean cost | 95% CI | gap to MFE |"
    assert markdown_table(results, header) != {}
    for a, b in zip(results.split(f"| {header}")[1].splitlines(), committed.split(f"| {header}")[1].splitlines()):
        if not a.startswith("|"):
            break
        assert a == b
    mfe, ppo = row("consensus", "mfe", "100"), row("consensus", "ppo-N100", "100")
    consensus = markdown_table((ROOT / "README.md").read_text(), "controller | mean cost | gap to MFE |")
    assert consensus["mean-field equilibrium (MFE)"][0] == f"{float(mfe['mean_cost']):.2f} +- {float(mfe['ci95']):.2f}"
    labels = [k for k in consensus if k.startswith("PPO")]
    assert len(labels) == 1 and consensus[labels[0]][:2] == [
        f"{float(ppo['mean_cost']):.2f} +- {float(ppo['ci95']):.2f}",
        f"+{float(ppo['gap_to_mfe']):.1f}%",
    ]


def _help_flags(command: str) -> set[str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert matbp_main([command, "--help"]) == 0
    return set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", out.getvalue())) - {"--help"}


def _sections(text: str) -> dict[str, str]:
    parts = re.split(r"^## (.+)$", text, flags=re.MULTILINE)
    return dict(zip(parts[1::2], parts[2::2]))


@pytest.mark.parametrize("command", ["bound", "evaluate", "nash", "reproduce", "benchmark"])
def test_cli_reference_documents_exactly_the_flags(command):
    sections = _sections((ROOT / "docs" / "cli.md").read_text())
    section = sections[f"`matbp {command}`"]
    flags = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
    documented = set(flags.findall(section))
    if "network flags" in section:
        documented |= set(flags.findall(sections["Network flags"]))
    assert documented == _help_flags(command)


# The env pages follow Gymnasium's env docs (cartpole) and PettingZoo's (MPE2): the sections live
# in the class docstrings, which the pages include.
ENV_SECTIONS = [
    "Description",
    "Action Space",
    "Observation Space",
    "Rewards",
    "Starting State",
    "Episode End",
    "Arguments",
    "Rendering",
    "Version History",
]
ENV_PAGES = {
    "scheduling.md": "matbp_envs.envs.scheduling_v0:SchedulingEnv",
    "consensus.md": "matbp_envs.envs.consensus_v0:ConsensusEnv",
}


@pytest.mark.parametrize("page", sorted(ENV_PAGES))
def test_env_pages_have_the_standard_sections_and_a_picture(page):
    doc = _docstring(ENV_PAGES[page])
    missing = [s for s in ENV_SECTIONS if s not in _sections(doc)]
    assert not missing, f"{ENV_PAGES[page]} lacks the sections {missing}"
    text = (ROOT / "docs" / "envs" / page).read_text()
    assert f"<!-- begin docstring {ENV_PAGES[page]} -->" in text
    pictures = re.findall(r"!\[[^\]]+\]\(([^)\s]+\.png)\)", text)
    assert pictures and all((ROOT / "docs" / "envs" / p).exists() for p in pictures), pictures


def test_consensus_summary_table_is_pettingzoos_and_agrees_with_the_env():
    table = markdown_table(_docstring("matbp_envs.envs.consensus_v0:"), "Import")
    rows = ["Import", "Actions", "Parallel API", "Manual Control", "Agents", "Agents count", "Action shape"]
    rows += ["Action values", "Observation shape", "Observation values", "State shape", "State values"]
    assert list(table) == rows
    from matbp_envs import consensus_v0

    n_agents = 12
    game = consensus_v0.parallel_env(n_agents=n_agents)  # the paper preset
    agent = game.possible_agents[0]
    n, m, n_types = game.n, game.action_space(agent).shape[0], len(game.network.types)
    assert (n, m, n_types) == (1, 1, 3)

    def preset_shape(row: str) -> tuple:
        # "(n + 2 + n_types,) (paper preset: (6,))": the preset's shape, N written as a factor
        shown = re.search(r"paper preset: (\(.*?,\))", table[row][0])[1]
        return tuple(eval(re.sub(r"(\d) N", r"\1 * N", shown), {"N": n_agents}))  # noqa: S307 (a shape literal)

    assert preset_shape("Action shape") == game.action_space(agent).shape == (m,)
    assert preset_shape("Observation shape") == game.observation_space(agent).shape == (n + 2 + n_types,)
    assert preset_shape("State shape") == game.state_space.shape == (n_agents * (2 * n + 1),)
    assert table["Agents count"][0].startswith("N (`n_agents`, default 100)")
    assert consensus_v0.parallel_env().max_num_agents == 100


def test_the_site_navigation_lists_every_page():
    # mkdocs build --strict fails on a page left out of the nav too; this catches it without MkDocs
    nav = re.findall(r"^\s*- (?:[^:\n]+: )?(\S+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), re.MULTILINE)
    pages = {str(p.relative_to(ROOT / "docs")) for p in PAGES if p.parent != ROOT}
    assert sorted(nav) == sorted(pages)


def test_rllib_install_is_the_same_everywhere():
    # the RL how-to and the RLlib script's docstring give one install: the pyproject `rllib` extra
    line = re.compile(r"pip install -e \"\.\[rllib\]\"")
    script = (ROOT / "train" / "consensus_rllib.py").read_text().split('"""')[1]
    assert line.search((ROOT / "docs" / "rl.md").read_text()) and line.search(script)
    assert re.search(r"^rllib = \[.*ray\[rllib\].*torch", (ROOT / "pyproject.toml").read_text(), re.MULTILINE)


def _script_parser(path: Path) -> argparse.ArgumentParser:
    """The parser a script's ``parse_args`` builds, caught before it parses anything."""
    spec = importlib.util.spec_from_file_location(f"_docs_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    parsers = []

    class Caught(Exception):
        pass

    def catch(self, *args, **kwargs):
        parsers.append(self)
        raise Caught

    with mock.patch.object(argparse.ArgumentParser, "parse_args", catch), contextlib.suppress(Caught):
        module.parse_args([])
    return parsers[0]


@pytest.mark.parametrize("script", sorted((ROOT / "train").glob("*.py")), ids=lambda p: p.name)
def test_train_help_says_every_default(script):
    parser = _script_parser(script)
    flags = [a for a in parser._actions if a.option_strings and a.help != argparse.SUPPRESS and a.dest != "help"]
    assert flags
    unexplained = [a.option_strings[0] for a in flags if not a.help]
    unexplained += [a.option_strings[0] for a in flags if a.default is None and "default" not in a.help]
    assert not unexplained, f"{script.name}: flags whose help does not say their default: {unexplained}"
    text = parser.format_help()
    assert not re.search(r"default: (None|False|\[\])\)", text), text


def test_the_leaderboard_is_that_of_the_committed_results_files(monkeypatch):
    from matbp_envs.evaluation import benchmark as bm

    folder = ROOT / "docs" / "benchmark" / "matbp-bench-v1"
    files = sorted(folder.glob("*.json"))
    results = [(str(f.relative_to(ROOT / "docs")), bm.read_results(f)) for f in files]
    command = "matbp benchmark --leaderboard docs/benchmark/matbp-bench-v1 --out docs/benchmark.md"
    page = (ROOT / "docs" / "benchmark.md").read_text()
    assert page == bm.leaderboard(results, command, "docs/benchmark/matbp-bench-v1") + "\n"
    # a row per built-in scheduler and controller, each on the suite's tasks of its kind (all of
    # them, except a policy that applies to some only, whose other cells read "not run"), and the
    # trained models' rows (sb3:PATH), at least three training seeds per recipe
    from matbp_envs.integrations.artifacts import read_artifact
    from matbp_envs.policies.controllers import CONTROLLERS
    from matbp_envs.policies.entry_points import sb3_path
    from matbp_envs.policies.schedulers import SCHEDULERS

    builtin = [d["policy"] for _, d in results if sb3_path(d["policy"]) is None]
    assert sorted(builtin) == sorted([*SCHEDULERS, *CONTROLLERS])
    suite = bm.load_suite("matbp-bench-v1")
    first_test_seed = min(t.first_seed for t in suite.tasks)
    monkeypatch.chdir(ROOT)  # an sb3 row's model path is relative to the repository
    for _, d in results:
        names = [r["task"] for r in d["tasks"]]
        assert names == [t.name for t in suite.tasks if t.kind == d["kind"] and t.name in names]
        assert not d["quick"] and d["package"]["git_dirty"] is False
        if d["policy"] in bm.REFERENCES.values() or d["policy"] in ("greedy-cost", "zero"):
            assert len(names) == sum(t.kind == d["kind"] for t in suite.tasks)
        path = sb3_path(d["policy"])
        if path is not None:  # a committed model, trained on seeds far below the test seeds
            trained = read_artifact(path)["training"]["args"]
            assert d["policy"].endswith(f"_seed{trained['seed']}.zip"), d["policy"]
            assert trained["seed"] < first_test_seed and trained["eval_seed"] < first_test_seed
            assert d["kind"] == ("scheduling" if read_artifact(path)["problem"] == "scheduling" else "game")
        # every statistic follows from the costs, and an sb3 row's model files are those evaluated
        report = bm.verify_results(d, samples=0)
        assert report.ok, (d["policy"], report.failures)
    for label, members in bm.seed_groups(results):
        if sb3_path(label) is not None:
            assert len(members) >= 3, label
            assert f"| `{label}` | " in page
