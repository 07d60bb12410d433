"""What a release states about itself agrees: the version in pyproject.toml, the package,
CITATION.cff, the changelog and the env ids' Version History."""

from __future__ import annotations

import inspect
import re
import sys
from pathlib import Path

import pytest

import matbp_envs
from matbp_envs.envs.consensus_v0 import ConsensusEnv
from matbp_envs.envs.scheduling_v0 import SchedulingEnv

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
RELEASE = re.compile(r"^## \[(?P<version>\d+\.\d+\.\d+)\] - (?P<date>\d{4}-\d{2}-\d{2})$", re.MULTILINE)


def changelog_releases() -> list[tuple[str, str]]:
    return [(m["version"], m["date"]) for m in RELEASE.finditer((ROOT / "CHANGELOG.md").read_text())]


def citation_field(name: str) -> str:
    match = re.search(rf"^{name}: \"?([^\"\n]+)\"?$", (ROOT / "CITATION.cff").read_text(), re.MULTILINE)
    assert match, f"CITATION.cff has no top-level {name}"
    return match[1]


def test_pyproject_and_package_state_one_version():
    with open(ROOT / "pyproject.toml", "rb") as fh:
        assert tomllib.load(fh)["project"]["version"] == matbp_envs.__version__


def test_the_changelog_opens_with_this_version():
    text = (ROOT / "CHANGELOG.md").read_text()
    assert text.index("## [Unreleased]") < text.index("## [" + matbp_envs.__version__ + "]")
    releases = changelog_releases()
    assert releases[0][0] == matbp_envs.__version__
    as_tuples = [tuple(int(x) for x in v.split(".")) for v, _ in releases]
    assert as_tuples == sorted(as_tuples, reverse=True), "releases newest first"
    dates = [d for _, d in releases]
    assert dates == sorted(dates, reverse=True)
    assert ("0.1.0", "2026-12-13") in releases


def test_citation_names_this_release_and_the_paper():
    assert citation_field("cff-version") == "1.2.0"
    assert citation_field("version") == matbp_envs.__version__
    assert citation_field("date-released") == changelog_releases()[0][1]
    text = (ROOT / "CITATION.cff").read_text()
    assert "preferred-citation:" in text
    assert 'title: "Large Population Games on Constrained Unreliable Networks"' in text


@pytest.mark.parametrize("env", [SchedulingEnv, ConsensusEnv], ids=["Scheduling-v0", "consensus_v0"])
def test_the_env_pages_record_this_version(env):
    doc = inspect.getdoc(env)
    history = doc[doc.index("## Version History") :]
    assert f"matbp-envs {matbp_envs.__version__}:" in history
    assert "matbp-envs 0.1.0: initial version" in history


def quickstart_commands() -> list[str]:
    quick = (ROOT / "README.md").read_text().split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.*?)\n```", quick, re.S)


def test_ci_runs_the_quickstart_job_from_the_wheel_and_ends_with_the_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    first, second = quickstart_commands()
    job = first.split("&&")[-1].strip()
    assert job.startswith("matbp evaluate ")
    assert f"venv/bin/{job}\n" in ci  # in the venv that holds the wheel alone
    assert "matbp_envs-*.whl" in ci and "python -m build" in ci
    last = [line for line in ci.splitlines() if line.strip() and not line.startswith("#")][-1]
    assert last == second.split("&&")[-1].strip()
