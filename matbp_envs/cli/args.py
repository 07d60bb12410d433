"""Argument parsing shared by the ``matbp`` command and the scripts in ``train/`` and ``baselines/``.

Bad values end in one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import stat
import tempfile
from decimal import Decimal, InvalidOperation

import numpy as np

from matbp_envs.model import PRESETS, Network, TypeSet, make_network, read_types

__all__ = [
    "Parser",
    "DefaultsHelpFormatter",
    "int_arg",
    "float_arg",
    "int_list_arg",
    "float_list_arg",
    "optional_arg",
    "seed_arg",
    "erasure_arg",
    "types_arg",
    "resolve_types_counts",
    "recorded_flags",
    "add_network_flags",
    "add_types_flags",
    "erasure_from_args",
    "check_network_flags",
    "network_from_args",
    "require_modules",
    "add_training_output_flags",
    "check_training_output_flags",
    "TRAIN_INSTALL",
    "check_seed_range",
    "check_slots",
    "check_output_file",
    "check_output_dir",
    "check_output_paths",
    "MAX_AGENTS",
    "MAX_SEEDS",
    "MAX_SLOTS",
    "MAX_AGENT_RUNS",
    "MAX_WORKERS",
    "SEED_MAX",
    "TRAIN_SEED_MAX",
]

TRAIN_INSTALL = "pip install torch==2.13.0 && pip install 'matbp-envs[train]'"

# Limits of the integer flags, checked before any work starts.
MAX_AGENTS = 10**6  # N
MAX_SEEDS = 10**4  # independent runs per point
MAX_SLOTS = 10**6  # burn-in + horizon of one run (the game's MFE holds every slot)
MAX_AGENT_RUNS = 10**7  # runs x N simulated in one batch (memory grows with it)
MAX_WORKERS = 256
SEED_MAX = 2**63 - 1  # the harness holds seeds as int64
TRAIN_SEED_MAX = 2**32 - 1  # SB3 and RLlib seed numpy's global generator, which takes 32 bits


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line and exit status 2 (no usage dump)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)  # --capacity must not silently mean --capacity-ratio
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())}\n")


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` with every flag's default: "(default: X)" is appended unless the help already
    says what the default is (a None default means what only the help can say, a switch's False
    nothing)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default is None or action.default is False:
            return text
        return super()._get_help_string(action)


def _show(value: int) -> str:
    return next((f"2**{e} - 1" for e in (32, 63) if value == 2**e - 1), str(value))


def _quote(text: str) -> str:
    return repr(text) if len(text) <= 40 else repr(text[:37] + "...")


def _integer(text: str) -> int | None:
    """``text`` as an integer: plain digits, or a decimal like 1e6 or 2.5e3 that is a whole number."""
    text = text.strip()
    try:
        return int(text)
    except ValueError:
        pass
    try:
        d = Decimal(text)
    except InvalidOperation:
        return None
    if not d.is_finite() or d != d.to_integral_value():
        return None
    if d.adjusted() > 40:  # beyond every limit; int() of 1e999999999 would take forever
        return 10**41 if d > 0 else -(10**41)
    return int(d)


def _int_range(lo: int | None, hi: int | None) -> str:
    if hi is None:
        return "" if lo is None else f" >= {lo}"
    return f" <= {_show(hi)}" if lo is None else f" in [{lo}, {_show(hi)}]"


def int_arg(lo: int | None = None, hi: int | None = None):
    """argparse type: an integer in [lo, hi] (1e6 and the like accepted when whole)."""

    def parse(text: str) -> int:
        value = _integer(text)
        if value is None or (lo is not None and value < lo) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"expected an integer{_int_range(lo, hi)}, got {_quote(text)}")
        return value

    return parse


def seed_arg(hi: int = SEED_MAX):
    """argparse type: a seed, an integer in [0, hi]."""
    return int_arg(0, hi)


def float_arg(lo: float | None = None, hi: float | None = None, open_lo: bool = False, open_hi: bool = False):
    """argparse type: a finite number in [lo, hi] (open ends with ``open_lo`` / ``open_hi``)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {_quote(text)}") from None
        if not np.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {_quote(text)}")
        low_bad = lo is not None and (value <= lo if open_lo else value < lo)
        high_bad = hi is not None and (value >= hi if open_hi else value > hi)
        if low_bad or high_bad:
            if lo is not None and hi is not None:
                wanted = f"a number in {'(' if open_lo else '['}{lo:g}, {hi:g}{')' if open_hi else ']'}"
            elif lo is not None:
                wanted = "a positive number" if (open_lo and lo == 0) else f"a number {'>' if open_lo else '>='} {lo:g}"
            else:
                wanted = f"a number {'<' if open_hi else '<='} {hi:g}"
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {value:g}")
        return value

    return parse


def int_list_arg(lo: int | None = None, hi: int | None = None, distinct: bool = False):
    """argparse type: comma-separated integers, each in [lo, hi] (and all different with ``distinct``)."""

    def parse(text: str) -> list[int]:
        items = [v for v in text.split(",") if v.strip()]
        values = [_integer(v) for v in items]
        if not values or None in values:
            raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {_quote(text)}")
        if (lo is not None and min(values) < lo) or (hi is not None and max(values) > hi):
            raise argparse.ArgumentTypeError(f"expected integers{_int_range(lo, hi)}, got {_quote(text)}")
        if distinct and len(set(values)) < len(values):
            twice = next(v for v in values if values.count(v) > 1)
            raise argparse.ArgumentTypeError(f"expected different integers, got {twice} twice in {_quote(text)}")
        return values

    return parse


def float_list_arg(lo: float | None = None, open_lo: bool = False):
    """argparse type: comma-separated finite numbers, each as :func:`float_arg` checks them."""
    one = float_arg(lo, open_lo=open_lo)

    def parse(text: str) -> list[float]:
        values = [one(v) for v in text.split(",") if v.strip()]
        if not values:
            raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {_quote(text)}")
        return values

    return parse


def optional_arg(parse_value):
    """argparse type: ``none``/``off`` for None, else ``parse_value``."""

    def parse(text: str):
        return None if text.lower() in ("none", "off") else parse_value(text)

    return parse


def erasure_arg(text: str) -> float | list[float]:
    """argparse type: one erasure probability in [0, 1) (every type), or one per type, comma-separated."""
    one = float_arg(0.0, 1.0, open_hi=True)
    values = [one(v.strip()) for v in text.split(",")]
    return values[0] if len(values) == 1 else values


def types_arg(text: str) -> TypeSet:
    """argparse type: a types file (TOML), read and checked (:func:`~matbp_envs.model.read_types`)."""
    try:
        return read_types(text)
    except (ValueError, TypeError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


class _Given(argparse.Action):
    """Stores the value and notes that the flag was given (a types file with counts fixes N)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        setattr(namespace, f"{self.dest}_given", True)


ERASURE_HELP = (
    "erasure probability p: one value for every type, or one per type (comma-separated, e.g. "
    "0.1,0.2,0.4); default: the --types file's, else 0.2"
)


def add_types_flags(g) -> None:
    """--preset or --types FILE.toml, and --erasure (one p, or one per type)."""
    which = g.add_mutually_exclusive_group()
    which.add_argument("--preset", choices=sorted(PRESETS), help="named agent types (default: paper)")
    which.add_argument(
        "--types",
        type=types_arg,
        metavar="FILE.toml",
        help="agent types from a TOML file of [[types]] tables (docs/cli.md; the paper preset: "
        "matbp_envs/model/presets/paper.toml; default: the --preset types)",
    )
    g.add_argument("--erasure", type=erasure_arg, help=ERASURE_HELP)


def add_network_flags(p: argparse.ArgumentParser, n_agents: int = 100, capacity_ratio: float = 0.25) -> None:
    """--preset/--types --n-agents --capacity --capacity-ratio --erasure (checked again by make_network);
    ``n_agents`` and ``capacity_ratio`` are the defaults the help states (the caller applies alpha:
    :func:`check_network_flags`)."""
    g = p.add_argument_group("network")
    add_types_flags(g)
    p.set_defaults(resolve_network=resolve_types_counts)
    g.add_argument(
        "--n-agents",
        type=int_arg(1, MAX_AGENTS),
        default=n_agents,
        action=_Given,
        help="N (default: a --types file's counts, else %(default)s)",
    )
    g.add_argument("--capacity", type=int_arg(1, MAX_AGENTS), help="C (default: round(alpha N))")
    g.add_argument(
        "--capacity-ratio",
        type=float_arg(0.0, 1.0, open_lo=True, open_hi=True),
        help=f"alpha with C = round(alpha N) (default: {capacity_ratio} unless --capacity is given)",
    )


def check_network_flags(p: argparse.ArgumentParser, args, default_ratio: float | None = None) -> None:
    """Cross-flag checks of the network flags (one-line errors); ``default_ratio`` sets alpha when
    neither --capacity nor --capacity-ratio is given."""
    if args.capacity is not None and args.capacity_ratio is not None:
        p.error("give --capacity or --capacity-ratio, not both")
    try:
        resolve_types_counts(args)
    except ValueError as exc:
        p.error(str(exc))
    if default_ratio is not None and args.capacity is None and args.capacity_ratio is None:
        args.capacity_ratio = default_ratio


def resolve_types_counts(args) -> None:
    """A --types file with counts fixes N: set ``args.n_agents`` to their sum (ValueError if
    --n-agents says otherwise)."""
    types = getattr(args, "types", None)
    if types is None or types.counts is None:
        return
    if getattr(args, "n_agents_given", False) and args.n_agents != types.n_agents:
        raise ValueError(
            f"--n-agents {args.n_agents}, but the --types file's counts {list(types.counts)} make "
            f"N = {types.n_agents}: leave --n-agents out, or give shares in the file"
        )
    if types.n_agents > MAX_AGENTS:
        raise ValueError(
            f"--types: the file's counts {list(types.counts)} make N = {types.n_agents}, above the "
            f"limit of {MAX_AGENTS} agents"
        )
    args.n_agents = types.n_agents


# what the parser adds to the namespace for its own checks, not flags
_BOOKKEEPING = ("resolve_network", "n_agents_given")


def recorded_flags(args) -> dict:
    """A parsed command line as JSON, for a model's sidecar: every flag's value (numbers, strings
    and lists as they are, anything else, a types file say, as its ``str``), without the parser's
    own bookkeeping."""
    flags = {k: v for k, v in vars(args).items() if k not in _BOOKKEEPING}
    return json.loads(json.dumps(flags, default=str))


def erasure_from_args(args, types) -> float | list[float]:
    """--erasure, else the --types file's p, else 0.2; one value or one per type (ValueError naming
    --erasure otherwise)."""
    erasure = getattr(args, "erasure", None)
    if erasure is None:
        ts = getattr(args, "types", None)
        return 0.2 if ts is None or ts.erasure_probs is None else list(ts.erasure_probs)
    if isinstance(erasure, list) and len(erasure) != len(types):
        labels = ", ".join(t.label for t in types)
        raise ValueError(
            f"--erasure takes one value for every type or one per type ({len(types)}: {labels}), "
            f"got {len(erasure)} values"
        )
    return erasure


def network_from_args(args, n_agents: int | None = None) -> Network:
    """The network of the flags of :func:`add_network_flags` (``n_agents`` overrides N: then a
    types file's counts become shares)."""
    ts = getattr(args, "types", None)
    if ts is None:
        types = PRESETS["paper" if args.preset is None else args.preset]()
        counts = None
    else:
        resolve_types_counts(args)
        types, counts = ts.types, (ts.counts if n_agents is None else None)
    return make_network(
        n_agents=args.n_agents if n_agents is None else n_agents,
        capacity=args.capacity,
        capacity_ratio=args.capacity_ratio,
        erasure_prob=erasure_from_args(args, types),
        agent_types=types,
        counts=counts,
    )


def check_seed_range(first: int, count: int, first_flag: str, count_flag: str, maximum: int = SEED_MAX) -> None:
    """ValueError unless the seeds first .. first + count - 1 are all <= maximum."""
    if first + count - 1 > maximum:
        raise ValueError(f"{first_flag} {first} with {count_flag} {count} runs past the largest seed {_show(maximum)}")


def check_slots(burn_in: int, horizon: int, burn_in_flag: str = "--burn-in", horizon_flag: str = "--horizon") -> None:
    """ValueError unless burn-in + horizon slots of one run are within MAX_SLOTS."""
    if burn_in + horizon > MAX_SLOTS:
        raise ValueError(
            f"{burn_in_flag} {burn_in} + {horizon_flag} {horizon} slots exceed the limit of {MAX_SLOTS} slots per run"
        )


def _check_writable(folder: str, flag: str, path: str) -> None:
    """Create and remove a file in ``folder``: the one test that permissions, read-only mounts and
    the superuser all answer truthfully."""
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".matbp-probe-")
    except OSError as exc:
        raise ValueError(f"{flag} {path}: cannot write in {folder} ({exc.strerror or exc})") from None
    os.close(fd)
    os.remove(probe)


def check_output_file(path: str, flag: str, make_dirs: bool = False) -> None:
    """ValueError unless a file can be written at ``path``: its directory exists (or, with
    ``make_dirs``, can be made) and takes files. Nothing is left behind."""
    if not path.strip():
        raise ValueError(f"{flag} needs a file name, got {path!r}")
    if os.path.isdir(path):
        raise ValueError(f"{flag} {path}: is a directory, not a file")
    folder = os.path.dirname(os.path.abspath(path))
    if make_dirs:
        check_output_dir(folder, flag, shown=path)
        return
    if not os.path.isdir(folder):
        raise ValueError(f"{flag} {path}: no directory {folder}")
    _check_writable(folder, flag, path)


_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISSOCK, "a socket"),
)


def _not_regular(path: str) -> str | None:
    """What the existing ``path`` is when it is not a regular file (None if it is, or is absent)."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return None
    except OSError as exc:
        return f"cannot be examined ({exc.strerror or exc})"
    if stat.S_ISREG(mode):
        return None
    what = next((what for test, what in _KINDS if test(mode)), "something else")
    return f"is {what}, not a regular file"


def _special_target(path: str) -> str | None:
    """The first name under /dev (but /dev/shm) or /proc that ``path`` or its chain of symlinks
    reaches, if any: /dev/stdout is a link to /proc/self/fd/1, which resolves to whatever the
    output was redirected to, so writing a file through it would replace that file."""
    p = os.path.abspath(path)
    for _ in range(40):  # the kernel's own limit on a chain of links
        if p == "/proc" or p.startswith("/proc/") or (p.startswith("/dev/") and not p.startswith("/dev/shm/")):
            return p
        if not os.path.islink(p):
            return None
        p = os.path.abspath(os.path.join(os.path.dirname(p), os.readlink(p)))
    return None


def check_output_paths(outputs) -> None:
    """ValueError unless every ``(flag, path)`` of ``outputs`` can be written as a regular file
    and no two name the same file.

    Paths are compared after resolving symlinks (a symlink to a regular file is written through,
    so it counts as its target); an existing path that is not a regular file (a device, a
    directory, a FIFO) is refused, since writing a file there would replace or bypass it, and so is
    a path under /dev or /proc or a link to one (/dev/stdout), whatever it resolves to.
    """
    seen: dict[str, tuple[str, str]] = {}
    for flag, path in outputs:
        if not path.strip():
            raise ValueError(f"{flag} needs a file name, got {path!r}")
        special = _special_target(path)
        if special is not None:
            shown = path if special == os.path.abspath(path) else f"{path} (-> {special})"
            raise ValueError(
                f"{flag} {shown}: is a device or a process's open file, not a regular file: give a file path"
            )
        real = os.path.realpath(path)
        what = _not_regular(real)
        if what is not None:
            shown = path if real == os.path.abspath(path) else f"{path} (-> {real})"
            raise ValueError(f"{flag} {shown}: {what}")
        if real in seen:
            other_flag, other = seen[real]
            raise ValueError(f"{flag} {path} and {other_flag} {other} are the same file ({real}): give another path")
        seen[real] = (flag, path)
        check_output_file(real, flag)


def check_output_dir(path: str, flag: str, shown: str | None = None) -> None:
    """ValueError unless ``path`` is, or can be made, a directory that takes files (nothing is created)."""
    shown = path if shown is None else shown
    if not path.strip():
        raise ValueError(f"{flag} needs a directory name, got {path!r}")
    folder = os.path.abspath(path)
    while not os.path.exists(folder):
        folder = os.path.dirname(folder)
    if not os.path.isdir(folder):
        raise ValueError(f"{flag} {shown}: {folder} is a file, not a directory")
    _check_writable(folder, flag, shown)


def require_modules(p: argparse.ArgumentParser, modules, install: str = TRAIN_INSTALL) -> None:
    """A one-line parser error naming the first of ``modules`` that is not installed."""
    for mod in modules:
        if importlib.util.find_spec(mod) is None:
            p.error(f"{mod} is not installed: {install}")


def add_training_output_flags(p: argparse.ArgumentParser, out: str, checkpoint_freq: int, unit: str) -> None:
    """The training scripts' output flags: the model path, checkpoints every ``checkpoint_freq``
    ``unit`` (env steps or agent-steps), TensorBoard, the progress bar and SB3's tables."""
    g = p.add_argument_group("output")
    g.add_argument("--out", default=out, help="model path (OUT.zip + OUT.json)")
    g.add_argument("--checkpoint-dir", help="save checkpoints (zip + json) here (default: no checkpoints)")
    g.add_argument("--checkpoint-freq", type=int_arg(1), default=checkpoint_freq, help=f"{unit} between checkpoints")
    g.add_argument(
        "--tensorboard", metavar="DIR", help="TensorBoard log directory (needs tensorboard; default: no log)"
    )
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.add_argument("--verbose", action="store_true", help="print SB3's training tables")


def check_training_output_flags(p: argparse.ArgumentParser, args) -> None:
    """Before any training: TensorBoard importable when asked for, and every output writable."""
    if args.tensorboard and importlib.util.find_spec("tensorboard") is None:
        p.error("--tensorboard needs the tensorboard package (pip install tensorboard)")
    try:
        check_output_file(args.out, "--out", make_dirs=True)
        for flag in ("checkpoint_dir", "tensorboard"):
            if getattr(args, flag):
                check_output_dir(getattr(args, flag), "--" + flag.replace("_", "-"))
    except (ValueError, TypeError) as exc:
        p.error(str(exc))


def add_consensus_normalization_flags(p: argparse.ArgumentParser) -> None:
    """The game's transforms of observations, actions and rewards (the fields of
    :class:`~matbp_envs.envs.consensus_wrappers.ConsensusNormalization`, with its defaults) as flags."""
    from matbp_envs.envs.consensus_wrappers import AGE_MODES, TIME_MODES

    g = p.add_argument_group("normalisation (matbp_envs.envs.consensus_wrappers)")
    g.add_argument("--z-scale", type=float_arg(0.0, open_lo=True), default=10.0, help="Z is divided by it")
    g.add_argument(
        "--z-clip", type=optional_arg(float_arg(0.0, open_lo=True)), default=10.0, help="clip of Z / z_scale (or none)"
    )
    g.add_argument("--age-norm", choices=AGE_MODES, default="log", help="AoI transform")
    g.add_argument("--time-feature", choices=TIME_MODES, default="decay", help="k / horizon transform")
    g.add_argument(
        "--time-scale",
        type=float_arg(0.0, open_lo=True),
        default=10.0,
        help="slots of the 'decay' time feature exp(-k / time_scale)",
    )
    g.add_argument(
        "--action-scale",
        type=float_list_arg(0.0, open_lo=True),
        default=[100.0],
        help="U = a x scale, a in [-1, 1]: one value, or one per type (comma-separated)",
    )
    g.add_argument(
        "--cost-scale", type=float_arg(0.0, open_lo=True), default=100.0, help="reward = -g(cost / cost_scale)"
    )
    g.add_argument(
        "--reward-knee",
        type=optional_arg(float_arg(0.0, open_lo=True)),
        default=100.0,
        help="knee of g in units of cost_scale (or none: exact rescaled cost)",
    )


def consensus_normalization_from_args(args) -> dict:
    """The fields of a ConsensusNormalization from the flags of :func:`add_consensus_normalization_flags`."""
    return {
        "z_scale": args.z_scale,
        "z_clip": args.z_clip,
        "age_mode": args.age_norm,
        "time_mode": args.time_feature,
        "time_scale": args.time_scale,
        "action_scale": tuple(args.action_scale),
        "cost_scale": args.cost_scale,
        "knee": args.reward_knee,
    }
