"""The package's layer order (docs/architecture.md): imports run one way, from higher layers to lower.

Every module of ``cyclecorr`` is parsed with ``ast`` and each ``cyclecorr.*`` import is collected,
including those inside functions (the lazy imports that keep commands fast), so a violation cannot
hide behind a deferred import.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "cyclecorr"

# Lowest first. A module may import its own part and the parts of lower layers, never a higher
# layer and never another part of its own layer.
LAYERS: list[tuple[str, ...]] = [
    ("cyclecorr", "cache", "checks", "conf", "files", "names"),  # the small helpers, one job each
    ("ops",),
    ("geometry",),
    ("models",),
    ("losses",),
    ("data",),
    ("foreground",),
    ("sim",),
    ("eval",),
    ("train",),
    ("api", "export", "prepare", "registry"),
    ("grasp", "viz"),
    ("demo",),
    ("commands",),
    ("cli",),
    ("__main__",),  # ``python -m cyclecorr``: the entry point again
]
RANK = {part: i for i, parts in enumerate(LAYERS) for part in parts}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def part_of(module: str) -> str:
    """``cyclecorr.data.images`` -> ``data``; ``cyclecorr`` -> ``cyclecorr`` (the package root)."""
    names = module.split(".")
    return names[1] if len(names) > 1 else names[0]


def imports_of(path: Path) -> set[str]:
    """Every ``cyclecorr`` module imported anywhere in the file (absolute and relative imports)."""
    module = module_name(path)
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    return imports_in(path.read_text(encoding="utf-8"), package)


def imports_in(source: str, package: str) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the importing package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.add(target)
            # ``from cyclecorr import conf`` imports a part, not just the package root
            if target == "cyclecorr":
                found.update(f"cyclecorr.{alias.name}" for alias in node.names if (PACKAGE / alias.name).exists()
                             or (PACKAGE / f"{alias.name}.py").exists())
    return {name for name in found if name == "cyclecorr" or name.startswith("cyclecorr.")}


MODULES = sorted(PACKAGE.rglob("*.py"))
GRAPH = {module_name(p): imports_of(p) for p in MODULES}


def test_every_part_has_a_layer():
    parts = {part_of(m) for m in GRAPH}
    assert parts <= set(RANK), f"parts without a layer in LAYERS: {sorted(parts - set(RANK))}"
    assert len(GRAPH) > 50  # the walk found the package


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_no_module_imports_a_higher_layer(module):
    own = part_of(module)
    bad = []
    for target in sorted(GRAPH[module]):
        other = part_of(target)
        if other == own or (target == "cyclecorr" and own != "cyclecorr"):
            continue  # inside its own part, or the package root (``__version__``)
        if RANK[other] >= RANK[own]:
            bad.append(f"{target} ({other}: layer {RANK[other]} >= {own}: layer {RANK[own]})")
    assert not bad, f"{module} imports upwards or sideways: {bad}"


def test_eval_never_imports_train():
    offenders = {m: sorted(t for t in ts if part_of(t) == "train") for m, ts in GRAPH.items() if part_of(m) == "eval"}
    assert not {m: t for m, t in offenders.items() if t}


def test_only_cli_imports_commands_and_cli():
    for module, targets in GRAPH.items():
        own = part_of(module)
        for target in targets:
            if part_of(target) == "cli":
                assert own in ("cli", "__main__"), f"{module} imports {target}"
            if part_of(target) == "commands":
                assert own in ("cli", "commands"), f"{module} imports {target}"


def test_the_checker_sees_deferred_and_relative_imports():
    """A deferred import counts: ``data`` importing ``foreground`` inside a function is caught."""
    source = (
        "import os\n"
        "def f():\n"
        "    from cyclecorr.foreground import compute_masks\n"
        "    import cyclecorr.train.run\n"
        "    from ..conf import merge_conf\n"
        "    from . import images\n"
    )
    found = imports_in(source, "cyclecorr.data")
    assert found == {"cyclecorr.foreground", "cyclecorr.train.run", "cyclecorr.conf", "cyclecorr.data"}
    assert {part_of(m) for m in found} - {"data", "conf"} == {"foreground", "train"}
