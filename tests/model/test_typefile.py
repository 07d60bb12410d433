"""Types files (TOML [[types]] tables), the per-type erasure probability, and their records."""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from matbp_envs import relaxed_solution
from matbp_envs.cli import main
from matbp_envs.evaluation.store import network_config
from matbp_envs.integrations.artifacts import network_from_dict, network_to_dict, same_network
from matbp_envs.model import (
    AgentType,
    Network,
    make_network,
    paper_types,
    preset_file,
    read_types,
    type_records,
    types_from_records,
)

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[2]
FIELDS = ("A", "B", "C_W", "Q", "R", "x0_mean", "x0_cov", "share", "name")

TWO = """
[[types]]
name = "near"
A = 0.9
count = 10
erasure_prob = 0.05

[[types]]
name = "far"
A = [[1.0, 0.1], [0.0, 0.8]]
B = [0.0, 1.0]
C_W = [[1.0, 0.0], [0.0, 2.0]]
Q = [[1.0, 0.0], [0.0, 1.0]]
x0_mean = [1.0, -1.0]
x0_cov = [[1.0, 0.0], [0.0, 1.0]]
count = 6
erasure_prob = 0.5
"""


def write(tmp_path, text, name="types.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


# --------------------------------------------------------------------------- the network


@pytest.mark.parametrize(
    "value, error, match",
    [
        ((0.1, 0.2), ValueError, r"one number per type \(3\)"),
        ((0.1, 1.0, 0.2), ValueError, r"erasure_prob of type 1 \(A=1\) must be in \[0, 1\), got 1"),
        ((0.1, -0.1, 0.2), ValueError, r"erasure_prob of type 1 \(A=1\)"),
        ((0.1, 0.2, float("nan")), ValueError, r"erasure_prob of type 2 \(A=1.15\) must be finite"),
        ((0.1, "a", 0.2), TypeError, r"erasure_prob of type 1 \(A=1\) must be a real number"),
        ((0.1, True, 0.2), TypeError, r"erasure_prob of type 1"),
        ([[0.1, 0.2, 0.3]], ValueError, r"one number per type"),
        ("0.2", TypeError, r"erasure_prob must be a real number"),
    ],
)
def test_per_type_erasure_is_checked_naming_the_type(value, error, match):
    with pytest.raises(error, match=match):
        make_network(30, capacity=5, erasure_prob=value)


def test_relaxed_finiteness_uses_each_types_p():
    # p rho(A)^2 < 1 per type: 0.8 * 1.15^2 = 1.058 fails for A=1.15, 0.8 * 0.5^2 = 0.2 is fine
    make_network(30, capacity=5, erasure_prob=(0.8, 0.2, 0.2)).check_relaxed_finite()
    with pytest.raises(ValueError, match=r"type 2 \(A=1.15\) has p \* rho\(A\)\^2 = 1.058 >= 1 \(p = 0.8"):
        make_network(30, capacity=5, erasure_prob=(0.2, 0.2, 0.8)).check_relaxed_finite()


def test_store_key_of_one_p_is_unchanged():
    assert network_config(make_network(30, capacity=5, erasure_prob=0.2))["erasure"] == 0.2
    assert network_config(make_network(30, capacity=5, erasure_prob=(0.1, 0.2, 0.4)))["erasure"] == [0.1, 0.2, 0.4]


# --------------------------------------------------------------------------- files


def test_paper_preset_file_is_the_paper_preset():
    ts = read_types(preset_file("paper"))
    assert ts.counts is None and ts.erasure_probs == (0.2, 0.2, 0.2)
    for got, want in zip(ts.types, paper_types(), strict=True):
        for f in FIELDS:
            assert np.array_equal(getattr(got, f), getattr(want, f)), f
    a = make_network(96, capacity=24, agent_types=ts.types, erasure_prob=ts.erasure_probs)
    b = make_network(96, capacity=24, preset="paper", erasure_prob=0.2)
    assert a.counts == b.counts and a.agent_erasure_probs.tolist() == b.agent_erasure_probs.tolist()


def test_the_preset_file_is_package_data():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    globs = config["tool"]["setuptools"]["package-data"]["matbp_envs.model"]
    folder = ROOT / "matbp_envs" / "model"
    assert preset_file("paper") in {p for g in globs for p in folder.glob(g)}


def test_a_file_with_counts_and_matrices(tmp_path):
    ts = read_types(write(tmp_path, TWO))
    assert ts.counts == (10, 6) and ts.n_agents == 16 and ts.erasure_probs == (0.05, 0.5)
    near, far = ts.types
    assert near.name == "near" and near.A.tolist() == [[0.9]] and near.share == pytest.approx(10 / 16)
    assert far.B.tolist() == [[0.0], [1.0]] and far.x0_mean.tolist() == [1.0, -1.0]
    assert far.R.tolist() == [[1.0]]  # the default


def test_shares_or_nothing(tmp_path):
    ts = read_types(write(tmp_path, "[[types]]\nA = 1.0\nshare = 0.25\n[[types]]\nA = 0.5\nshare = 0.75\n"))
    assert [t.share for t in ts.types] == [0.25, 0.75] and ts.counts is None and ts.erasure_probs is None
    ts = read_types(write(tmp_path, "[[types]]\nA = 1.0\n[[types]]\nA = 0.5\n"))
    assert [t.share for t in ts.types] == [0.5, 0.5]


@pytest.mark.parametrize(
    "text, match",
    [
        ('[[types]]\nname = "x"\nA = 1.0\nerasure = 0.1\n', r"type 0 \('x'\): unknown field 'erasure'"),
        ('[[types]]\nname = "x"\nB = 1.0\n', r"type 0 \('x'\): field 'A' is missing"),
        (
            '[[types]]\nA = 1.0\n[[types]]\nname = "y"\nA = [[1.0, 2.0]]\n',
            r"type 1 \('y'\): field 'A': A must be square",
        ),
        ('[[types]]\nname = "x"\nA = 1.0\nC_W = -1.0\n', r"type 0 \('x'\): field 'C_W': C_W must be positive definite"),
        ('[[types]]\nname = "x"\nA = 1.0\nR = 0.0\n', r"field 'R': R must be positive definite"),
        ('[[types]]\nname = "x"\nA = "big"\n', r"type 0 \('x'\): field 'A' must be a number or a list of numbers"),
        ('[[types]]\nname = "x"\nA = true\n', r"field 'A' must be a number"),
        (
            '[[types]]\nname = "x"\nA = 1.0\nerasure_prob = 1.0\n',
            r"type 0 \('x'\): field 'erasure_prob' must be in \[0, 1\)",
        ),
        ('[[types]]\nname = "x"\nA = 1.0\nerasure_prob = "0.1"\n', r"field 'erasure_prob' must be a real number"),
        ('[[types]]\nname = "x"\nA = 1.0\nshare = 0.0\n', r"field 'share' must be in \(0, 1\]"),
        ('[[types]]\nname = "x"\nA = 1.0\ncount = -1\n', r"field 'count' must be >= 0"),
        ('[[types]]\nname = "x"\nA = 1.0\ncount = 1.5\n', r"field 'count' must be an integer"),
        ('[[types]]\nname = "x"\nA = 1.0\ncount = 2\nshare = 1.0\n', r"give share or count, not both"),
        (
            '[[types]]\nA = 1.0\ncount = 2\n[[types]]\nname = "y"\nA = 1.0\n',
            r"type 1 \('y'\): field 'count' is missing",
        ),
        ("[[types]]\nA = 1.0\nerasure_prob = 0.1\n[[types]]\nA = 1.0\n", r"type 1: field 'erasure_prob' is missing"),
        ("[[types]]\nA = 1.0\nshare = 0.5\n[[types]]\nA = 1.0\nshare = 0.4\n", r"shares must sum to 1"),
        ("[[types]]\nA = 1.0\ncount = 0\n", r"counts sum to 0"),
        ("[[types]]\nname = 3\nA = 1.0\n", r"field 'name' must be a string"),
        ("[[types]]\nA = 1.0\nx0_mean = [1.0, 2.0]\n", r"field 'x0_mean': x0_mean must be a finite vector of length 1"),
        ("n_agents = 4\n[[types]]\nA = 1.0\n", r"unknown top-level key 'n_agents'"),
        ("types = 3\n", r"needs one or more \[\[types\]\] tables"),
        ("[[types]\n", r"not valid TOML"),
    ],
)
def test_file_errors_name_the_type_and_the_field(tmp_path, text, match):
    path = write(tmp_path, text)
    with pytest.raises((ValueError, TypeError), match=match) as info:
        read_types(path)
    assert str(info.value).startswith(str(path))
    # the command line: one line on stderr, exit status 2, the same message
    code, out, err = run(["bound", "--types", path])
    assert code == 2 and out == "" and err.count("\n") == 1 and "--types" in err
    assert str(path) in err


def test_a_missing_file(tmp_path):
    with pytest.raises(ValueError, match="cannot read it"):
        read_types(tmp_path / "nope.toml")


def test_records_round_trip():
    net = make_network(16, capacity=4, agent_types=read_types(preset_file()).types, erasure_prob=(0.1, 0.3, 0.05))
    ts = types_from_records(type_records(net))
    back = make_network(ts.n_agents, capacity=4, agent_types=ts.types, counts=ts.counts, erasure_prob=ts.erasure_probs)
    assert back.counts == net.counts and back.erasure_probs == net.erasure_probs
    for a, b in zip(back.types, net.types):
        for f in FIELDS[:-2]:
            assert np.array_equal(getattr(a, f), getattr(b, f))


# --------------------------------------------------------------------------- saved models


def test_artifact_network_records_the_types_file_fields():
    types = (
        AgentType(
            A=[[1.0, 0.1], [0.0, 0.9]],
            B=[[0.0], [0.2]],
            C_W=np.eye(2),
            Q=np.eye(2),
            x0_cov=np.eye(2),
            share=0.6,
            name="a",
        ),
        AgentType(
            A=[[0.5, 0.0], [0.3, 1.1]],
            B=[[0.0], [0.2]],
            C_W=np.eye(2),
            Q=np.eye(2),
            x0_cov=np.eye(2),
            share=0.4,
            name="b",
        ),
    )
    net = make_network(10, capacity=3, agent_types=types, erasure_prob=(0.1, 0.45))
    data = json.loads(json.dumps(network_to_dict(net)))
    assert data["erasure_prob"] == [0.1, 0.45]
    assert [t["erasure_prob"] for t in data["types"]] == [0.1, 0.45]
    assert data["counts"] == [6, 4] and not any("count" in t for t in data["types"])
    back = network_from_dict(data)
    assert back.erasure_prob == (0.1, 0.45) and back.counts == (6, 4)
    assert same_network(network_to_dict(back), data)
    # the type tables with the counts in place of the nominal share are a types file
    ts = types_from_records(
        [{**{k: v for k, v in t.items() if k != "share"}, "count": c} for t, c in zip(data["types"], data["counts"])]
    )
    assert ts.counts == (6, 4) and ts.erasure_probs == (0.1, 0.45)
    # one p for all types: a number, as sidecars always had it
    one = network_to_dict(make_network(10, capacity=3, agent_types=types, erasure_prob=0.2))
    assert one["erasure_prob"] == 0.2 and not same_network(one, data)
    # a sidecar of the earlier schema (no per-type erasure_prob) loads
    for t in one["types"]:
        del t["erasure_prob"]
    assert network_from_dict(one).erasure_prob == 0.2
    # a per-type field that disagrees with the network is refused, naming the type
    data["types"][1]["erasure_prob"] = 0.3
    with pytest.raises(ValueError, match=r"types\[1\] \(b\) has erasure_prob 0.3, but the network's is 0.45"):
        network_from_dict(data)


# --------------------------------------------------------------------------- command line


def test_bound_with_a_types_file(tmp_path):
    text = '[[types]]\nname = "near"\nA = 0.9\ncount = 10\nerasure_prob = 0.05\n'
    path = write(tmp_path, text + '[[types]]\nname = "far"\nA = 1.0\ncount = 6\nerasure_prob = 0.5\n')
    code, out, err = run(["bound", "--types", path, "--capacity", "4", "--json"])
    assert code == 0, err
    data = json.loads(out)
    assert data["network"] == "N=16 (10 x near, 6 x far), C=4, p=(0.05, 0.5)"
    assert [t["erasure_prob"] for t in data["types"]] == [0.05, 0.5]
    ts = read_types(path)
    net = Network(types=ts.types, counts=ts.counts, capacity=4, erasure_prob=ts.erasure_probs)
    assert data["lower_bound"] == relaxed_solution(net).lower_bound
    # --erasure overrides the file's links; the counts fix N, so another --n-agents is refused
    code, out, _ = run(["bound", "--types", path, "--capacity", "4", "--erasure", "0.3", "--json"])
    assert code == 0 and json.loads(out)["network"].endswith("p=0.3")
    code, out, err = run(["bound", "--types", path, "--capacity", "4", "--n-agents", "20"])
    assert code == 2 and "--n-agents 20" in err and "N = 16" in err and err.count("\n") == 1
    code, _, _ = run(["bound", "--types", path, "--capacity", "4", "--n-agents", "16"])
    assert code == 0


@pytest.mark.parametrize(
    "argv, match",
    [
        (["bound", "--erasure", "0.1,0.2"], r"--erasure takes one value for every type or one per type \(3: A=0.5"),
        (["bound", "--erasure", "0.1,1.2,0.3"], r"argument --erasure: expected a number in \[0, 1\), got 1.2"),
        (["bound", "--erasure", "0.1,,0.3"], r"argument --erasure: expected a number"),
        (["bound", "--preset", "paper", "--types", str(preset_file())], r"not allowed with argument --preset"),
        (["nash", "--erasure", "0.1,0.2", "--n-agents", "9,30"], r"--erasure takes one value"),
        (["bound", "--erasure", "0.2,0.2,0.9"], r"type 2 \(A=1.15\) has p \* rho\(A\)\^2"),
    ],
)
def test_erasure_flag_errors(argv, match):
    code, out, err = run(argv)
    assert code == 2 and err.count("\n") == 1, err
    assert re.search(match, err), err


def test_evaluate_and_nash_take_per_type_links(tmp_path):
    code, out, err = run(
        [
            "evaluate",
            "--n-agents",
            "24",
            "--capacity",
            "6",
            "--erasure",
            "0.1,0.2,0.4",
            "--policies",
            "whittle",
            "--seeds",
            "2",
            "--horizon",
            "50",
            "--burn-in",
            "0",
            "--json",
        ]
    )
    assert code == 0, err
    assert json.loads(out)["network"].endswith("p=(0.1, 0.2, 0.4)")
    code, out, err = run(
        [
            "nash",
            "--types",
            preset_file(),
            "--erasure",
            "0.1,0.2,0.4",
            "--n-agents",
            "9,30",
            "--horizon",
            "30",
            "--json",
        ]
    )
    assert code == 0, err
    het = json.loads(out)["epsilon"]
    code, out, _ = run(["nash", "--n-agents", "9,30", "--horizon", "30", "--json"])
    assert het != json.loads(out)["epsilon"]


def test_nash_takes_one_p_per_file_type_when_a_count_is_zero(tmp_path):
    """A type with count 0 leaves the game, but --erasure still takes one p per type of the file:
    the result is the file without that type and its p."""
    near = '[[types]]\nname = "near"\nA = 0.5\ncount = 10\nerasure_prob = 0.1\n'
    mid = '[[types]]\nname = "mid"\nA = 1.0\ncount = 0\nerasure_prob = 0.3\n'
    far = '[[types]]\nname = "far"\nA = 1.1\ncount = 6\nerasure_prob = 0.4\n'
    three, two = write(tmp_path, near + mid + far, "three.toml"), write(tmp_path, near + far, "two.toml")
    flags = ["--n-agents", "16,32", "--horizon", "30", "--information", "decoder", "--json"]
    want = run(["nash", "--types", two, "--erasure", "0.2,0.35", *flags])
    assert want[0] == 0, want[2]
    got = run(["nash", "--types", three, "--erasure", "0.2,0.9,0.35", *flags])
    assert got[0] == 0, got[2]
    assert json.loads(got[1]) == json.loads(want[1])
    # the file's own links: the same as the two-type file's
    assert run(["nash", "--types", three, *flags])[1] == run(["nash", "--types", two, *flags])[1]
    code, _, err = run(["nash", "--types", three, "--erasure", "0.2,0.35", *flags])
    assert code == 2 and "one per type (3: near, mid, far)" in err, err


def _one_line_types_error(tmp_path, path) -> str:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["bound", "--types", str(path)])
    text = err.getvalue()
    assert code == 2 and len(text.splitlines()) == 1 and "Traceback" not in text, text
    assert str(path) in text, text
    return text


def test_a_deeply_nested_types_file_is_one_line(tmp_path):
    for depth in (40, 900, 3000):
        path = write(tmp_path, "[[types]]\nA = " + "[" * depth + "1" + "]" * depth + "\n", f"deep{depth}.toml")
        with pytest.raises(ValueError, match=re.escape(str(path))):
            read_types(path)
        _one_line_types_error(tmp_path, path)


@pytest.mark.parametrize("encoding", ["utf-16", "utf-32"])
def test_a_types_file_that_is_not_utf8_is_named(tmp_path, encoding):
    path = tmp_path / "wide.toml"
    path.write_bytes("[[types]]\nA = 0.5\n".encode(encoding))
    assert "UTF-8" in _one_line_types_error(tmp_path, path)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(256)))
    assert "UTF-8" in _one_line_types_error(tmp_path, binary)


def test_a_huge_A_names_the_file_the_type_and_the_field(tmp_path):
    path = write(tmp_path, '[[types]]\nname = "wild"\nA = 1e300\n')
    text = _one_line_types_error(tmp_path, path)
    assert "type 0 ('wild')" in text and "field 'A'" in text and "rho(A)" in text
    path = write(tmp_path, "[[types]]\nA = [[0.0, 1e300], [1e300, 0.0]]\nB = [1.0, 1.0]\n", "rotation.toml")
    assert "rho(A)" in _one_line_types_error(tmp_path, path)
    net = make_network(4, agent_types=(AgentType(A=1e300),), erasure_prob=0.2)
    with pytest.raises(ValueError, match=r"type 0 \(A=1e\+300\) has p \* rho\(A\)\^2 = inf"):
        net.check_relaxed_finite()  # not an OverflowError without a word


def test_a_matrix_A_needs_its_B(tmp_path):
    path = write(tmp_path, "[[types]]\nA = [[1.0, 0.1], [0.0, 0.5]]\n")
    text = _one_line_types_error(tmp_path, path)
    assert "field 'B'" in text and "B is required" in text and "2 x 2" in text
    with pytest.raises(ValueError, match="B is required"):
        AgentType(A=np.eye(3))
    doc = (ROOT / "docs" / "cli.md").read_text()
    line = next(x for x in doc.splitlines() if x.startswith("B = "))
    assert "scalar A only" in line  # the docs say when B may be left out
    assert AgentType(A=0.5).B.tolist() == [[1.0]]  # the default that the docs promise
