"""The import layers of docs/ARCHITECTURE.md: each package imports only the layers below it."""

from __future__ import annotations

import ast
from pathlib import Path

import torchrl_extoken

ROOT = Path(torchrl_extoken.__file__).parent

# what each top-level unit may import (docs/ARCHITECTURE.md, "Layers")
_BASE = {"utils", "validation", "progress"}  # layer 0: importable by every layer
ALLOWED = {
    "utils": set(),
    "validation": set(),
    "progress": set(),
    "envs": _BASE,
    "transforms": _BASE,
    "tokens": _BASE | {"envs"},
    "modules": _BASE | {"transforms"},
    "objectives": _BASE | {"modules"},
    "checkpoint": _BASE | {"tokens"},
    "evaluation": _BASE | {"envs", "transforms", "tokens"},
    "analysis": _BASE | {"envs", "transforms", "tokens", "modules", "evaluation"},
    "training": _BASE | {"envs", "transforms", "tokens", "modules", "objectives",
                         "checkpoint", "evaluation", "analysis"},
}


def _unit(path: Path) -> str:
    rel = path.relative_to(ROOT)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imports(path: Path) -> set[str]:
    """Top-level units of torchrl_extoken that ``path`` imports."""
    pkg = path.relative_to(ROOT).parent.parts
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = list(pkg[: len(pkg) - node.level + 1])
            target = base + (node.module.split(".") if node.module else [])
            out |= {target[0]} if target else {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("torchrl_extoken."):
            out.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[1] for a in node.names
                    if a.name.startswith("torchrl_extoken.")}
    return out


def test_every_unit_imports_only_the_layers_below_it():
    seen, bad = set(), []
    for path in sorted(ROOT.rglob("*.py")):
        unit = _unit(path)
        if unit in ("__init__", "recipes"):  # recipes is the top layer: it may import all
            continue
        seen.add(unit)
        for target in _imports(path) - {unit}:
            if target not in ALLOWED.get(unit, set()):
                bad.append(f"{path.relative_to(ROOT)} imports {target}")
    assert not bad, "imports against docs/ARCHITECTURE.md:\n" + "\n".join(bad)
    assert seen <= set(ALLOWED), f"units missing from the layer table: {seen - set(ALLOWED)}"
