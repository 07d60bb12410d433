"""The results store: one SQLite row per run, keyed by the run's full configuration and its seed.

Sweeps (``matbp reproduce``, ``matbp evaluate --store``, ``baselines/compare.py``) keep their runs
here and write their CSVs as exports of it. A configuration is a JSON object naming everything a
run depends on (command, network, horizon, burn-in, policy, package version, ...); with the seed
it is the primary key, so a run is stored once, and runs of other settings never stand in for
each other. Rows are written by the sweep's own process, one transaction per finished batch: a
kill or a second writer leaves each batch in the store whole or not at all.

    >>> with RunStore(":memory:") as store:
    ...     config = {"command": "demo", "horizon": 10}
    ...     store.put(config, [{"seed": 0, "cost": 1.5}, {"seed": 1, "cost": 2.0}])
    ...     store.missing(config, [0, 1, 2]), store.get(config, [1])
    2
    ([2], [{'seed': 1, 'cost': 2.0}])

The tables, for queries of your own (``sqlite3 results.sqlite``)::

    configs(id INTEGER, command TEXT, config TEXT)        -- one row per configuration
    runs(config_id INTEGER, seed INTEGER, result TEXT, written TEXT)
    results(command, config, seed, result, written)       -- a view joining the two

``config`` and ``result`` are JSON (``json_extract(result, '$.mean_cost')``).
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import sqlite3
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from matbp_envs.model import Network
from matbp_envs.model.network_json import network_key

__all__ = [
    "RunStore",
    "config_key",
    "network_config",
    "file_digest",
    "check_seeds",
    "check_store_writable",
    "atomic_write",
    "write_csv",
]

APPLICATION_ID = 0x6D617462  # "matb": tells a results store from any other SQLite file
SCHEMA_VERSION = 1
MAX_SEED = 2**63 - 1  # SQLite's INTEGER

_SCHEMA = """
CREATE TABLE IF NOT EXISTS configs (
    id      INTEGER PRIMARY KEY,
    command TEXT NOT NULL,
    config  TEXT NOT NULL UNIQUE
);
CREATE TABLE IF NOT EXISTS runs (
    config_id INTEGER NOT NULL REFERENCES configs (id),
    seed      INTEGER NOT NULL,
    result    TEXT NOT NULL,
    written   TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    PRIMARY KEY (config_id, seed)
) WITHOUT ROWID;
CREATE VIEW IF NOT EXISTS results AS
    SELECT c.command, c.config, r.seed, r.result, r.written FROM runs r JOIN configs c ON c.id = r.config_id;
"""


def _plain(value):
    """numpy scalars and arrays as JSON values."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, (tuple, set, frozenset)):
        return list(value)
    raise TypeError(f"a run's configuration and results must be JSON values, got {value!r}")


def config_key(config: dict) -> str:
    """The canonical JSON text of a configuration (sorted keys, shortest round-trip floats)."""
    if not isinstance(config, dict) or not isinstance(config.get("command"), str):
        raise TypeError(f"config must be a dict with a 'command' string, got {config!r}")
    try:
        return json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=False, default=_plain)
    except ValueError:
        raise ValueError(f"config must hold finite numbers only, got {config!r}") from None


def network_config(network: Network) -> dict:
    """What a run depends on of ``network`` (:func:`~matbp_envs.model.network_json.network_key`)."""
    return network_key(network)


def file_digest(path) -> str:
    """SHA-256 of a file's bytes (a trained model's identity in a configuration)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_seeds(seeds) -> list[int]:
    """Seeds as a store keys them: distinct integers in [0, 2**63 - 1] (SQLite's INTEGER)."""
    out = []
    for s in seeds:
        if isinstance(s, (bool, np.bool_)) or not isinstance(s, (int, np.integer)) or not 0 <= s <= MAX_SEED:
            raise ValueError(f"seeds must be integers in [0, 2**63 - 1], got {s!r}")
        out.append(int(s))
    if len(set(out)) != len(out):
        raise ValueError(f"seeds must be distinct, got {out}")
    return out


class RunStore:
    """Runs in an SQLite file (created on first use), or in memory with ``path=":memory:"``.

    Args:
        path: the database file; its folder must exist.
        timeout: seconds to wait for another process's write to finish.
    """

    def __init__(self, path="results.sqlite", timeout: float = 60.0):
        self.path = str(path)
        self.timeout = timeout
        try:
            self._db = sqlite3.connect(self.path, timeout=timeout, isolation_level=None)
        except sqlite3.Error as exc:
            raise ValueError(f"cannot open the results store {self.path}: {exc}") from None
        try:
            with self._errors():
                self._setup()
        except BaseException:
            self._db.close()
            raise

    @contextlib.contextmanager
    def _errors(self):
        """SQLite's errors as one-line ValueErrors naming the file."""
        try:
            yield
        except sqlite3.OperationalError as exc:
            if "locked" in str(exc) or "busy" in str(exc):
                raise ValueError(
                    f"the results store {self.path} is busy: another process kept it locked for over {self.timeout:g} s"
                ) from None
            raise ValueError(f"cannot use the results store {self.path}: {exc}") from None
        except sqlite3.DatabaseError as exc:
            raise ValueError(
                f"{self.path} is not a usable results store ({exc}); move it away to start a new one"
            ) from None

    def _setup(self) -> None:
        db = self._db
        app, version = self._format()
        if app == 0 and version == 0:
            # A new file: one process at a time makes it a store, looking again under the lock in
            # case another did it meanwhile. The journal stays SQLite's default: turning a file to
            # WAL while another process sets it up can deadlock the two until the timeout.
            db.execute("BEGIN IMMEDIATE")
            try:
                app, version = self._format()
                if app == 0 and version == 0:
                    if db.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]:
                        raise ValueError(f"{self.path} is an SQLite file of something else, not a results store")
                    for statement in filter(str.strip, _SCHEMA.split(";")):
                        db.execute(statement)
                    db.execute(f"PRAGMA application_id = {APPLICATION_ID}")
                    db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                    app, version = APPLICATION_ID, SCHEMA_VERSION
                db.execute("COMMIT")
            except BaseException:
                if db.in_transaction:
                    db.execute("ROLLBACK")
                raise
        if app != APPLICATION_ID:
            raise ValueError(f"{self.path} is an SQLite file of something else, not a results store")
        if version != SCHEMA_VERSION:
            raise ValueError(
                f"{self.path} is a results store of format {version}; this version of "
                f"matbp-envs reads format {SCHEMA_VERSION}"
            )

    def _format(self) -> tuple[int, int]:
        """(application_id, user_version) of the file: (0, 0) for a new one. One statement, so one
        read of the file: two could fall on either side of another process's set-up."""
        return tuple(
            self._db.execute(
                "SELECT a.application_id, v.user_version FROM pragma_application_id AS a, pragma_user_version AS v"
            ).fetchone()
        )

    def _seeds_of(self, key: str) -> set[int]:
        with self._errors():
            return {
                s
                for (s,) in self._db.execute(
                    "SELECT seed FROM runs JOIN configs ON id = config_id WHERE config = ?", (key,)
                )
            }

    def missing(self, config: dict, seeds: Iterable[int]) -> list[int]:
        """The ``seeds`` (in their order) with no run of ``config`` in the store."""
        have = self._seeds_of(config_key(config))
        return [s for s in check_seeds(seeds) if s not in have]

    def put(self, config: dict, rows: Sequence[dict]) -> int:
        """Store one run per row (each a dict with an integer ``"seed"``), in one transaction.

        A run already stored is kept as it is (every run is a function of its configuration and
        seed, so both are the same run). Returns the number of rows added.
        """
        key = config_key(config)
        seeds = check_seeds([r["seed"] for r in rows])
        results = []
        for s, r in zip(seeds, rows):
            try:  # refused before anything is written: the store holds JSON only
                results.append(json.dumps(r, default=_plain, allow_nan=False))
            except ValueError:
                bad = sorted(k for k, v in r.items() if not _finite(v))
                raise ValueError(
                    f"refusing to store the run of seed {s} for {config['command']!r} in {self.path}: "
                    f"{', '.join(map(repr, bad)) or 'a value'} is not a finite number"
                ) from None
        db = self._db
        with self._errors():
            db.execute("BEGIN IMMEDIATE")
            try:
                db.execute(
                    "INSERT INTO configs (command, config) VALUES (?, ?) ON CONFLICT (config) DO NOTHING",
                    (config["command"], key),
                )
                (cid,) = db.execute("SELECT id FROM configs WHERE config = ?", (key,)).fetchone()
                before = db.total_changes
                db.executemany(
                    "INSERT INTO runs (config_id, seed, result) VALUES (?, ?, ?) "
                    "ON CONFLICT (config_id, seed) DO NOTHING",
                    [(cid, s, r) for s, r in zip(seeds, results)],
                )
                added = db.total_changes - before
                db.execute("COMMIT")
            except BaseException:
                if db.in_transaction:
                    db.execute("ROLLBACK")
                raise
        return added

    def get(self, config: dict, seeds: Iterable[int], fields: Sequence[str] = ()) -> list[dict]:
        """The stored runs of ``config`` for ``seeds``, in that order; ValueError if one is missing.

        Every row is checked as it is read: a JSON object of finite values whose ``"seed"`` is the
        seed it is stored under, holding every one of ``fields``; an invalid row is a ValueError
        naming the store and the row's key (configuration id and seed).
        """
        key = config_key(config)
        seeds = check_seeds(seeds)
        with self._errors():
            found = {
                s: (cid, r)
                for cid, s, r in self._db.execute(
                    "SELECT id, seed, result FROM runs JOIN configs ON id = config_id WHERE config = ?", (key,)
                )
            }
        lacking = [s for s in seeds if s not in found]
        if lacking:
            raise ValueError(f"the store {self.path} has no run of seeds {lacking} for {key}")
        return [self._row(config["command"], s, *found[s], fields) for s in seeds]

    def _row(self, command: str, seed: int, cid: int, text, fields: Sequence[str]) -> dict:
        """One stored result, parsed and checked (see :meth:`get`)."""

        def refuse(what: str):
            raise ValueError(
                f"the results store {self.path} holds an invalid run ({command!r}, config id {cid}, seed "
                f"{seed}): {what}; delete that row (DELETE FROM runs WHERE config_id = {cid} AND seed = "
                f"{seed}) to compute it again"
            )

        try:
            row = json.loads(text, parse_constant=_no_constant) if isinstance(text, (str, bytes)) else None
        except (ValueError, RecursionError) as exc:
            refuse(f"its result is not JSON ({' '.join(str(exc).split())})")
        if not isinstance(row, dict):
            refuse(f"its result is not a JSON object (got {type(row).__name__})")
        if row.get("seed") != seed or isinstance(row.get("seed"), bool):
            refuse(f"its result says seed {row.get('seed')!r}")
        absent = [f for f in fields if f not in row]
        if absent:
            refuse(f"its result lacks {', '.join(map(repr, absent))}")
        bad = sorted(k for k, v in row.items() if not _finite(v))
        if bad:
            refuse(f"{', '.join(map(repr, bad))} is not a finite number")
        return row

    def __len__(self) -> int:
        with self._errors():
            return self._db.execute("SELECT count(*) FROM runs").fetchone()[0]

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> RunStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"RunStore({self.path!r})"


def _no_constant(name: str):
    raise ValueError(f"{name} is not JSON")


def _finite(value) -> bool:
    """No NaN or infinity anywhere in a JSON value."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(map(_finite, value.values()))
    if isinstance(value, (list, tuple)):
        return all(map(_finite, value))
    if isinstance(value, (np.floating, np.ndarray)):
        return bool(np.isfinite(value).all())
    return True


def check_store_writable(path) -> None:
    """ValueError unless the results store at ``path`` (if it exists yet) is a store that takes
    writes: checked before the work, so that a read-only store does not lose it."""
    if not os.path.exists(path):
        return
    with RunStore(path) as store, store._errors():
        db = store._db
        db.execute("BEGIN IMMEDIATE")
        try:
            db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")  # a write that changes nothing
        except sqlite3.OperationalError as exc:
            raise ValueError(f"the results store {store.path} is read-only ({exc})") from None
        finally:
            db.execute("ROLLBACK")


def atomic_write(path, data: bytes | str) -> None:
    """Write ``path`` whole or not at all: a temporary file beside it, then a rename.

    A symlink is written through (its target is replaced, the link kept); an existing path that
    is not a regular file (a device, a directory, a FIFO) is a ValueError, since the rename would
    replace it. OSErrors name the path.
    """
    path = Path(os.path.realpath(path))
    if path.exists() and not path.is_file():
        raise ValueError(f"{path} is not a regular file: refusing to replace it")
    data = data.encode() if isinstance(data, str) else data
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # as open() would have made it, not mkstemp's 0600
        os.replace(tmp, path)
    except OSError as exc:
        _unlink(tmp)
        raise OSError(exc.errno, f"cannot write {path}: {exc.strerror or exc}") from None
    except BaseException:
        _unlink(tmp)
        raise


def _unlink(path) -> None:
    if path is not None:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass


def write_csv(path, fieldnames: Sequence[str], rows: Iterable[dict], missing: str = "") -> None:
    """Rows as a CSV file (``csv`` module defaults), written atomically; None is ``missing``."""
    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=list(fieldnames))
    writer.writeheader()
    writer.writerows({k: (missing if r.get(k) is None else r.get(k)) for k in fieldnames} for r in rows)
    atomic_write(path, buf.getvalue())
