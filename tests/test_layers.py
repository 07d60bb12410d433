"""The package's layers import one way, and no private name crosses a module.

Layers, bottom to top: model -> theory -> core -> policies -> envs -> integrations ->
evaluation -> cli. A module may import its own layer and the layers below it. Loaders that sit
above the module naming them (``sb3:PATH``, Gymnasium entry points) are named by an entry-point
string and imported when called, as Gymnasium's registry does.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "matbp_envs"
LAYERS = ("model", "theory", "core", "policies", "envs", "integrations", "evaluation", "cli")
# The package front (``import matbp_envs``) re-exports the model, theory and policies and registers
# the envs by name: it sits with the envs.
ROOT_LEVEL = LAYERS.index("envs")
# Third-party packages that only the layers from the envs up may import.
FACE_ONLY = ("gymnasium", "pettingzoo", "torch", "stable_baselines3", "supersuit", "ray", "matplotlib")
# The compiler of the fast core: imported by the core's kernels only (optional there), and by the
# backend's probe of whether it works.
CORE_ONLY = {"numba": ("matbp_envs.core.kernels", "matbp_envs.core.backend")}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _level(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "matbp_envs":
        return None
    if len(parts) == 1:
        return ROOT_LEVEL
    return LAYERS.index(parts[1]) if parts[1] in LAYERS else None


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(tree: ast.AST):
    """(line, imported module, names imported from it) for every import, nested ones included."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, ()
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.lineno, node.module, tuple(a.name for a in node.names)


def test_every_module_is_in_a_layer():
    stray = [m for m in MODULES if _level(m) is None]
    assert not stray, f"modules outside the layer folders {LAYERS}: {stray}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_run_down_the_layers(module):
    tree = ast.parse(MODULES[module].read_text(), filename=str(MODULES[module]))
    level = _level(module)
    bad = []
    for line, target, names in _imports(tree):
        target_level = _level(target)
        if target_level is not None and target_level > level:
            bad.append(f"line {line}: {target} ({LAYERS[target_level]}) is above {LAYERS[level]}")
        if target.split(".")[0] in FACE_ONLY and level < LAYERS.index("envs"):
            bad.append(f"line {line}: {target} imported below the envs")
        if target.split(".")[0] in CORE_ONLY and module not in CORE_ONLY[target.split(".")[0]]:
            bad.append(f"line {line}: {target} imported outside {', '.join(CORE_ONLY[target.split('.')[0]])}")
    assert not bad, f"{module}: " + "; ".join(bad)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_private_name_crosses_a_module(module):
    tree = ast.parse(MODULES[module].read_text())
    bad = []
    aliases = {}
    for line, target, names in _imports(tree):
        if not target.startswith("matbp_envs"):
            continue
        bad += [f"line {line}: {target}.{n}" for n in names if n.startswith("_") and n != "__version__"]
        bad += [f"line {line}: {target}" for part in target.split(".") if part.startswith("_")]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("matbp_envs"):
            for a in node.names:
                aliases[a.asname or a.name] = f"{node.module}.{a.name}"
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("matbp_envs"):
                    aliases[a.asname or a.name.split(".")[0]] = a.name
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
            and isinstance(node.value, ast.Name)
            and node.value.id in aliases
            and aliases[node.value.id] in MODULES
        ):
            bad.append(f"line {node.lineno}: {aliases[node.value.id]}.{node.attr}")
    assert not bad, f"{module} uses private names of other modules: {bad}"


def test_theory_draws_no_random_numbers():
    for module, path in MODULES.items():
        if _level(module) == LAYERS.index("theory"):
            text = path.read_text()
            assert "np.random" not in text and "default_rng" not in text, module


@pytest.mark.parametrize(
    "module",
    [
        "matbp_envs.model",
        "matbp_envs.theory.relaxed",
        "matbp_envs.theory.nash",
        "matbp_envs.core.consensus",
        "matbp_envs.policies.schedulers",
    ],
)
def test_importing_a_layer_loads_no_layer_above_it(module):
    code = (
        f"import sys, {module}\nprint(sorted({{m.split('.')[1] for m in sys.modules if m.startswith('matbp_envs.')}}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=PACKAGE.parent
    ).stdout
    loaded = ast.literal_eval(out.strip())
    level = _level(module)
    above = [layer for layer in loaded if layer in LAYERS and LAYERS.index(layer) > level]
    assert not above, f"import {module} loads {above}"


def test_entry_point_strings_name_loaders_above_the_registry():
    """The policy registries name their trained-policy loaders by string: each resolves, and sits
    in the integrations layer (a string is how a lower layer may name a higher one)."""
    from matbp_envs.policies.controllers import SB3_CONTROLLER_LOADER
    from matbp_envs.policies.schedulers import SB3_SCHEDULER_LOADER

    for target in (SB3_SCHEDULER_LOADER, SB3_CONTROLLER_LOADER):
        module, name = target.split(":")
        assert _level(module) == LAYERS.index("integrations"), target
        assert callable(getattr(importlib.import_module(module), name)), target
