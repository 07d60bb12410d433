"""matbp_envs.evaluation.store: one row per (configuration, seed), transactions, atomic exports."""

from __future__ import annotations

import csv
import io
import json
import os
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from matbp_envs.evaluation.store import RunStore, atomic_write, config_key, file_digest, network_config, write_csv
from matbp_envs.model import make_network, paper_types

ROOT = Path(__file__).resolve().parents[2]
CONFIG = {"command": "test", "horizon": 10, "policy": "matbp"}


def rows(seeds, tag=0.0):
    return [{"seed": s, "cost": s + tag + 0.1, "name": f"run{s}"} for s in seeds]


def test_put_get_missing_round_trip(tmp_path):
    path = tmp_path / "r.sqlite"
    with RunStore(path) as store:
        assert store.missing(CONFIG, [3, 1, 2]) == [3, 1, 2]
        assert store.put(CONFIG, rows([1, 2])) == 2
        assert store.missing(CONFIG, [3, 1, 2]) == [3]
        # values come back as they went in: ints, the shortest round-trip float, strings
        assert store.get(CONFIG, [2, 1]) == rows([2, 1])
        assert isinstance(store.get(CONFIG, [1])[0]["seed"], int)
        with pytest.raises(ValueError, match=r"no run of seeds \[3\]"):
            store.get(CONFIG, [1, 3])
    # on disk, and a second open sees the same rows
    with RunStore(path) as store:
        assert len(store) == 2 and store.get(CONFIG, [1, 2]) == rows([1, 2])
        raw = sqlite3.connect(path).execute("SELECT command, seed, result FROM results ORDER BY seed").fetchall()
    assert [(c, s) for c, s, _ in raw] == [("test", 1), ("test", 2)]
    assert json.loads(raw[0][2]) == rows([1])[0]


def test_a_run_is_stored_once_and_the_first_stays():
    with RunStore(":memory:") as store:
        store.put(CONFIG, rows([0, 1]))
        assert store.put(CONFIG, rows([1, 2], tag=100.0)) == 1  # seed 1 is there already
        assert len(store) == 3
        assert store.get(CONFIG, [0, 1, 2]) == rows([0, 1]) + rows([2], tag=100.0)


def test_other_settings_are_other_runs():
    """Every field of the configuration is in the key; the order of its keys is not."""
    with RunStore(":memory:") as store:
        store.put(CONFIG, rows([0]))
        for change in ({"horizon": 11}, {"policy": "whittle"}, {"burn_in": 0}, {"command": "other"}):
            assert store.missing({**CONFIG, **change}, [0]) == [0], change
        assert store.missing(dict(reversed(list(CONFIG.items()))), [0]) == []
    # floats by their exact value: 0.1 + 0.2 is not 0.3
    assert config_key({"command": "x", "a": 0.1 + 0.2}) != config_key({"command": "x", "a": 0.3})
    # numpy values are the plain ones
    assert config_key(
        {"command": "x", "a": np.float64(0.25), "n": np.int64(3), "v": np.array([1.0, 2.0])}
    ) == config_key({"command": "x", "a": 0.25, "n": 3, "v": [1.0, 2.0]})


@pytest.mark.parametrize(
    "config, error, pattern",
    [
        ({"horizon": 1}, TypeError, "command"),
        ("test", TypeError, "command"),
        ({"command": "x", "a": float("nan")}, ValueError, "finite"),
        ({"command": "x", "a": object()}, TypeError, "JSON"),
    ],
)
def test_bad_configurations_are_refused(config, error, pattern):
    with pytest.raises(error, match=pattern):
        config_key(config)


@pytest.mark.parametrize(
    "seeds, pattern",
    [([1, 1], "distinct"), ([-1], "integers"), ([2**63], "integers"), ([1.0], "integers"), ([True], "integers")],
)
def test_bad_seeds_are_refused(seeds, pattern):
    with RunStore(":memory:") as store, pytest.raises(ValueError, match=pattern):
        store.missing(CONFIG, seeds)


def test_network_config_names_everything_a_run_depends_on():
    base = make_network(30, capacity_ratio=0.25, erasure_prob=0.2)
    key = config_key({"command": "x", "network": network_config(base)})
    others = [
        make_network(31, capacity_ratio=0.25, erasure_prob=0.2),
        make_network(30, capacity=9, erasure_prob=0.2),
        make_network(30, capacity_ratio=0.25, erasure_prob=0.3),
        make_network(30, capacity_ratio=0.25, erasure_prob=0.2, agent_types=paper_types(x0_means=(5.0, 0.0, -4.0))),
        make_network(30, capacity_ratio=0.25, erasure_prob=0.2, agent_types=paper_types(x0_var=2.0)),
        make_network(
            30, capacity_ratio=0.25, erasure_prob=0.2, agent_types=tuple(t.replace(A=t.A * 1.01) for t in paper_types())
        ),
    ]
    keys = {config_key({"command": "x", "network": network_config(n)}) for n in others}
    assert len(keys) == len(others) and key not in keys
    assert (
        config_key({"command": "x", "network": network_config(make_network(30, capacity_ratio=0.25, erasure_prob=0.2))})
        == key
    )


def test_files_that_are_not_a_store_give_one_line_errors(tmp_path):
    (tmp_path / "text.sqlite").write_text("not a database, " * 40)
    other = sqlite3.connect(tmp_path / "other.sqlite")
    other.execute("CREATE TABLE t (x)")
    other.commit()
    other.close()
    with RunStore(tmp_path / "cut.sqlite") as store:
        for i in range(100):
            store.put({"command": "x", "i": i}, rows(range(5)))
    data = (tmp_path / "cut.sqlite").read_bytes()
    (tmp_path / "cut.sqlite").write_bytes(data[: len(data) // 2])  # a file cut short behind SQLite's back
    for name, pattern in (
        ("text.sqlite", "not a usable results store"),
        ("other.sqlite", "something else"),
        ("cut.sqlite", "not a usable results store"),
    ):
        with pytest.raises(ValueError, match=pattern) as err:
            with RunStore(tmp_path / name) as store:
                store.missing({"command": "x", "i": 99}, [0])
        assert name in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ValueError, match="cannot open"):
        RunStore(tmp_path / "no" / "such" / "dir.sqlite")


@settings(max_examples=40, deadline=None)
@given(
    batches=st.lists(
        st.tuples(st.integers(0, 2), st.lists(st.integers(0, 9), unique=True, max_size=6), st.floats(-1e6, 1e6)),
        max_size=12,
    )
)
def test_any_sequence_of_writes_keeps_one_row_per_run(batches):
    """Whatever batches arrive, in any order and overlapping, the store holds each (config, seed)
    once, with the values of the first batch that had it."""
    expect = {}
    with RunStore(":memory:") as store:
        for c, seeds, tag in batches:
            config = {"command": "p", "c": c}
            added = store.put(config, rows(seeds, tag))
            new = [s for s in seeds if (c, s) not in expect]
            assert added == len(new)
            for r in rows(seeds, tag):
                expect.setdefault((c, r["seed"]), r)
        assert len(store) == len(expect)
        for c in range(3):
            config = {"command": "p", "c": c}
            have = sorted(s for cc, s in expect if cc == c)
            assert store.missing(config, range(10)) == [s for s in range(10) if s not in have]
            assert store.get(config, have) == [expect[(c, s)] for s in have]


WRITER = textwrap.dedent("""
    import sys
    from matbp_envs.evaluation.store import RunStore
    path, offset = sys.argv[1], int(sys.argv[2])
    with RunStore(path) as store:
        for i in range(40):
            seeds = [(offset + i + k) % 50 for k in range(5)]
            store.put({"command": "race", "i": i % 4}, [{"seed": s, "v": i % 4 * 100 + s} for s in seeds])
""")


def test_two_concurrent_writers_neither_lose_nor_duplicate_runs(tmp_path):
    path = tmp_path / "shared.sqlite"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", WRITER, str(path), str(off)], env=env, stderr=subprocess.PIPE, text=True
        )
        for off in (0, 7)
    ]
    for p in procs:
        assert p.wait(timeout=300) == 0, p.stderr.read()
    # what each writer wrote, computed here: config i % 4, seeds (offset + i + k) % 50
    expect = {(i % 4, (off + i + k) % 50) for off in (0, 7) for i in range(40) for k in range(5)}
    with RunStore(path) as store:
        assert len(store) == len(expect)
        for c in range(4):
            seeds = sorted(s for cc, s in expect if cc == c)
            assert store.get({"command": "race", "i": c}, seeds) == [{"seed": s, "v": c * 100 + s} for s in seeds]


CREATOR = textwrap.dedent("""
    import sys, time
    from matbp_envs.evaluation.store import RunStore
    path, start = sys.argv[1], float(sys.argv[2])
    while time.time() < start:  # both processes open the new file at the same instant
        pass
    with RunStore(path, timeout=5) as store:
        store.put({"command": "race"}, [{"seed": int(sys.argv[3]), "v": 1}])
""")


def test_two_processes_creating_one_new_store_at_once_both_succeed(tmp_path):
    # Setting a new file up races: before the set-up took its lock, about one race in three
    # deadlocked both processes until their busy timeout.
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    for trial in range(6):
        path, start = tmp_path / f"new{trial}.sqlite", time.time() + 1.0
        procs = [
            subprocess.Popen(
                [sys.executable, "-c", CREATOR, str(path), str(start), str(seed)],
                env=env,
                stderr=subprocess.PIPE,
                text=True,
            )
            for seed in (0, 1)
        ]
        for p in procs:
            assert p.wait(timeout=60) == 0, p.stderr.read()
        with RunStore(path) as store:
            assert store.get({"command": "race"}, [0, 1]) == [{"seed": 0, "v": 1}, {"seed": 1, "v": 1}]


class _Rows:
    def __init__(self, rows):
        self.rows = rows

    def fetchone(self):
        return self.rows[0]


def test_a_store_set_up_between_two_looks_at_its_header_is_recognised(tmp_path, monkeypatch):
    """Another process finishes setting the new file up right after this one's first look at its
    format: reading application_id and user_version in two statements saw the old id and the new
    version, and called a store "an SQLite file of something else"."""
    path = tmp_path / "new.sqlite"
    real_connect = sqlite3.connect
    raced = []

    class Racing:
        def __init__(self, db):
            self.db = db

        def execute(self, sql, *args):
            cursor = self.db.execute(sql, *args)
            if raced or "application_id" not in sql or sql.startswith("PRAGMA application_id ="):
                return cursor
            raced.append(sql)
            rows = cursor.fetchall()  # this look is over; now the other process sets the file up
            monkeypatch.setattr(sqlite3, "connect", real_connect)
            with RunStore(path) as other:
                other.put({"command": "race"}, [{"seed": 0, "v": 1}])
            return _Rows(rows)

        def __getattr__(self, name):
            return getattr(self.db, name)

    monkeypatch.setattr(sqlite3, "connect", lambda *a, **k: Racing(real_connect(*a, **k)))
    with RunStore(path) as store:
        assert raced
        store.put({"command": "race"}, [{"seed": 1, "v": 1}])
        assert store.get({"command": "race"}, [0, 1]) == [{"seed": 0, "v": 1}, {"seed": 1, "v": 1}]


def test_write_csv_is_the_csv_module_written_atomically(tmp_path):
    data = [{"a": 1, "b": 0.1, "c": "x"}, {"a": 2, "b": None, "c": "y,z"}]
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=["a", "b", "c"])
    w.writeheader()
    w.writerows([{**r, "b": "" if r["b"] is None else r["b"]} for r in data])
    write_csv(tmp_path / "t.csv", ["a", "b", "c"], data)
    assert (tmp_path / "t.csv").read_bytes() == buf.getvalue().encode()
    assert (tmp_path / "t.csv").read_bytes().startswith(b"a,b,c\r\n1,0.1,x\r\n")


def test_atomic_write_leaves_the_old_file_when_cut_short(tmp_path, monkeypatch):
    target = tmp_path / "out.csv"
    target.write_text("old\n")

    def cut(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", cut)
    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, "new, longer contents\n")
    monkeypatch.undo()
    assert target.read_text() == "old\n" and os.listdir(tmp_path) == ["out.csv"]
    atomic_write(target, "new\n")
    umask = os.umask(0)
    os.umask(umask)
    assert target.read_text() == "new\n" and (target.stat().st_mode & 0o777) == 0o666 & ~umask


def test_file_digest_is_sha256(tmp_path):
    import hashlib

    (tmp_path / "m.zip").write_bytes(b"weights" * 1000)
    assert file_digest(tmp_path / "m.zip") == hashlib.sha256(b"weights" * 1000).hexdigest()


# Every setting a run's result depends on, as the harness keys it: perturbing any one changes the
# key, and the same settings, built again, give the same key.
KEY_BASE = dict(
    n_agents=12,
    capacity=3,
    erasure=(0.1, 0.2, 0.4),
    A=(0.5, 1.0, 1.15),
    B=(0.1269, 0.1269, 0.1269),
    C_W=(5.0, 5.0, 5.0),
    Q=(2.0, 2.0, 2.0),
    R=(2.0, 2.0, 2.0),
    x0_mean=(5.0, 0.0, -5.0),
    x0_cov=(1.0, 1.0, 1.0),
    counts=(4, 4, 4),
    horizon=50,
    burn_in=5,
    scheduler="matbp",
    controller="mfe",
    max_age=None,
)
PER_TYPE_FIELDS = ("erasure", "A", "B", "C_W", "Q", "R", "x0_mean", "x0_cov")


def _settings_key(s: dict) -> str:
    from matbp_envs.evaluation.harness import run_config
    from matbp_envs.model import AgentType, make_network

    types = tuple(
        AgentType(A=a, B=b, C_W=w, Q=q, R=r, x0_mean=m, x0_cov=v)
        for a, b, w, q, r, m, v in zip(s["A"], s["B"], s["C_W"], s["Q"], s["R"], s["x0_mean"], s["x0_cov"])
    )
    net = make_network(
        s["n_agents"], capacity=s["capacity"], erasure_prob=list(s["erasure"]), agent_types=types, counts=s["counts"]
    )
    config = run_config(
        "evaluate consensus",
        net,
        s["horizon"],
        s["burn_in"],
        scheduler=s["scheduler"],
        controller=s["controller"],
        max_age=s["max_age"],
    )
    return config_key(config)


@st.composite
def _perturbed(draw):
    field = draw(st.sampled_from(sorted(KEY_BASE)))
    s = dict(KEY_BASE)
    if field in PER_TYPE_FIELDS:
        i = draw(st.integers(0, 2))
        old = s[field][i]
        lo, hi = {"erasure": (0.0, 0.3), "A": (-1.0, 1.15), "B": (0.01, 1.0), "x0_mean": (-10.0, 10.0)}.get(
            field, (0.05, 10.0)
        )
        new = draw(st.floats(lo, hi, allow_nan=False).filter(lambda v: v != old))
        s[field] = tuple(new if j == i else v for j, v in enumerate(s[field]))
    elif field == "counts":
        shift = draw(st.sampled_from([(1, -1, 0), (0, 1, -1), (-1, 0, 1), (2, -1, -1)]))
        s["counts"] = tuple(c + d for c, d in zip(s["counts"], shift))
    elif field == "n_agents":
        extra = draw(st.integers(1, 5))
        s["n_agents"] += extra
        s["counts"] = (s["counts"][0] + extra,) + s["counts"][1:]
    elif field in ("capacity", "horizon", "burn_in"):
        s[field] = draw(st.integers(1, 9).filter(lambda v: v != s[field]))
    elif field == "max_age":
        s[field] = draw(st.integers(20, 500))
    else:
        s[field] = draw(st.sampled_from(["whittle", "greedy-age", "zero", "random"]))
    return field, s


@settings(max_examples=150, deadline=None)
@given(_perturbed())
def test_the_store_key_changes_with_every_setting(perturbed):
    field, changed = perturbed
    base = _settings_key(KEY_BASE)
    assert _settings_key(dict(KEY_BASE)) == base  # the same settings built again
    assert _settings_key(changed) != base, field
