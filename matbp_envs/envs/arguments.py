"""The envs' constructors take their first argument by position and the rest by keyword
(Gymnasium's convention), in one order shared by both envs; calls written for the old positional
orders keep working, with a ``DeprecationWarning``."""

from __future__ import annotations

import functools
import warnings

__all__ = ["keyword_only_after_first"]


def keyword_only_after_first(legacy: tuple[str, ...]):
    """Decorate an env's ``__init__(self, first, *, ...)``: extra positional arguments are read in
    the ``legacy`` order (the signature the env had, first argument included), with a
    ``DeprecationWarning``, and a name given both ways is a TypeError, as Python's own calls do."""

    def decorate(init):
        name = init.__qualname__.removesuffix(".__init__")

        @functools.wraps(init)
        def wrapper(self, *args, **kwargs):
            if len(args) > 1:
                if len(args) > len(legacy):
                    raise TypeError(f"{name}() takes at most {len(legacy)} positional arguments ({len(args)} given)")
                names = legacy[1 : len(args)]
                for key in names:
                    if key in kwargs:
                        raise TypeError(f"{name}() got multiple values for argument {key!r}")
                warnings.warn(
                    f"{name}(): pass {', '.join(names)} by keyword; arguments after {legacy[0]} are keyword-only "
                    "(positional ones are read in the old order, which differs from the documented one)",
                    DeprecationWarning,
                    stacklevel=2,
                )
                kwargs.update(zip(names, args[1:]))
                args = args[:1]
            return init(self, *args, **kwargs)

        return wrapper

    return decorate
