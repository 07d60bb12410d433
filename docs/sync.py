#!/usr/bin/env python
"""Rewrite the docstring blocks of the Markdown pages from the code.

A page includes a docstring between two markers::

    <!-- begin docstring matbp_envs.envs.scheduling_v0:SchedulingEnv -->
    ...
    <!-- end docstring -->

(``module:`` alone names the module's docstring), and this script replaces what lies between them
with ``inspect.getdoc`` of the named object, so the page never holds a copy of its own.
``tests/test_docs.py`` fails while a block is stale.

    python docs/sync.py            # rewrite README.md and docs/**/*.md
    python docs/sync.py --check    # only list the stale blocks (exit status 1 if any)
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this clone's package, not an installed copy

# The body runs from the line after the begin marker to the end marker's line (empty when new).
BLOCK = re.compile(
    r"^(<!-- begin docstring (?P<name>[\w.]+:[\w.]*) -->\n)(?P<body>.*?)^(<!-- end docstring -->)$",
    re.DOTALL | re.MULTILINE,
)


def docstring(name: str) -> str:
    module, _, qualname = name.partition(":")
    obj = importlib.import_module(module)
    for part in filter(None, qualname.split(".")):  # "module:" is the module's docstring
        obj = getattr(obj, part)
    doc = inspect.getdoc(obj)
    if not doc:
        raise ValueError(f"{name} has no docstring")
    return doc


def sync(path: Path, check: bool) -> list[str]:
    """Rewrite (or, with ``check``, only compare) the blocks of one page; returns the stale names."""
    text = path.read_text()
    stale = []

    def replace(match: re.Match) -> str:
        doc = docstring(match["name"]) + "\n"
        if match["body"] != doc:
            stale.append(match["name"])
        return match.group(1) + doc + match.group(4)

    new = BLOCK.sub(replace, text)
    if stale and not check:
        path.write_text(new)
    return stale


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("pages", nargs="*", type=Path, help="Markdown files (default: README.md, docs/**/*.md)")
    p.add_argument("--check", action="store_true", help="change nothing; exit 1 if a block is stale")
    args = p.parse_args(argv)
    pages = args.pages or [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    stale = {str(page): s for page in pages if (s := sync(page, args.check))}
    for page, names in stale.items():
        print(f"{page}: {'stale' if args.check else 'rewrote'} {', '.join(names)}")
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
