"""Argument checks shared by every public constructor and function: errors name the argument."""

from __future__ import annotations

import functools
import math
import numbers
import warnings

import numpy as np

__all__ = [
    "check_choice",
    "check_int",
    "check_int_sequence",
    "check_real",
    "check_real_array",
    "check_seed",
    "holds_bool",
    "renamed_keyword",
    "renamed_attribute",
]


def check_choice(name: str, value, choices):
    """The one of ``choices`` that ``value`` is, or a ValueError naming ``name``, the value and
    the choices. A value only matches a choice of its own type (so an array or a bool never
    matches a string, and comparing never raises)."""
    for choice in choices:
        if value is choice or (isinstance(value, type(choice)) and value == choice):
            return choice
    raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")


def check_int(name: str, value, minimum: int | None = None) -> int:
    """``value`` as an int (integral floats accepted), or an error naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, (float, np.floating)) and float(value).is_integer():
            value = int(value)
        else:
            raise TypeError(f"{name} must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def check_int_sequence(name: str, value, minimum: int | None = None) -> tuple[int, ...]:
    """``value`` as a tuple of ints (a list, tuple or 1-D array), or an error naming ``name``."""
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__iter__") or np.ndim(value) != 1:
        raise TypeError(f"{name} must be a sequence of integers (a list, tuple or 1-D array), got {value!r}")
    return tuple(check_int(name, v, minimum) for v in value)


def check_real(
    name: str, value, lo: float | None = None, hi: float | None = None, *, open_lo: bool = False, open_hi: bool = False
) -> float:
    """``value`` as a finite float in the given range (a real number, not a bool), or an error naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    low_bad = lo is not None and (value <= lo if open_lo else value < lo)
    high_bad = hi is not None and (value >= hi if open_hi else value > hi)
    if low_bad or high_bad:
        left = "(" if open_lo else "["
        right = ")" if open_hi else "]"
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        raise ValueError(f"{name} must be in {left}{lo_s}, {hi_s}{right}, got {value:g}")
    return value


_FLOAT64_MAX = float(np.finfo(np.float64).max)


def holds_bool(value) -> bool:
    """A bool anywhere in ``value``: a bool, a bool array, or lists / tuples holding one (numpy
    turns bools mixed with numbers into 0 and 1 without a word)."""
    if isinstance(value, (bool, np.bool_)):
        return True
    if isinstance(value, np.ndarray):
        return value.dtype == np.bool_
    return isinstance(value, (list, tuple)) and any(map(holds_bool, value))


def _objects_as_floats(name: str, arr: np.ndarray) -> np.ndarray:
    """An object array of real numbers (e.g. Python ints beyond int64) as float64, huge values
    saturated at the largest float64 (finite, so a later clip still applies)."""
    flat = arr.reshape(-1)
    for v in flat:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real):
            raise TypeError(f"{name} must hold real numbers (int or float), got {type(v).__name__} {v!r}")
    # v != v: NaN, found without converting (a huge int would overflow float())
    return np.array(
        [math.nan if v != v else float(max(-_FLOAT64_MAX, min(_FLOAT64_MAX, v))) for v in flat], dtype=np.float64
    ).reshape(arr.shape)


def _describe(value) -> str:
    if isinstance(value, np.ndarray):
        return f"an array of dtype {value.dtype}"
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 60 else text[:57] + '...'}"


def check_real_array(
    name: str, value, shape: tuple | None = None, lo: float | None = None, hi: float | None = None
) -> np.ndarray:
    """``value`` as a float array of real numbers, finite values clipped to [lo, hi].

    Floating arrays keep their dtype; integers become float64. TypeError (naming ``name``) for
    entries that are not real numbers: bool, complex, strings, other objects; ValueError for a
    shape other than ``shape`` or for NaN / inf (checked before the clip, which would hide inf).
    """
    arr = value
    if not isinstance(value, np.ndarray):
        try:
            arr = np.asarray(value)
        except ValueError:  # ragged nesting
            raise ValueError(f"{name} must be an array of shape {shape}, got the ragged {_describe(value)}") from None
        if arr.dtype.kind in "iuf" and isinstance(value, (list, tuple)) and holds_bool(value):
            raise TypeError(f"{name} must hold real numbers (int or float), got a bool in {_describe(value)}")
    kind = arr.dtype.kind
    if kind == "O":
        arr = _objects_as_floats(name, arr)
    elif kind not in "iuf":
        raise TypeError(
            f"{name} must hold real numbers (int or float), got "
            f"{_describe(value if isinstance(value, np.ndarray) or arr.ndim == 0 else arr)}"
        )
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {arr.shape}")
    if arr.dtype.kind != "f":
        arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite; got NaN or inf")
    if lo is not None or hi is not None:
        arr = np.clip(arr, lo, hi)
    return arr


def check_seed(name: str, seed, allow_none: bool = True) -> int | None:
    """A seed as Gymnasium takes it: None (if allowed) or a non-negative integer of any size
    (numpy integers too; not a bool, not a float)."""
    allowed = "None or a non-negative integer" if allow_none else "a non-negative integer"
    if seed is None and allow_none:
        return None
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"{name} must be {allowed}, got {seed!r}")
    if seed < 0:
        raise ValueError(f"{name} must be {allowed}, got {seed}")
    return int(seed)


def renamed_keyword(old: str, new: str):
    """Decorate a function (or an ``__init__``) whose keyword ``old`` became ``new``: ``old=`` still
    works, with a ``DeprecationWarning``; both at once is a TypeError, as a repeated argument is."""

    def decorate(func):
        name = func.__qualname__.removesuffix(".__init__")

        @functools.wraps(func)
        def wrapper(*args, **kwargs):
            if old in kwargs:
                if new in kwargs:
                    raise TypeError(f"{name}() got both {old}= and {new}=; {old}= is the old name of {new}=")
                warnings.warn(
                    f"{name}(): {old}= is now {new}= (the same setting); {old}= will be removed",
                    DeprecationWarning,
                    stacklevel=2,
                )
                kwargs[new] = kwargs.pop(old)
            return func(*args, **kwargs)

        return wrapper

    return decorate


def renamed_attribute(old: str, new: str) -> property:
    """A read-only property ``old`` that gives ``new``, with a ``DeprecationWarning``."""

    def get(self):
        warnings.warn(
            f"{type(self).__name__}.{old} is now .{new}; .{old} will be removed", DeprecationWarning, stacklevel=2
        )
        return getattr(self, new)

    return property(get, doc=f"Deprecated: the old name of :attr:`{new}`.")
