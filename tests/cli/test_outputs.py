"""``matbp evaluate`` and ``matbp reproduce`` outputs: no output path destroys another or a
device, nothing non-finite or invalid goes into or comes out of a store, and a command that
fails writes nothing."""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import sqlite3
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from matbp_envs.cli import main
from matbp_envs.core import backend as backend_module

ROOT = Path(__file__).resolve().parents[2]
SMALL = ["evaluate", "--n-agents", "6", "--seeds", "2", "--horizon", "3", "--burn-in", "0", "--policies", "matbp"]


def run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def assert_one_line_error(code, out, err, *patterns):
    assert code == 2, (code, out, err)
    assert out == "" and len(err.splitlines()) == 1 and "Traceback" not in err, err
    for pattern in patterns:
        assert pattern in err, err


def make_store(path: Path, n_runs: int = 2) -> None:
    assert run([*SMALL, "--seeds", n_runs, "--store", path])[0] == 0


def test_csv_onto_the_store_is_refused_and_the_store_kept(tmp_path, monkeypatch):
    store = tmp_path / "S.sqlite"
    make_store(store)
    before = store.read_bytes()
    monkeypatch.chdir(tmp_path)
    for csv in ("S.sqlite", "./S.sqlite", str(store)):
        code, out, err = run([*SMALL, "--store", "S.sqlite", "--csv", csv])
        assert_one_line_error(code, out, err, "same file", csv)
    os.symlink("S.sqlite", tmp_path / "alias.csv")
    assert_one_line_error(*run([*SMALL, "--store", "S.sqlite", "--csv", "alias.csv"]), "same file")
    assert store.read_bytes() == before
    assert sqlite3.connect(store).execute("SELECT count(*) FROM runs").fetchone()[0] == 2


@pytest.mark.parametrize("minor", [3, 7], ids=["null", "full"])
def test_a_device_is_never_an_output(tmp_path, minor):
    # a device node of our own, like /dev/null or /dev/full: a regression must not replace the real one
    device = tmp_path / "device"
    try:
        os.mknod(device, 0o666 | stat.S_IFCHR, os.makedev(1, minor))
    except (PermissionError, AttributeError):
        pytest.skip("making a device node needs root (and only root could replace one)")
    link = tmp_path / "link.csv"
    link.symlink_to(device)
    for flag, path in (("--csv", device), ("--store", device), ("--csv", link), ("--store", link)):
        assert_one_line_error(*run([*SMALL, flag, path]), flag, "device")
        assert stat.S_ISCHR(os.lstat(device).st_mode)
    assert link.is_symlink() and os.readlink(link) == str(device)


def test_directories_and_fifos_are_refused(tmp_path):
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    (tmp_path / "dir.csv").mkdir()
    assert_one_line_error(*run([*SMALL, "--csv", fifo]), "FIFO")
    assert_one_line_error(*run([*SMALL, "--csv", tmp_path / "dir.csv"]), "directory")
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)


def test_a_symlink_to_a_regular_file_is_written_through(tmp_path):
    target = tmp_path / "data" / "runs.csv"
    target.parent.mkdir()
    target.write_text("old\n")
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    assert run([*SMALL, "--csv", link])[0] == 0
    assert link.is_symlink() and os.readlink(link) == str(target)
    lines = target.read_text().splitlines()
    assert lines[0].startswith("policy,seed,mean_cost") and len(lines) == 3


def test_a_full_disk_names_the_file(tmp_path, monkeypatch):
    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    target = tmp_path / "runs.csv"
    assert_one_line_error(*run([*SMALL, "--csv", target]), "No space left on device", str(target))
    assert list(tmp_path.iterdir()) == []


OVERFLOW_TYPES = "[[types]]\nA = 2.2\nQ = 1e150\n"  # zero control: the cost overflows to inf
GAME = ["evaluate", "--env", "consensus", "--n-agents", "4", "--controller", "zero", "--seeds", "2"]


def test_an_overflowing_cost_is_never_stored(tmp_path):
    types = tmp_path / "big.toml"
    types.write_text(OVERFLOW_TYPES)
    store = tmp_path / "game.sqlite"
    code, out, err = run([*GAME, "--types", types, "--horizon", "1400", "--store", store])
    assert_one_line_error(code, out, err, "mean_cost", "finite")
    if store.exists():
        db = sqlite3.connect(store)
        texts = [r for (r,) in db.execute("SELECT result FROM runs")]
        assert texts == []


def corrupt(store: Path, seed: int, result: str) -> None:
    db = sqlite3.connect(store)
    db.execute("UPDATE runs SET result = ? WHERE seed = ?", (result, seed))
    db.commit()
    db.close()


@pytest.mark.parametrize(
    "result,what",
    [
        ('{"seed": 1, "mean_cost": Infinity, "attempts_per_slot": 1, "max_attempts": 1, "saturated": 0}', "JSON"),
        ('{"seed": 1, "mean_cost": NaN, "attempts_per_slot": 1, "max_attempts": 1, "saturated": 0}', "JSON"),
        ('{"seed": 0, "mean_cost": 1.0, "attempts_per_slot": 1, "max_attempts": 1, "saturated": 0}', "seed 0"),
        ('{"seed": 1, "attempts_per_slot": 1, "max_attempts": 1, "saturated": 0}', "mean_cost"),
        ("", "not JSON"),
        ("null", "not a JSON object"),
        ("[1, 2]", "not a JSON object"),
    ],
)
def test_an_invalid_stored_row_is_one_line_naming_the_store_and_the_key(tmp_path, result, what):
    store = tmp_path / "S.sqlite"
    make_store(store)
    corrupt(store, 1, result)
    code, out, err = run([*SMALL, "--store", store])
    assert_one_line_error(code, out, err, str(store), "seed 1", what)


def test_a_failed_command_creates_no_store(tmp_path):
    (tmp_path / "notzip.zip").write_text("not a zip")
    (tmp_path / "notzip.json").write_text("{}")
    for policies in ("nosuch", f"sb3:{tmp_path / 'notzip.zip'}"):
        store = tmp_path / "f.sqlite"
        code, out, err = run(["evaluate", "--n-agents", "6", "--seeds", "2", "--policies", policies, "--store", store])
        assert_one_line_error(code, out, err)
        assert not store.exists()
    code, out, err = run(
        ["evaluate", "--env", "consensus", "--n-agents", "6", "--scheduler", "nosuch", "--store", store]
    )
    assert_one_line_error(code, out, err, "nosuch")
    assert not store.exists()
    marginal = tmp_path / "marginal.toml"
    marginal.write_text("[[types]]\nA = 1.0\n")  # no stationary MFE: the controller cannot be made
    code, out, err = run(["evaluate", "--env", "consensus", "--types", marginal, "--n-agents", "4", "--store", store])
    assert_one_line_error(code, out, err, "MFE")
    assert not store.exists()


def test_reproduce_without_the_core_asked_for_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(backend_module, "numba_available", lambda: False)
    monkeypatch.setenv("MATBP_CORE", "numba")
    out_dir = tmp_path / "OUT"
    assert_one_line_error(*run(["reproduce", "fig1", "--quick", "--out", out_dir, "--no-progress"]), "numba")
    assert not out_dir.exists()
    store = tmp_path / "e.sqlite"
    assert_one_line_error(*run([*SMALL, "--store", store]), "numba")
    assert not store.exists()


# as nobody, who may not read the interpreter's files: one run first imports everything it needs
READ_ONLY = """
import contextlib, io, os, sys
from matbp_envs.cli import main
argv = sys.argv[1:]
with contextlib.redirect_stdout(io.StringIO()):
    assert main(argv[:-1] + [argv[-1] + ".warm"]) == 0
import matbp_envs.evaluation.harness as harness
harness.simulate_scheduling = lambda *a, **k: sys.exit("matbp: error: the work started")
os.setgid(65534)
os.setuid(65534)
sys.exit(main(argv))
"""


def test_a_read_only_store_is_refused_before_the_work(tmp_path, monkeypatch):
    tmp_path = Path(tempfile.mkdtemp(dir="/tmp" if os.path.isdir("/tmp") else None))  # nobody must reach it
    monkeypatch.chdir(tmp_path)
    store = tmp_path / "ro.sqlite"
    make_store(store, n_runs=2)
    before = store.read_bytes()
    argv = [*SMALL, "--seeds", "4", "--store", store]
    if os.geteuid() == 0:  # root writes any file: run as nobody
        os.chmod(tmp_path, 0o777)
        os.chmod(store, 0o444)
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        proc = subprocess.run(
            [sys.executable, "-c", READ_ONLY, *map(str, argv)], capture_output=True, text=True, env=env, timeout=300
        )
        code, out, err = proc.returncode, proc.stdout, proc.stderr
    else:
        os.chmod(store, 0o444)
        calls = []
        import matbp_envs.evaluation.harness as harness

        real = harness.simulate_scheduling
        monkeypatch.setattr(harness, "simulate_scheduling", lambda *a, **k: calls.append(1) or real(*a, **k))
        code, out, err = run(argv)
        assert calls == []
    assert_one_line_error(code, out, err, "read-only", str(store))
    assert store.read_bytes() == before
    shutil.rmtree(tmp_path)
