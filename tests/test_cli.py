"""The ``matbp`` command line: output contracts and one-line errors with exit status 2."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from matbp_envs.cli import main
from matbp_envs.model import make_network
from matbp_envs.theory.relaxed import relaxed_solution

ROOT = Path(__file__).resolve().parents[1]


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_bound_json_matches_the_solver(capsys):
    code, out, _ = run(capsys, "bound", "--n-agents", "100", "--capacity", "25", "--erasure", "0.2", "--json")
    assert code == 0
    data = json.loads(out)
    sol = relaxed_solution(make_network(100, capacity=25, erasure_prob=0.2))
    assert data["lower_bound"] == pytest.approx(sol.lower_bound)
    assert [t["threshold"] for t in data["types"]] == sol.thresholds.tolist()


def test_evaluate_scheduling_json_contract(capsys):
    code, out, _ = run(capsys, "evaluate", "--n-agents", "12", "--capacity", "3", "--policies",
                       "matbp,whittle,relaxed", "--seeds", "3", "--horizon", "200", "--burn-in", "10", "--json")
    assert code == 0
    data = json.loads(out)
    assert data["lower_bound"] > 0
    assert [r["policy"] for r in data["results"]] == ["matbp", "whittle", "relaxed"]
    for r in data["results"]:
        assert set(r) >= {"policy", "mean_cost", "ci95", "gap_to_bound", "attempts_per_slot"}
        assert r["gap_to_bound"] == pytest.approx(100 * (r["mean_cost"] - data["lower_bound"]) / data["lower_bound"])
    assert data["results"][2]["feasible"] is False


def test_evaluate_consensus_json_contract(capsys):
    code, out, _ = run(capsys, "evaluate", "--env", "consensus", "--n-agents", "30", "--capacity-ratio", "0.45",
                       "--runs", "4", "--horizon", "40", "--x0-mean", "3,0,-3", "--x0-std", "0.5", "--json")
    assert code == 0
    (r,) = json.loads(out)["results"]
    assert set(r) >= {"scheduler", "controller", "median_cost", "q25", "q75", "mean_cost", "ci95"}
    assert r["q25"] <= r["median_cost"] <= r["q75"]


def test_nash_reports_a_decreasing_exploitability(capsys):
    code, out, _ = run(capsys, "nash", "--n-agents", "9,90", "--horizon", "100", "--json")
    assert code == 0
    data = json.loads(out)
    eps = data["epsilon"]
    assert all(a > b for a, b in zip(eps[0], eps[1]))
    code, out, _ = run(capsys, "nash", "--n-agents", "9,90", "--information", "centralised", "--json")
    central = json.loads(out)["epsilon"]
    assert all(a > b for a, b in zip(central[0], central[1]))


@pytest.mark.parametrize("argv, pattern", [
    (["evaluate", "--capacity", "200"], "capacity"),
    (["evaluate", "--policies", "nope"], "unknown scheduler"),
    (["evaluate", "--seeds", "x"], "--seeds"),
    (["evaluate", "--erasure", "1.5"], "erasure_prob"),
    (["bound", "--capacity-ratio", "0"], "capacity_ratio"),
    (["evaluate", "--env", "consensus", "--x0-mean", "a,b"], "--x0-mean"),
    (["reproduce", "fig9", "--out", "/tmp/unused-matbp"], "unknown figure"),
    (["nash", "--n-agents", "1,2"], "n-agents"),
    (["nash", "--capacity", "3"], "unrecognized"),
])
def test_bad_flags_give_one_line_and_status_2(argv, pattern):
    proc = subprocess.run([sys.executable, "-m", "matbp_envs.cli", *argv], capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and re.search(pattern, lines[0]), proc.stderr
    assert "Traceback" not in proc.stderr


def test_readme_test_command_is_what_ci_runs():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    quick = readme.split("## Quickstart", 1)[1]
    blocks = re.findall(r"```bash\n(.*?)\n```", quick, re.S)
    assert len(blocks) >= 2
    test_cmd = blocks[1].split("&&")[-1].strip()
    assert test_cmd.startswith("python -m pytest") and test_cmd in ci


@pytest.mark.parametrize("env_flags", [["--env", "scheduling", "--policies", "matbp,whittle"],
                                       ["--env", "consensus", "--n-agents", "24"]])
def test_evaluate_workers_and_csv_match_the_serial_run(capsys, tmp_path, env_flags):
    base = ["evaluate", *env_flags, "--runs", "4", "--horizon", "60", "--json"]
    if "--n-agents" not in env_flags:
        base += ["--n-agents", "16"]
    _, serial, _ = run(capsys, *base)
    csv_path = tmp_path / "runs.csv"
    code, parallel, _ = run(capsys, *base, "--workers", "2", "--csv", str(csv_path))
    assert code == 0
    assert json.loads(serial)["results"] == json.loads(parallel)["results"]
    lines = csv_path.read_text().strip().splitlines()
    n_policies = len(json.loads(serial)["results"])
    assert len(lines) == 1 + 4 * n_policies and "seed" in lines[0]
