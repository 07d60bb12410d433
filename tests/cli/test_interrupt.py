"""``matbp reproduce`` stopped by a signal, or run twice at once into one folder: one line saying
how to resume, no worker left running, and the rerun's CSV byte-identical to an uninterrupted one."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from matbp_envs.cli import main
from matbp_envs.evaluation.reproduce import ReproduceConfig, reproduce

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
NAME = "fig2-capacity"
SEEDS = 1000  # points of about a second each: a signal after the first lands before the last
RUNS = 3 * SEEDS  # quick fig2-capacity: 3 points


@pytest.fixture(scope="module")
def fresh_csv(tmp_path_factory) -> bytes:
    out = tmp_path_factory.mktemp("fresh")
    reproduce(NAME, str(out), ReproduceConfig(quick=True, progress=False, seeds=SEEDS))
    return (out / f"{NAME}.csv").read_bytes()


def cli(out: Path, *extra: str, **kw) -> subprocess.Popen:
    code = (
        "import faulthandler, signal, sys; faulthandler.register(signal.SIGUSR1, all_threads=True); "
        "from matbp_envs.cli.main import main; sys.exit(main(sys.argv[1:]))"
    )
    return subprocess.Popen(
        [
            sys.executable,
            "-c",
            code,
            "reproduce",
            NAME,
            "--quick",
            "--no-progress",
            "--seeds",
            str(SEEDS),
            "--out",
            str(out),
            *extra,
        ],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def stored(path: Path) -> int:
    """Runs in the store, read as another process would (0 while it has no table yet)."""
    if not path.exists():
        return 0
    db = sqlite3.connect(path, timeout=30)  # not mode=ro: that cannot read a WAL file being written
    try:
        return db.execute("SELECT count(*) FROM runs").fetchone()[0]
    except sqlite3.OperationalError:  # created, no table yet
        return 0
    finally:
        db.close()


def cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except FileNotFoundError:  # gone since it was listed
        return b""


@pytest.mark.parametrize("how", ["ctrl-c", "ctrl-c twice", "sigterm", "sigkill"])
def test_a_signal_mid_sweep_then_a_rerun(tmp_path, fresh_csv, processes, capsys, how):
    # its own session, so that a Ctrl-C can reach the whole group as a terminal's does
    proc = cli(tmp_path, "--workers", "2", start_new_session=True)
    deadline = time.monotonic() + 300
    while stored(tmp_path / "results.sqlite") == 0 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, proc.communicate()
    children = processes.children(proc.pid)
    assert len([p for p in children if b"popen_loky_posix" in cmdline(p)]) == 2
    if how.startswith("ctrl-c"):
        os.killpg(proc.pid, signal.SIGINT)
        if how == "ctrl-c twice":  # an impatient user: the second one lands in the cleanup
            time.sleep(0.05)
            os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGTERM if how == "sigterm" else signal.SIGKILL)
    try:
        out, err = proc.communicate(timeout=40)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)
        time.sleep(3)
        proc.kill()
        out, err = proc.communicate()
        open("/tmp/st/hang-dump.txt", "w").write(err)
        raise
    assert proc.returncode == {"sigterm": 143, "sigkill": -signal.SIGKILL}.get(how, 130), err
    if how != "sigkill":
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        assert "run the same command again to resume" in err and str(tmp_path / "results.sqlite") in err
    assert processes.wait_gone(children, timeout=60) == []
    assert 0 < stored(tmp_path / "results.sqlite") < RUNS  # cut short mid-sweep
    assert main(["reproduce", NAME, "--quick", "--no-progress", "--seeds", str(SEEDS), "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    assert (tmp_path / f"{NAME}.csv").read_bytes() == fresh_csv
    assert stored(tmp_path / "results.sqlite") == RUNS


def test_two_runs_at_once_into_one_folder(tmp_path, fresh_csv):
    """Both finish, and the CSV holds every run once (it used to get nearly every row twice)."""
    procs = [cli(tmp_path) for _ in range(2)]
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    assert (tmp_path / f"{NAME}.csv").read_bytes() == fresh_csv
    assert stored(tmp_path / "results.sqlite") == RUNS
