"""The ``matbp`` command line: output contracts and one-line errors with exit status 2."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from matbp_envs import make_network, relaxed_solution
from matbp_envs.cli import main

ROOT = Path(__file__).resolve().parents[2]


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def paper_direct_tables(p, K=60, terms=300):
    """c(0..K) and S(0..K) of the three paper types from the defining sums (p: one for all or one
    per type).

    w(tau) = sum_{l<tau} A^(2l) C_W, c = tau w, S(k) = sum_{t<k} c(t) + sum_{j<terms} p^j c(k+j);
    the truncated tail is below (p A^2)^terms <= 0.53^300 relative.
    """
    out = []
    for A, q in zip((0.5, 1.0, 1.15), np.broadcast_to(p, 3)):
        c = np.zeros(K + terms + 1)
        w = 0.0
        for tau in range(1, c.size):
            w += 5.0 * A ** (2 * (tau - 1))
            c[tau] = tau * w
        prefix = np.concatenate(([0.0], np.cumsum(c)))
        pw = q ** np.arange(terms)
        out.append((c, np.array([prefix[k] + pw @ c[k : k + terms] for k in range(K + 1)])))
    return out


def brute_force_bound(counts, C, p):
    """LB, lam*, thresholds, boundary probabilities, rates and costs, without the solver (p: one
    for every type or one per type; each type's a = 1/(1-p) and rates use its own p).

    The dual g(lam) = (1/N)[sum_i N_i min_k J_i(k; lam) - lam C] is concave and piecewise
    linear, so its maximum sits at a crossing of two lines J_i(k; .) = J_i(k'; .): evaluate g
    at every crossing. At lam* a type whose minimiser is unique uses it (eta = 1); a type with
    two minimisers k < k+1 attempts w.p. eta at tau = k, eta fixed by sum_i N_i rate_i = C with
    the renewal rate 1 / ((1-p)(k + 1 + (1 - eta(1-p))/(1-p))).
    """
    ps = [float(q) for q in np.broadcast_to(p, 3)]
    aa = [1.0 / (1.0 - q) for q in ps]
    tables = paper_direct_tables(ps)
    K = tables[0][1].size - 1
    ks = np.arange(K + 1)
    i, j = np.triu_indices(K + 1, 1)
    lams = np.unique(
        np.concatenate([[0.0]] + [(S[j] * (i + a) - S[i] * (j + a)) / (a * (j - i)) for (_, S), a in zip(tables, aa)])
    )
    lams = lams[lams >= 0]
    N = sum(counts)
    g = -lams * C
    for (_, S), n, a in zip(tables, counts, aa):
        g = g + n * ((S[None, :] + lams[:, None] * a) / (ks[None, :] + a)).min(axis=1)
    g /= N
    lam = lams[np.argmax(g)]
    kappa, eta, rate, cost, mixing = [], [], [], [], None
    for t, (c, S) in enumerate(tables):
        a = aa[t]
        J = (S + lam * a) / (ks + a)
        best = np.flatnonzero(J <= J.min() * (1 + 1e-12))
        assert best.max() < K - 5 and best.size <= 2
        kappa.append(int(best[0]))
        if best.size == 2:
            mixing = t
        eta.append(1.0)
    rate = [1.0 / (1.0 + k * (1.0 - p)) for k, p in zip(kappa, ps)]
    if mixing is not None:
        k, p, a = kappa[mixing], ps[mixing], aa[mixing]
        need = (C - sum(n * r for t, (n, r) in enumerate(zip(counts, rate)) if t != mixing)) / counts[mixing]
        length = 1.0 / ((1.0 - p) * need)  # cycle length k + 1 + (1 - eta(1-p)) a
        eta[mixing] = (1.0 - (length - k - 1) / a) / (1.0 - p)
        rate[mixing] = need
    for t, (c, _) in enumerate(tables):
        k, e, p, a = kappa[t], eta[t], ps[t], aa[t]
        miss = 1.0 - e * (1.0 - p)  # P(no delivery at tau = k)
        tail = sum(p**m * c[k + 1 + m] for m in range(300 - 2))
        cycle = c[: k + 1].sum() + miss * tail
        cost.append(cycle / (k + 1 + miss * a))
    return float(g.max()), float(lam), kappa, eta, rate, cost


def parse_bound_text(out):
    head = re.search(r"lower bound LB = (\S+) \(cost per agent and slot\), lambda\* = (\S+)", out)
    # type, agents, p, kappa, eta, rate, cost
    rows = re.findall(r"^\s*(A=\S+)\s+(\d+)\s+(\S+)\s+(\d+)\s+(\S+)\s+(\S+)\s+(\S+)\s*$", out, re.M)
    return float(head.group(1)), float(head.group(2)), rows


def test_bound_against_brute_force_dual(capsys):
    lb, lam, kappa, eta, rate, cost = brute_force_bound((34, 33, 33), 25, 0.2)
    assert 0.0 < eta[2] < 1.0 and eta[:2] == [1.0, 1.0]  # one type randomises its boundary
    code, out, _ = run(capsys, "bound", "--n-agents", "100", "--capacity", "25", "--erasure", "0.2", "--json")
    assert code == 0
    data = json.loads(out)
    # measured: LB and lam* agree to 4e-16, eta to 5e-15, rates and costs to 1e-16: rounding
    # only (the series' truncation is far below), so 1e-12 leaves room for other platforms
    assert data["lower_bound"] == pytest.approx(lb, rel=1e-12)
    assert data["multiplier"] == pytest.approx(lam, rel=1e-12)
    assert [t["agents"] for t in data["types"]] == [34, 33, 33]  # largest remainder of 100/3
    assert [t["threshold"] for t in data["types"]] == kappa
    np.testing.assert_allclose([t["boundary_prob"] for t in data["types"]], eta, rtol=1e-12)
    np.testing.assert_allclose([t["attempt_rate"] for t in data["types"]], rate, rtol=1e-12)
    np.testing.assert_allclose([t["relaxed_cost"] for t in data["types"]], cost, rtol=1e-12)
    # the table prints the same numbers, rounded to its formats (.6g, .4f)
    code, out, _ = run(capsys, "bound", "--n-agents", "100", "--capacity", "25", "--erasure", "0.2")
    assert code == 0
    lb_text, lam_text, rows = parse_bound_text(out)
    assert lb_text == pytest.approx(lb, rel=5e-6) and lam_text == pytest.approx(lam, rel=5e-6)
    assert [r[0] for r in rows] == ["A=0.5", "A=1", "A=1.15"]
    for r, n, k, e, rt, c in zip(rows, (34, 33, 33), kappa, eta, rate, cost):
        assert (int(r[1]), float(r[2]), int(r[3])) == (n, 0.2, k)
        np.testing.assert_allclose([float(x) for x in r[4:]], [e, rt, c], rtol=0, atol=5e-5)


def test_bound_per_type_erasure_against_brute_force_dual(capsys):
    """--erasure 0.1,0.2,0.4: each type's link its own p, against the brute-force dual."""
    ps = (0.1, 0.2, 0.4)
    lb, lam, kappa, eta, rate, cost = brute_force_bound((32, 32, 32), 24, ps)
    assert sum(0.0 < e < 1.0 for e in eta) == 1  # one type randomises its boundary
    code, out, _ = run(capsys, "bound", "--n-agents", "96", "--capacity", "24", "--erasure", "0.1,0.2,0.4", "--json")
    assert code == 0
    data = json.loads(out)
    assert data["network"].endswith("p=(0.1, 0.2, 0.4)")
    # rounding only, as in the homogeneous case above
    assert data["lower_bound"] == pytest.approx(lb, rel=1e-12)
    assert data["multiplier"] == pytest.approx(lam, rel=1e-12)
    assert [t["erasure_prob"] for t in data["types"]] == list(ps)
    assert [t["threshold"] for t in data["types"]] == kappa
    np.testing.assert_allclose([t["boundary_prob"] for t in data["types"]], eta, rtol=1e-12)
    np.testing.assert_allclose([t["attempt_rate"] for t in data["types"]], rate, rtol=1e-12)
    np.testing.assert_allclose([t["relaxed_cost"] for t in data["types"]], cost, rtol=1e-12)
    assert sum(n * r for n, r in zip((32, 32, 32), rate)) == pytest.approx(24, rel=1e-12)
    code, out, _ = run(capsys, "bound", "--n-agents", "96", "--capacity", "24", "--erasure", "0.1,0.2,0.4")
    _, _, rows = parse_bound_text(out)
    assert [float(r[2]) for r in rows] == list(ps) and [int(r[3]) for r in rows] == kappa


def test_bound_of_an_exact_fit_by_hand(capsys):
    """N = 10, C = 5, p = 0, paper types: c(1) = 1 * w(1) = C_W = 5 for every type.

    Threshold 1 (attempt at tau >= 1, always delivered) is a 2-slot cycle 0 -> 1 -> 0: rate 1/2
    per agent, 10 * 1/2 = C exactly, cost (c(0) + c(1)) / 2 = 2.5, and no randomisation. It is
    optimal on lam in [W(0), min W(1)] = [5, 20]: with p = 0, J(k; lam) = (sum_{t<=k} c(t) + lam)
    / (k + 1), J(0) = J(1) at lam = 5, and J(1) = J(2) at lam = 20 for A = 0.5 (c(2) = 2 * 6.25).
    There g(lam) = (5 + lam)/2 - lam C/N = 2.5: LB = 2.5.
    """
    code, out, _ = run(capsys, "bound", "--n-agents", "10", "--capacity", "5", "--erasure", "0", "--json")
    assert code == 0
    data = json.loads(out)
    assert data["lower_bound"] == pytest.approx(2.5, rel=1e-12)
    assert 5.0 - 1e-9 <= data["multiplier"] <= 20.0 + 1e-9
    for t in data["types"]:
        assert (t["threshold"], t["boundary_prob"]) == (1, 1.0)
        assert t["attempt_rate"] == pytest.approx(0.5, rel=1e-12)
        assert t["relaxed_cost"] == pytest.approx(2.5, rel=1e-12)
    code, out, _ = run(capsys, "bound", "--n-agents", "10", "--capacity", "5", "--erasure", "0")
    lb_text, lam_text, rows = parse_bound_text(out)
    assert code == 0 and lb_text == 2.5 and 5.0 <= lam_text <= 20.0
    assert [(r[0], int(r[1]), float(r[2]), int(r[3])) for r in rows] == [
        ("A=0.5", 4, 0.0, 1),
        ("A=1", 3, 0.0, 1),
        ("A=1.15", 3, 0.0, 1),
    ]
    assert all([float(x) for x in r[4:]] == [1.0, 0.5, 2.5] for r in rows)


def test_evaluate_scheduling_json_contract(capsys):
    code, out, _ = run(
        capsys,
        "evaluate",
        "--n-agents",
        "12",
        "--capacity",
        "3",
        "--policies",
        "matbp,whittle,relaxed",
        "--seeds",
        "3",
        "--horizon",
        "200",
        "--burn-in",
        "10",
        "--json",
    )
    assert code == 0
    data = json.loads(out)
    assert data["lower_bound"] > 0
    assert [r["policy"] for r in data["results"]] == ["matbp", "whittle", "relaxed"]
    for r in data["results"]:
        assert set(r) >= {"policy", "mean_cost", "ci95", "gap_to_bound", "attempts_per_slot"}
        assert r["gap_to_bound"] == pytest.approx(100 * (r["mean_cost"] - data["lower_bound"]) / data["lower_bound"])
    assert data["results"][2]["feasible"] is False


def test_evaluate_consensus_json_contract(capsys):
    code, out, _ = run(
        capsys,
        "evaluate",
        "--env",
        "consensus",
        "--n-agents",
        "30",
        "--capacity-ratio",
        "0.45",
        "--runs",
        "4",
        "--horizon",
        "40",
        "--x0-mean",
        "3,0,-3",
        "--x0-std",
        "0.5",
        "--json",
    )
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


def test_evaluate_text_reports_the_numbers(capsys, tmp_path):
    flags = [
        "evaluate",
        "--n-agents",
        "12",
        "--capacity",
        "3",
        "--policies",
        "matbp,whittle,relaxed",
        "--seeds",
        "3",
        "--horizon",
        "200",
        "--burn-in",
        "10",
    ]
    _, out, _ = run(capsys, *flags, "--json")
    data = json.loads(out)
    code, text, _ = run(capsys, *flags)
    assert code == 0
    lb = brute_force_bound((4, 4, 4), 3, 0.2)[0]
    assert data["lower_bound"] == pytest.approx(lb, rel=1e-12)
    assert float(re.search(r"lower bound LB = (\S+)", text).group(1)) == pytest.approx(lb, rel=5e-5)
    rows = re.findall(r"^\s*(matbp|whittle|relaxed)\s+(\S+)\s+(\S+)\s+(\S+)%\s+(\S+)\s+(\S+)(.*)$", text, re.M)
    assert [r[0] for r in rows] == ["matbp", "whittle", "relaxed"]
    for (name, mean, ci, gap, gap_ci, att, note), r in zip(rows, data["results"]):
        # printed to .5g, .4g, 2 decimals and 3 decimals
        assert float(mean) == pytest.approx(r["mean_cost"], rel=5e-5)
        assert float(ci) == pytest.approx(r["ci95"], rel=5e-4)
        assert float(gap) == pytest.approx(100 * (r["mean_cost"] - lb) / lb, abs=5.1e-3)
        assert float(gap_ci) == pytest.approx(100 * r["ci95"] / lb, abs=5.1e-3)
        assert float(att) == pytest.approx(r["attempts_per_slot"], abs=5.1e-4)
        assert ("infeasible" in note) == (name == "relaxed")
    # consensus: box-plot statistics and the t interval of the per-run costs written to the CSV
    csv_path = tmp_path / "runs.csv"
    code, text, _ = run(
        capsys,
        "evaluate",
        "--env",
        "consensus",
        "--n-agents",
        "30",
        "--capacity-ratio",
        "0.45",
        "--runs",
        "4",
        "--horizon",
        "40",
        "--csv",
        str(csv_path),
    )
    assert code == 0
    x = np.array([float(line.split(",")[3]) for line in csv_path.read_text().strip().splitlines()[1:]])
    assert x.size == 4
    m = re.search(r"median (\S+)  quartiles \[(\S+), (\S+)\]  mean (\S+) \+/- (\S+) \(95% CI\)", text)
    q25, median, q75 = np.percentile(x, [25, 50, 75])
    half = 3.182446 * x.std(ddof=1) / 2  # t_{3, 0.975} = 3.182446
    np.testing.assert_allclose([float(v) for v in m.groups()[:4]], [median, q25, q75, x.mean()], rtol=5e-6)
    assert float(m.group(5)) == pytest.approx(half, rel=5e-4)  # .4g


def test_nash_text_reports_the_numbers(capsys):
    _, out, _ = run(capsys, "nash", "--n-agents", "9,90", "--horizon", "100", "--json")
    data = json.loads(out)
    code, text, _ = run(capsys, "nash", "--n-agents", "9,90", "--horizon", "100")
    assert code == 0
    eps, cost = np.array(data["epsilon"]), np.array(data["cost_mfe"])
    rows = re.findall(r"^\s*(9|90)((?:\s+\S+e[-+]\d+){6})\s*$", text, re.M)
    assert [int(r[0]) for r in rows] == [9, 90]
    for i, (_, cells) in enumerate(rows):
        v = np.array(cells.split(), float).reshape(3, 2)
        np.testing.assert_allclose(v[:, 0], eps[i], rtol=5e-5)  # .4e
        np.testing.assert_allclose(v[:, 1], eps[i] / cost[i], rtol=5e-3)  # .2e
    # log-log slopes through the two N's, per type and of the largest eps
    slope = lambda e: np.log(e[1] / e[0]) / np.log(90 / 9)
    slopes = np.array(re.search(r"^slope((?:\s+-?\d+\.\d{3}){3})", text, re.M).group(1).split(), float)
    np.testing.assert_allclose(slopes, [slope(eps[:, j]) for j in range(3)], rtol=0, atol=5.1e-4)
    top = float(re.search(r"max over types: (\S+);", text).group(1))
    assert top == pytest.approx(slope(eps.max(axis=1)), abs=5.1e-4)
    assert float(re.search(r"decay ~ N\^(\S+):", text).group(1)) == pytest.approx(top, abs=5.1e-3)


@pytest.mark.parametrize(
    "argv, pattern",
    [
        (["evaluate", "--capacity", "200"], "capacity"),
        (["evaluate", "--policies", "nope"], "unknown scheduler"),
        (["evaluate", "--seeds", "x"], "--seeds"),
        (["evaluate", "--erasure", "1.5"], r"--erasure: .*\[0, 1\)"),
        (["bound", "--capacity-ratio", "0"], r"--capacity-ratio: .*\(0, 1\)"),
        (["evaluate", "--env", "consensus", "--x0-mean", "a,b"], "--x0-mean"),
        (["reproduce", "fig9", "--out", "/tmp/unused-matbp"], "unknown figure"),
        (["nash", "--n-agents", "1,2"], "n-agents"),
        (["nash", "--capacity", "3"], "unrecognized"),
    ],
)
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
    quick = quick.split("\n## ", 1)[0]
    blocks = re.findall(r"```bash\n(.*?)\n```", quick, re.S)
    assert len(blocks) == 2, blocks
    test_cmd = blocks[1].split("&&")[-1].strip()
    assert test_cmd.startswith("python -m pytest") and test_cmd in ci


def test_readme_main_job_runs_and_prints_the_bound(capsys):
    """The Quickstart's first command, its ``matbp`` part run in-process: it prints LB and a row per
    reference scheduler with its gap to LB."""
    readme = (ROOT / "README.md").read_text()
    quick = readme.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    first = re.findall(r"```bash\n(.*?)\n```", quick, re.S)[0]
    argv = first.split("&&")[-1].split()
    assert argv[0] == "matbp"
    assert main(argv[1:]) == 0
    out = capsys.readouterr().out
    lb = float(re.search(r"lower bound LB = ([0-9.]+)", out).group(1))
    assert lb == pytest.approx(relaxed_solution(make_network(n_agents=20)).lower_bound, rel=1e-4)
    for name in ("matbp", "whittle", "greedy-cost", "round-robin"):
        assert re.search(rf"^\s*{name}\s", out, re.M), name


def test_evaluate_paired_to_is_the_per_seed_difference_of_the_csv(capsys, tmp_path):
    csv_path = tmp_path / "runs.csv"
    argv = ["evaluate", "--n-agents", "12", "--seeds", "5", "--horizon", "80", "--burn-in", "10"]
    argv += ["--policies", "whittle,greedy-age,matbp", "--paired-to", "whittle", "--csv", str(csv_path)]
    code, out, _ = run(capsys, *argv, "--json")
    assert code == 0
    rows = [line.split(",") for line in csv_path.read_text().strip().splitlines()[1:]]
    cost = {(r[0], int(r[1])): float(r[2]) for r in rows}
    lb = float(rows[0][4])
    got = json.loads(out)
    assert got["paired_to"] == "whittle" and [g["policy"] for g in got["paired"]] == ["greedy-age", "matbp"]
    for g in got["paired"]:
        d = np.array([100 * (cost[g["policy"], s] - cost["whittle", s]) / lb for s in range(5)])
        half = 2.7764451051977934 * d.std(ddof=1) / np.sqrt(5)  # t(0.975, 4)
        assert g["gap"] == pytest.approx(d.mean(), rel=1e-12) and g["ci95"] == pytest.approx(half, rel=1e-9)
    code, text, _ = run(capsys, *argv)
    lines = text.splitlines()
    assert lines[-3] == "paired to whittle on the same seeds (mean cost difference in % of LB, 95% half-width):"
    assert lines[-2].split()[0] == "greedy-age" and float(lines[-2].split()[1].rstrip("%")) == pytest.approx(
        got["paired"][0]["gap"], abs=5e-4
    )


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--policies", "whittle", "--paired-to", "matbp"], "--paired-to 'matbp' must be one of the --policies"),
        (["--env", "consensus", "--paired-to", "mfe"], "--paired-to 'mfe' applies to --env scheduling only"),
    ],
)
def test_evaluate_paired_to_errors(capsys, argv, message):
    code, out, err = run(capsys, "evaluate", "--n-agents", "12", "--seeds", "2", "--horizon", "5", *argv)
    assert code == 2 and out == "" and message in err and err.count("\n") == 1


@pytest.mark.parametrize(
    "env_flags", [["--env", "scheduling", "--policies", "matbp,whittle"], ["--env", "consensus", "--n-agents", "24"]]
)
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
