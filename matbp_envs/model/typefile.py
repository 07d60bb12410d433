"""Agent types described in a TOML file (``matbp ... --types FILE.toml``) and in saved models.

A file holds one ``[[types]]`` table per type::

    [[types]]
    name = "near"            # label in tables (default: from A)
    A = 0.5                  # a number, or a matrix as a list of rows: [[1.0, 0.1], [0.0, 1.0]]
    B = 0.1269               # n x m (a list of n numbers for m = 1); default 1 (scalar A only)
    C_W = 5.0                # noise covariance, symmetric positive definite; default 1
    Q = 2.0                  # state weight of the consensus cost, PSD; default 1
    R = 2.0                  # control weight, positive definite; default 1
    x0_mean = 5.0            # initial mean: a number (every coordinate) or n numbers; default 0
    x0_cov = 1.0             # initial covariance, PSD; default 1
    # (for n > 1, a number s for C_W, Q or x0_cov means s I)
    share = 0.5              # population share (all types: shares summing to 1) ...
    # count = 48             # ... or a number of agents (all types: counts, N their sum)
    erasure_prob = 0.1       # p of this type's link, in [0, 1) (all types, or none)

Every field but ``A`` is optional. Without ``share`` and ``count`` the types split N equally;
without ``erasure_prob`` the links' p comes from elsewhere (``--erasure``, default 0.2).
The ``paper`` preset ships as such a file: :func:`preset_file`. Saved models record their
network's types as the same tables (:func:`type_records`), read back by :func:`types_from_records`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from matbp_envs.model.network import AgentType, Network
from matbp_envs.model.validation import check_int, check_real, holds_bool

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

__all__ = ["TypeSet", "TYPE_FIELDS", "MATRIX_FIELDS", "read_types", "types_from_records", "type_records", "preset_file"]

MAX_SPECTRAL_RADIUS = 1e150  # rho(A)^2 stays a finite float
MATRIX_FIELDS = ("A", "B", "C_W", "Q", "R", "x0_mean", "x0_cov")
TYPE_FIELDS = ("name",) + MATRIX_FIELDS + ("share", "count", "erasure_prob")


@dataclass(frozen=True, eq=False)
class TypeSet:
    """What a types file says: the types, and (if the file gives them) counts and the links' p.

    ``counts`` is None when the file gives shares (or nothing: equal shares); ``erasure_probs``
    None when it gives no ``erasure_prob``.
    """

    types: tuple[AgentType, ...]
    counts: tuple[int, ...] | None = None
    erasure_probs: tuple[float, ...] | None = None

    @property
    def n_agents(self) -> int | None:
        """N fixed by the counts, or None."""
        return None if self.counts is None else sum(self.counts)


def preset_file(name: str = "paper") -> Path:
    """The TOML file of a shipped preset (``paper``: the three types of the paper's Section VI)."""
    path = resources.files("matbp_envs.model").joinpath("presets", f"{name}.toml")
    if not path.is_file():
        raise ValueError(f"no preset file for {name!r}; the shipped one is 'paper'")
    return Path(str(path))


def read_types(path) -> TypeSet:
    """Read and check a types file; errors name the file, the type and the field."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{path}: not a UTF-8 text file (byte {exc.start}: {exc.reason}); a types file is TOML, which is UTF-8"
        ) from None
    except RecursionError:
        raise ValueError(f"{path}: not valid TOML for a types file (nested too deeply)") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    unknown = sorted(set(data) - {"types"})
    if unknown:
        raise ValueError(f"{path}: unknown top-level key {unknown[0]!r}; the file holds [[types]] tables only")
    records = data.get("types")
    if not isinstance(records, list) or not records or not all(isinstance(r, dict) for r in records):
        raise ValueError(f"{path}: needs one or more [[types]] tables")
    try:
        return types_from_records(records, str(path))
    except RecursionError:  # arrays nested deeper than Python can look into
        raise ValueError(f"{path}: a field is nested too deeply; the fields are numbers or lists of rows") from None


def _where(source: str, i: int, record: dict) -> str:
    name = record.get("name")
    label = f" ({name!r})" if isinstance(name, str) and name else ""
    return f"{source}: type {i}{label}"


def _one(source: str, i: int, record: dict) -> tuple[AgentType, int | None, float | None]:
    where = _where(source, i, record)
    unknown = sorted(set(record) - set(TYPE_FIELDS))
    if unknown:
        raise ValueError(f"{where}: unknown field {unknown[0]!r}; the fields are {', '.join(TYPE_FIELDS)}")
    if "A" not in record:
        raise ValueError(f"{where}: field 'A' is missing (the state matrix)")
    if "share" in record and "count" in record:
        raise ValueError(f"{where}: give share or count, not both")
    fields = {}
    for f in MATRIX_FIELDS:
        if f in record:
            if holds_bool(record[f]) or isinstance(record[f], (str, dict)):
                raise TypeError(f"{where}: field {f!r} must be a number or a list of numbers, got {record[f]!r}")
            fields[f] = record[f]
    B = fields.get("B")
    if isinstance(B, list) and B and not any(isinstance(b, list) for b in B):
        fields["B"] = [[b] for b in B]  # n numbers: one input (m = 1)
    n = len(record["A"]) if isinstance(record["A"], list) else 1
    if n > 1:  # a number (or nothing: 1) for an n x n weight or covariance means that times I
        for f in ("C_W", "Q", "x0_cov"):
            value = fields.get(f, 1.0)
            if isinstance(value, (int, float)):
                fields[f] = np.eye(n) * value
    name = record.get("name", "")
    if not isinstance(name, str):
        raise TypeError(f"{where}: field 'name' must be a string, got {name!r}")
    count = p = None
    try:
        if "share" in record:
            fields["share"] = check_real("field 'share'", record["share"], 0.0, 1.0, open_lo=True)
        if "count" in record:
            count = check_int("field 'count'", record["count"], 0)
        if "erasure_prob" in record:
            p = check_real("field 'erasure_prob'", record["erasure_prob"], 0.0, 1.0, open_hi=True)
        agent_type = AgentType(name=name, **fields)
        if not agent_type.spectral_radius <= MAX_SPECTRAL_RADIUS:
            raise ValueError(
                f"A must have spectral radius rho(A) <= {MAX_SPECTRAL_RADIUS:g} (the bounds square it), "
                f"got rho(A) = {agent_type.spectral_radius:.4g}"
            )
    except (TypeError, ValueError) as exc:
        message = str(exc)
        if not message.startswith("field "):
            message = f"field {message.split(' ', 1)[0]!r}: {message}"
        raise type(exc)(f"{where}: {message}") from None
    return agent_type, count, p


def types_from_records(records, source: str = "types") -> TypeSet:
    """A :class:`TypeSet` from ``[[types]]`` tables as dicts (a file's, or a saved model's).

    ``source`` starts every error message (the file name)."""
    if isinstance(records, dict) or not isinstance(records, (list, tuple)) or not records:
        raise TypeError(f"{source}: types must be a non-empty list of tables, got {records!r}")
    for i, r in enumerate(records):
        if not isinstance(r, dict):
            raise TypeError(f"{source}: type {i} must be a table of fields, got {r!r}")
    parsed = [_one(source, i, r) for i, r in enumerate(records)]
    types = [t for t, _, _ in parsed]
    counts = [c for _, c, _ in parsed]
    ps = [p for _, _, p in parsed]
    _all_or_none(source, records, "count", [c is not None for c in counts])
    _all_or_none(source, records, "share", ["share" in r for r in records])
    _all_or_none(source, records, "erasure_prob", [p is not None for p in ps])
    if counts[0] is not None:
        if sum(counts) < 1:
            raise ValueError(f"{source}: the counts sum to 0; a network needs at least one agent")
        types = [t.replace(share=c / sum(counts)) if c else t for t, c in zip(types, counts)]
    elif "share" in records[0]:
        shares = [t.share for t in types]
        if not math.isclose(sum(shares), 1.0, rel_tol=0, abs_tol=1e-9):
            raise ValueError(
                f"{source}: the types' shares must sum to 1, got {shares} (sum {sum(shares):.12g}); "
                "give counts to fix N exactly"
            )
    else:
        types = [t.replace(share=1.0 / len(types)) for t in types]
    return TypeSet(
        types=tuple(types),
        counts=None if counts[0] is None else tuple(counts),
        erasure_probs=None if ps[0] is None else tuple(ps),
    )


def _all_or_none(source: str, records, field: str, present: list[bool]) -> None:
    if any(present) and not all(present):
        i = present.index(False)
        raise ValueError(f"{_where(source, i, records[i])}: field {field!r} is missing (the other types give it)")


def type_records(network: Network) -> list[dict]:
    """The network's types as ``[[types]]`` tables (plain lists and numbers, JSON- and TOML-able):
    name, the matrices, count and erasure_prob of each type; :func:`types_from_records` of them
    gives the network's types, counts and links back."""
    out = []
    for t, c, p in zip(network.types, network.counts, network.erasure_probs):
        d = {"name": t.name}
        d.update({f: np.asarray(getattr(t, f)).tolist() for f in MATRIX_FIELDS})
        d.update(count=int(c), erasure_prob=float(p))
        out.append(d)
    return out
