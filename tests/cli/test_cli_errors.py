"""Every ``matbp`` failure is one line on stderr and exit status 2, found before the work starts,
leaving nothing behind; ``--json`` prints strict JSON. The training scripts share the checks."""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import io
import json
import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from matbp_envs.cli import main
from matbp_envs.cli.args import MAX_AGENTS, MAX_SLOTS, SEED_MAX, TRAIN_SEED_MAX
from matbp_envs.evaluation import harness, reproduce

ROOT = Path(__file__).resolve().parents[2]
HAS_PROC = os.path.isdir("/proc/self")  # Linux: nobody, root included, can create files in /proc


def run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def strict_json(text: str):
    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def assert_one_line_error(code, out, err, *patterns):
    assert code == 2, (code, out, err)
    assert out == "" and err.endswith("\n") and len(err.splitlines()) == 1, err
    assert "error" in err and "Traceback" not in err
    for pattern in patterns:
        assert pattern in err, err


def files_under(root: Path) -> set:
    return {p.relative_to(root) for p in root.rglob("*")}


@contextlib.contextmanager
def without_ray():
    """``ray`` looks not installed, whether or not it is."""
    real = importlib.util.find_spec
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(
            importlib.util,
            "find_spec",
            lambda name, *a, **k: None if name.split(".")[0] == "ray" else real(name, *a, **k),
        )
        yield


@contextlib.contextmanager
def stub_figures(calls: list):
    """Figures that only record that they ran (the checks before them are under test)."""
    with pytest.MonkeyPatch.context() as mp:
        for name in list(reproduce.FIGURES):
            mp.setitem(reproduce.FIGURES, name, lambda out, cfg, name=name: calls.append(name) or name)
        yield


# ---------------------------------------------------------------------------------------------
# random argument vectors


NAMES = [
    "matbp",
    "whittle",
    "relaxed",
    "round-robin",
    "random",
    "greedy-age",
    "greedy-cost",
    "matbp-wc",
    "matbp,whittle",
    "mfe",
    "zero",
    "sb3:/nonexistent/model.zip",
    "sb3:",
    "nope",
    "fig1",
    "fig2-capacity",
    "fig2-erasure",
    "all",
    "fig9",
    "paper",
    "loky",
    "ray",
    "threading",
    "decoder",
    "full",
    "centralised",
    "scheduling",
    "consensus",
    "none",
]
SMALL = st.integers(-3, 12).map(str)
NUMBERS = st.one_of(
    SMALL,
    st.sampled_from([2**31, 2**32 - 1, 2**32, 2**53, 2**63 - 1, 2**63, 2**64, 10**21, 10**400]).map(str),
    st.integers(MAX_AGENTS + 1, 2**80).map(str),
    st.sampled_from(
        [
            "1e9",
            "1e21",
            "1e400",
            "-1e3",
            "2.5",
            "1e-3",
            "1.0",
            "2e1",
            "nan",
            "inf",
            "-inf",
            "0x10",
            "1_0",
            " 7 ",
            "9" * 5000,
            "1e999999999",
        ]
    ),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
)
LISTS = st.lists(st.one_of(SMALL, st.sampled_from(["1e21", "2.5", "x", "nan", "", str(2**64)])), max_size=4).map(
    ",".join
)
TEXT = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=8)
PLAUSIBLE = st.sampled_from(
    ["0", "1", "2", "3", "5", "8", "0.1", "0.3", "0.45", "0.9", "0.99", "3,0,-3", "1,2", "2,3,12", "0.5"]
)
VALUES = st.one_of(PLAUSIBLE, PLAUSIBLE, st.sampled_from(NAMES), SMALL, NUMBERS, LISTS, TEXT)  # valid ones too
# valid worker counts > 1 start processes: only the cheap and the wrong ones
WORKERS = st.sampled_from(["1", "0", "-1", "2.5", "1e9", "257", str(2**64), "x", ""])
PATH_KINDS = ["fresh", "nested", "missing-parent", "under-file", "directory", "empty"] + (["proc"] if HAS_PROC else [])

NETWORK = ["--preset", "--n-agents", "--capacity", "--capacity-ratio", "--erasure"]
EVALUATE = NETWORK + [
    "--env",
    "--scheduler",
    "--controller",
    "--x0-mean",
    "--x0-std",
    "--policies",
    "--paired-to",
    "--seeds",
    "--runs",
    "--seed",
    "--horizon",
    "--burn-in",
    "--workers",
    "--csv",
    "--bogus",
]
# (base argv with tiny budgets, flags taking a value, switches)
COMMANDS = {
    "bound": (["bound", "--n-agents", "12"], NETWORK + ["--bogus"], ["--json"]),
    "scheduling": (
        ["evaluate", "--n-agents", "12", "--seeds", "2", "--horizon", "3", "--burn-in", "0", "--policies", "matbp"],
        EVALUATE,
        ["--json"],
    ),
    "consensus": (
        ["evaluate", "--env", "consensus", "--n-agents", "12", "--runs", "2", "--horizon", "3"],
        EVALUATE,
        ["--json"],
    ),
    "nash": (
        ["nash", "--n-agents", "4,6", "--horizon", "3"],
        ["--preset", "--n-agents", "--ns", "--capacity-ratio", "--erasure", "--horizon", "--information", "--capacity"],
        ["--json"],
    ),
    "reproduce": (
        ["reproduce", "fig1", "--quick", "--no-progress", "--out", ("path", "fresh")],
        ["NAME", "--out", "--seeds", "--workers", "--backend"],
        ["--quick", "--no-progress"],
    ),
}


@st.composite
def argument_vectors(draw):
    command = draw(st.sampled_from(sorted(COMMANDS)))
    base, flags, switches = COMMANDS[command]
    argv = list(base)
    for _ in range(draw(st.integers(0, 3))):
        flag = draw(st.sampled_from(flags + switches))
        if flag in switches:
            argv.append(flag)
            continue
        if flag in ("--csv", "--out"):
            value = ("path", draw(st.sampled_from(PATH_KINDS)))
        elif flag == "--workers":
            value = draw(WORKERS)
        else:
            value = draw(VALUES)
        if flag == "NAME":
            argv[1] = value
        elif draw(st.booleans()):
            argv += [f"{flag}={value}"] if isinstance(value, str) else [flag, value]
        else:
            argv += [flag, value]
    return argv


def resolve_paths(argv, root: Path) -> list[str]:
    """Path placeholders as paths under ``root`` (never the working directory)."""
    (root / "a-file").write_text("x")
    (root / "a-dir").mkdir()
    where = {
        "fresh": root / "new",
        "nested": root / "new2" / "deeper",
        "missing-parent": root / "none" / "x.csv",
        "under-file": root / "a-file" / "x",
        "directory": root / "a-dir",
        "empty": "",
        "proc": "/proc/matbp-nowhere/x",
    }
    return [str(where[a[1]]) if isinstance(a, tuple) else a for a in argv]


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(argv=argument_vectors())
def test_random_flags_end_in_success_or_one_line_and_status_2(argv):
    calls = []
    with tempfile.TemporaryDirectory() as tmp, pytest.MonkeyPatch.context() as mp, stub_figures(calls):
        root = Path(tmp)
        argv = resolve_paths(argv, root)
        mp.chdir(root)  # relative paths land in the temporary directory
        before = files_under(root)
        code, out, err = run(argv)
        event(f"{argv[0]}: exit {code}")
        if code == 2:
            assert_one_line_error(code, out, err)
            assert files_under(root) == before  # nothing written, not even an empty CSV or folder
            assert not calls  # the figures never started
        else:
            assert code == 0, (argv, code, err)
            if "--json" in argv:
                strict_json(out)
            if argv[0] == "reproduce":
                assert calls


# ---------------------------------------------------------------------------------------------
# the cases one by one


def test_evaluate_csv_into_a_missing_directory_fails_before_the_evaluation(monkeypatch):
    ran = []
    monkeypatch.setattr(harness, "evaluate_scheduling", lambda *a, **k: ran.append(1))
    code, out, err = run(
        ["evaluate", "--n-agents", "12", "--seeds", "2", "--horizon", "5", "--csv", "/nonexistent/x.csv"]
    )
    assert_one_line_error(code, out, err, "--csv /nonexistent/x.csv", "no directory /nonexistent")
    assert not ran


def test_evaluate_csv_is_whole_or_absent(tmp_path, monkeypatch):
    target = tmp_path / "runs.csv"
    target.write_text("kept\n")

    def disk_full(self, rows):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(csv.DictWriter, "writerows", disk_full)
    code, out, err = run(
        [
            "evaluate",
            "--n-agents",
            "6",
            "--seeds",
            "2",
            "--horizon",
            "3",
            "--burn-in",
            "0",
            "--policies",
            "matbp",
            "--csv",
            target,
        ]
    )
    assert_one_line_error(code, out, err, "No space left on device")
    assert target.read_text() == "kept\n" and sorted(p.name for p in tmp_path.iterdir()) == ["runs.csv"]


@pytest.mark.parametrize("kind", ["under-file", "existing-file"] + (["proc"] if HAS_PROC else []))
def test_reproduce_out_where_nothing_can_be_written(tmp_path, kind):
    (tmp_path / "a-file").write_text("x")
    out_dir = {
        "under-file": tmp_path / "a-file" / "out",
        "existing-file": tmp_path / "a-file",
        "proc": Path("/proc/matbp-nowhere/out"),
    }[kind]
    calls = []
    with stub_figures(calls):
        code, out, err = run(["reproduce", "fig1", "--quick", "--no-progress", "--out", out_dir])
    assert_one_line_error(code, out, err, f"--out {out_dir}")
    assert not calls and sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def test_reproduce_ray_backend_without_ray_writes_nothing(tmp_path):
    calls = []
    with without_ray(), stub_figures(calls):
        code, out, err = run(
            ["reproduce", "fig1", "--quick", "--no-progress", "--backend", "ray", "--out", tmp_path / "out"]
        )
    assert_one_line_error(code, out, err, "--parallel-backend ray needs ray", "pip install 'matbp-envs[ray]'")
    assert not calls and not (tmp_path / "out").exists()


@pytest.mark.parametrize("value", ["1e21", str(10**21), str(MAX_AGENTS + 1), "1e999999999", "9" * 5000])
def test_bound_with_too_many_agents(value):
    code, out, err = run(["bound", "--n-agents", value])
    assert_one_line_error(code, out, err, "--n-agents", f"[1, {MAX_AGENTS}]")
    assert len(err) < 200  # the value is shortened, not echoed whole


def test_integers_written_as_decimals_mean_those_integers():
    # 1.2e2 is 120 agents exactly: the same output as 120
    assert run(["bound", "--n-agents", "1.2e2", "--json"]) == run(["bound", "--n-agents", "120", "--json"])
    assert_one_line_error(*run(["bound", "--n-agents", "12.5"]), "--n-agents", "'12.5'")


@pytest.mark.parametrize(
    "argv, pattern",
    [
        (["--seed", str(2**64)], "[0, 2**63 - 1]"),
        (["--seed", str(2**63)], "[0, 2**63 - 1]"),
        (["--seed", str(2**63 - 1), "--seeds", "2"], "runs past the largest seed 2**63 - 1"),
        (["--seed", "-1"], "--seed"),
    ],
)
def test_seeds_beyond_int64(argv, pattern):
    code, out, err = run(["evaluate", "--n-agents", "6", "--horizon", "3", "--policies", "matbp", *argv])
    assert_one_line_error(code, out, err, pattern)


def test_the_largest_seeds_run_and_are_the_seeds_asked_for(tmp_path):
    first = SEED_MAX - 1
    code, out, err = run(
        [
            "evaluate",
            "--n-agents",
            "6",
            "--seeds",
            "2",
            "--seed",
            first,
            "--horizon",
            "3",
            "--burn-in",
            "0",
            "--policies",
            "matbp",
            "--csv",
            tmp_path / "runs.csv",
        ]
    )
    assert code == 0, err
    rows = (tmp_path / "runs.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[1]) for r in rows] == [SEED_MAX - 1, SEED_MAX]


def test_nash_with_one_n_prints_strict_json_and_no_slope():
    code, out, err = run(["nash", "--n-agents", "9", "--horizon", "40", "--json"])
    assert code == 0, err
    one = strict_json(out)
    assert one["slopes"] == [None, None, None] and one["slope_max"] is None
    # the exploitability at N = 9 does not depend on the other N's asked for
    two = strict_json(run(["nash", "--n-agents", "9,30", "--horizon", "40", "--json"])[1])
    assert one["epsilon"][0] == two["epsilon"][0] and all(isinstance(s, float) for s in two["slopes"])
    code, text, err = run(["nash", "--n-agents", "9", "--horizon", "40"])
    assert code == 0 and "nan" not in text.lower() and "no decay slope" in text and "N^" not in text


@pytest.mark.parametrize("ns", ["9,9", "9,30,9"])
def test_nash_with_a_repeated_n(ns):
    assert_one_line_error(*run(["nash", "--n-agents", ns, "--horizon", "40"]), "--n-agents", "9 twice")


@pytest.mark.parametrize(
    "argv",
    [
        ["evaluate", "--env", "consensus", "--horizon", "1e9"],
        ["evaluate", "--env", "consensus", "--horizon", str(MAX_SLOTS), "--burn-in", "1"],
        ["nash", "--horizon", "1e9"],
    ],
)
def test_a_game_horizon_beyond_the_limit_is_refused_at_once(argv):
    code, out, err = run(argv)
    assert_one_line_error(code, out, err, str(MAX_SLOTS))


def test_the_mfe_controller_limit_is_checked_before_the_precompute(monkeypatch):
    from matbp_envs.policies import controllers

    solved = []
    monkeypatch.setattr(controllers, "MFE_MAX_VALUES", 300)  # 99 slots of the paper's 3 types
    monkeypatch.setattr(controllers, "mean_field_equilibrium", lambda *a, **k: solved.append(1))
    code, out, err = run(
        ["evaluate", "--env", "consensus", "--n-agents", "12", "--runs", "2", "--horizon", "95", "--burn-in", "5"]
    )
    assert_one_line_error(code, out, err, "horizon = 100", "at most 99 slots")
    assert not solved


def test_evaluate_too_many_agent_runs_at_once():
    code, out, err = run(["evaluate", "--n-agents", str(MAX_AGENTS), "--seeds", "11", "--horizon", "3"])
    assert_one_line_error(code, out, err, "--seeds 11 x --n-agents")


def test_evaluate_sb3_policy_without_stable_baselines3(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a, **k: None if name == "stable_baselines3" else real(name, *a, **k)
    )
    code, out, err = run(["evaluate", "--policies", "matbp,sb3:model.zip", "--horizon", "3"])
    assert_one_line_error(code, out, err, "--policies sb3:PATH needs stable-baselines3")


# ---------------------------------------------------------------------------------------------
# the training scripts share the argument types: their parse_args, in this process


def script(path: str):
    spec = importlib.util.spec_from_file_location(Path(path).stem, ROOT / path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    "path, argv, pattern",
    [
        ("train/scheduling_ppo.py", ["--seed", str(TRAIN_SEED_MAX + 1)], "[0, 2**32 - 1]"),
        ("train/scheduling_ppo.py", ["--n-agents", "1e21"], "--n-agents"),
        ("train/scheduling_ppo.py", ["--eval-seed", str(SEED_MAX)], "runs past the largest seed"),
        ("train/scheduling_ppo.py", ["--out", "{file}/model"], "is a file, not a directory"),
        ("train/consensus_ppo.py", ["--seed", str(2**64)], "--seed"),
        ("train/consensus_ppo.py", ["--horizon", "1e9"], str(MAX_SLOTS)),
        ("train/consensus_ppo.py", ["--checkpoint-dir", "{file}/ckpt"], "--checkpoint-dir"),
        ("train/consensus_rllib.py", ["--seed", str(TRAIN_SEED_MAX + 1)], "[0, 2**32 - 1]"),
        ("train/scheduling_ppo.py", ["--types", "{file}"], "not valid TOML"),
        ("train/consensus_ppo.py", ["--erasure", "0.1,2"], "argument --erasure: expected a number in [0, 1), got 2"),
        ("train/consensus_rllib.py", ["--types", "{file}"], "argument --types"),
        ("baselines/compare.py", ["--out", "{file}/out", "--no-plot"], "--out"),
        ("baselines/compare.py", ["--eval-seed", "1e30", "--no-plot"], "--eval-seed"),
    ],
)
def test_script_argument_errors_are_one_line(path, argv, pattern, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    argv = [a.replace("{file}", str(tmp_path / "file")) for a in argv]
    module = script(path)
    with pytest.raises(SystemExit) as exc:
        module.parse_args(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and pattern in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


# ---------------------------------------------------------------------------------------------
# the reader going away, and help


@pytest.mark.parametrize("argv", [["bound", "--json"], ["nash", "--n-agents", "9,30", "--horizon", "30"]])
def test_a_closed_pipe_is_no_traceback(argv):
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    proc = subprocess.Popen(
        [sys.executable, "-m", "matbp_envs.cli", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        cwd=ROOT,
    )
    proc.stdout.close()  # as `| head` does once it has its lines
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 1 and err == ""


def test_help_returns_status_0():
    code, out, err = run(["nash", "--help"])
    assert code == 0 and "--n-agents" in out and err == ""


@pytest.mark.parametrize(
    "argv,flag",
    [
        (["--env", "scheduling", "--controller", "zero"], "--controller"),
        (["--env", "scheduling", "--x0-mean", "5"], "--x0-mean"),
        (["--x0-std", "1"], "--x0-std"),
        (["--env", "scheduling", "--scheduler", "nosuch"], "--scheduler"),
        (["--env", "consensus", "--policies", "whittle"], "--policies"),
        (["--env", "consensus", "--paired-to", "matbp"], "--paired-to"),
    ],
)
def test_evaluate_refuses_flags_of_the_other_env(argv, flag):
    code, out, err = run(["evaluate", "--n-agents", "6", "--seeds", "2", "--horizon", "3", *argv])
    assert_one_line_error(code, out, err, flag, "applies to --env")


def test_evaluate_help_shows_the_defaults_of_the_env_flags():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["evaluate", "--help"]) == 0
    text = " ".join(out.getvalue().split())
    assert "(default: matbp)" in text and "(default: mfe)" in text
    assert "matbp,matbp-wc,whittle" in text.replace("- ", "-")


def test_a_types_file_cannot_exceed_the_agent_limit(tmp_path):
    path = tmp_path / "many.toml"
    path.write_text(f"[[types]]\nA = 0.5\ncount = {MAX_AGENTS}\n\n[[types]]\nA = 1.0\ncount = 1\n")
    for cmd in (["bound"], ["evaluate", "--seeds", "1", "--horizon", "1"]):
        code, out, err = run([*cmd, "--types", path])
        assert_one_line_error(code, out, err, str(MAX_AGENTS + 1), "limit")
    path.write_text(f"[[types]]\nA = 0.5\ncount = {MAX_AGENTS - 1}\n\n[[types]]\nA = 1.0\ncount = 1\n")
    code, out, err = run(["bound", "--types", path, "--json"])
    assert code == 0 and json.loads(out)["types"][0]["agents"] == MAX_AGENTS - 1


def test_per_type_lists_keep_their_order(tmp_path):
    types = tmp_path / "three.toml"
    types.write_text(
        '[[types]]\nname = "a"\nA = 0.5\ncount = 3\n\n'
        '[[types]]\nname = "b"\nA = 1.0\ncount = 5\n\n'
        '[[types]]\nname = "c"\nA = 1.15\ncount = 4\n'
    )
    code, out, _ = run(["bound", "--types", types, "--erasure", "0.4,0.1,0.2", "--json"])
    got = [(t["type"], t["agents"], t["erasure_prob"]) for t in json.loads(out)["types"]]
    assert code == 0 and got == [("a", 3, 0.4), ("b", 5, 0.1), ("c", 4, 0.2)]
    code, out, _ = run(["bound", "--types", types, "--erasure", "0.4,0.1,0.2", "--n-agents", "12", "--json"])
    assert code == 0 and json.loads(out)["network"].startswith("N=12")
    for argv, pattern in (
        (["--n-agents", "13"], "--n-agents 13"),
        (["--erasure", "0.1,0.2"], "3: a, b, c"),
        (["--erasure", "0.1,0.2,0.3,0.4"], "got 4 values"),
    ):
        assert_one_line_error(*run(["bound", "--types", types, *argv]), pattern)
    code, out, _ = run(["bound", "--erasure", "0.3,0.05,0.15", "--n-agents", "12", "--json"])
    assert code == 0 and [t["erasure_prob"] for t in json.loads(out)["types"]] == [0.3, 0.05, 0.15]


def test_per_type_initial_states_keep_their_order(monkeypatch):
    import warnings

    from matbp_envs.evaluation.harness import simulate_consensus
    from matbp_envs.model import make_network

    monkeypatch.setenv("MATBP_CORE", "numpy")
    argv = ["evaluate", "--env", "consensus", "--n-agents", "9", "--capacity", "2", "--seeds", "2", "--horizon", "5"]
    code, out, err = run([*argv, "--x0-mean", "5,0,-5", "--x0-std", "0.1,1,3", "--json"])
    assert code == 0, err
    got = strict_json(out)["results"][0]["mean_cost"]
    net = make_network(n_agents=9, capacity=2, erasure_prob=0.2)  # the paper's types, in their order
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ordered, flipped = (
            simulate_consensus(net, "matbp", "mfe", [0, 1], 5, x0_mean=m, x0_std=s).mean_cost.mean()
            for m, s in (([5.0, 0.0, -5.0], [0.1, 1.0, 3.0]), ([-5.0, 0.0, 5.0], [3.0, 1.0, 0.1]))
        )
    assert got == ordered and abs(ordered - flipped) > 1.0


def test_evaluate_reports_a_finite_ci_for_huge_costs(tmp_path):
    types = tmp_path / "unstable.toml"
    types.write_text("[[types]]\nA = 2.2\n")  # zero control: the cost grows to about 1e199
    code, out, err = run(
        ["evaluate", "--env", "consensus", "--types", types, "--n-agents", "4", "--controller", "zero"]
        + ["--seeds", "3", "--horizon", "1000", "--json"]
    )
    assert code == 0, err
    result = strict_json(out)["results"][0]
    assert result["mean_cost"] > 1e190 and result["ci95"] is not None and 0 < result["ci95"] < result["mean_cost"]


@pytest.mark.parametrize("command", ["nash", "evaluate"])
@pytest.mark.parametrize(
    "marginal",
    [
        "[[types]]\nA = 1.0\n",
        # a Jordan block at 1: LAPACK's QZ reordering itself fails on the pencil
        "[[types]]\nA = [[1.0, 1.0], [0.0, 1.0]]\nB = [0.0, 1.0]\n",
    ],
    ids=["A=1", "jordan"],
)
def test_a_game_without_a_stationary_mfe_says_what_to_change(tmp_path, command, marginal):
    types = tmp_path / "marginal.toml"
    types.write_text(marginal)  # marginally stable types: the stacked form fails
    argv = ["--n-agents", "9,30", "--horizon", "20"] if command == "nash" else ["--env", "consensus"]
    if command == "evaluate":
        argv += ["--n-agents", "4", "--seeds", "2", "--horizon", "5"]
    code, out, err = run([command, "--types", types, *argv])
    assert_one_line_error(code, out, err, "--types")
    assert "tail=" not in err and "truncate" not in err
    assert "Reordering" not in err and "Schur" not in err  # LAPACK's words name nothing the user gave


def test_a_matrix_type_without_a_dare_solution_says_what_to_change(tmp_path):
    types = tmp_path / "unobserved.toml"
    types.write_text(  # A = I with Q = 0: the unit modes go unobserved, the DARE has no solution
        "[[types]]\nA = [[1.0, 0.0], [0.0, 1.0]]\nB = [[1.0, 0.0], [0.0, 1.0]]\nR = [[1.0, 0.0], [0.0, 1.0]]\nQ = 0\n"
    )
    code, out, err = run(["nash", "--types", types, "--n-agents", "9,30", "--horizon", "20"])
    assert_one_line_error(code, out, err, "positive definite Q", "--types")
    assert "Failed to find" not in err  # SciPy's words name nothing the user gave
