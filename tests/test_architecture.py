"""The package's shape, file by file: layers, no import cycle, no private reach-in, sizes,
and docs/ARCHITECTURE.md kept in step with the tree (its file table and public imports).
"""

from __future__ import annotations

import ast
import importlib
import re
import sys
from pathlib import Path

import torchrl_extoken

ROOT = Path(torchrl_extoken.__file__).parent
REPO = ROOT.parent
DOC = REPO / "docs" / "ARCHITECTURE.md"
MAX_FILE_LINES = 600
MAX_FUNCTION_CODE_LINES = 120

# what each top-level unit may import (docs/ARCHITECTURE.md, "Layers")
_BASE = {"utils", "validation", "arguments", "progress", "manifest"}  # layer 0: importable by every layer
ALLOWED = {
    "utils": set(),
    "manifest": set(),
    "validation": set(),
    "arguments": {"validation"},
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


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


FILES = {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _import_targets(module: str, path: Path):
    """(imported module, imported name) for every import in ``path``, deferred ones too."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + (node.module.split(".") if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                yield target, alias.name
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None


def _edges(module: str) -> set[str]:
    """The files of ours that ``module`` imports: a submodule, else the module itself."""
    out = set()
    for target, name in _import_targets(module, FILES[module]):
        if f"{target}.{name}" in FILES:
            out.add(f"{target}.{name}")
        elif target in FILES:
            out.add(target)
    out.discard(module)
    return out


GRAPH = {module: _edges(module) for module in FILES}


def _unit(module: str) -> str:
    return module.split(".")[1] if module.count(".") else "__init__"


def test_every_unit_imports_only_the_layers_below_it():
    bad = []
    for module, targets in GRAPH.items():
        unit = _unit(module)
        if unit in ("__init__", "recipes"):  # recipes is the top layer: it may import all
            continue
        assert unit in ALLOWED, f"{unit} is missing from the layer table"
        bad += [f"{module} imports {t}" for t in targets
                if _unit(t) != unit and _unit(t) not in ALLOWED[unit]]
    assert not bad, "imports against docs/ARCHITECTURE.md:\n" + "\n".join(bad)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected sets of more than one file (Tarjan), each one an import cycle."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_file_level_import_cycle():
    # deferred imports count: a cycle that survives only through a function-level import is
    # still two files that cannot be understood, or moved, one without the other
    cycles = _cycles(GRAPH)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_no_underscore_name_crosses_a_module():
    bad = []
    for module, path in FILES.items():
        for target, name in _import_targets(module, path):
            if (target.startswith("torchrl_extoken") and name and name.startswith("_")
                    and not name.startswith("__")):
                bad.append(f"{module} imports {target}.{name}")
    assert not bad, "private names used across modules:\n" + "\n".join(bad)


def test_no_env_root_module_or_adapter_imports_the_suite():
    # envs/ by audience: a foreign env's user needs the contract, not our MuJoCo scenes and
    # experts. Followed through every file reached (deferred imports too); the package
    # __init__ files are not followed: importing any module runs them, and
    # torchrl_extoken.envs exports the whole folder on purpose.
    envs, suite = "torchrl_extoken.envs", "torchrl_extoken.envs.suite"
    checked = [m for m in GRAPH if m.startswith(envs + ".") and not m.startswith(suite)
               and (m.startswith(envs + ".adapters") or m.count(".") == 2)]
    assert f"{envs}.spec" in checked and f"{envs}.adapters.libero" in checked
    bad = []
    for start in checked:
        parent, todo = {start: None}, [start]
        while todo:
            here = todo.pop()
            for nxt in sorted(GRAPH[here] - {"torchrl_extoken", envs} - set(parent)):
                parent[nxt] = here
                if nxt == suite or nxt.startswith(suite + "."):
                    chain = [nxt]
                    while parent[chain[-1]] is not None:
                        chain.append(parent[chain[-1]])
                    bad.append(" -> ".join(reversed(chain)))
                else:
                    todo.append(nxt)
    assert not bad, "the env root or an adapter reaches the suite:\n" + "\n".join(bad)


def _code_lines(node: ast.AST, lines: list[str]) -> int:
    skip = set()
    for inner in ast.walk(node):
        body = getattr(inner, "body", None)
        if (isinstance(inner, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and body
                and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            skip |= set(range(body[0].lineno, body[0].end_lineno + 1))
    return sum(1 for i in range(node.lineno, node.end_lineno + 1)
               if i not in skip and lines[i - 1].strip()
               and not lines[i - 1].strip().startswith("#"))


def test_no_file_and_no_function_is_too_long():
    bad = []
    for module, path in FILES.items():
        text = path.read_text()
        lines = text.splitlines()
        if len(lines) > MAX_FILE_LINES:
            bad.append(f"{module}: {len(lines)} lines > {MAX_FILE_LINES}")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = _code_lines(node, lines)
                if n > MAX_FUNCTION_CODE_LINES:
                    bad.append(f"{module}.{node.name}: {n} code lines > "
                               f"{MAX_FUNCTION_CODE_LINES}")
    assert not bad, "\n".join(bad)


# ------------------------------------------------------------------ the document
def _doc_section(title: str) -> str:
    text = DOC.read_text()
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert match, f"docs/ARCHITECTURE.md has no section '## {title}'"
    return match.group(1)


def test_the_file_table_matches_the_tree():
    sys.path.insert(0, str(REPO / "scripts"))
    try:
        from architecture_files import file_table
    finally:
        sys.path.pop(0)
    assert _doc_section("Files").strip() == file_table(ROOT).strip(), (
        "docs/ARCHITECTURE.md's file table is stale: python scripts/architecture_files.py "
        "--write")


def _public_imports() -> dict[str, set[str]]:
    block = re.search(r"```python\n(.*?)```", _doc_section("Public imports"), re.S).group(1)
    names: dict[str, set[str]] = {}
    for node in ast.parse(block).body:
        assert isinstance(node, ast.ImportFrom), ast.unparse(node)
        names.setdefault(node.module, set()).update(a.name for a in node.names)
    return names


def test_the_public_imports_match_the_packages():
    sys.path.insert(0, str(REPO / "scripts"))
    try:
        from architecture_files import public_imports
    finally:
        sys.path.pop(0)
    block = re.search(r"```python\n(.*?)```", _doc_section("Public imports"), re.S).group(1)
    assert block == public_imports(), (
        "docs/ARCHITECTURE.md's public imports are stale: python scripts/architecture_files.py "
        "--write")


def test_every_public_import_works():
    for module, names in _public_imports().items():
        loaded = importlib.import_module(module)
        missing = [n for n in sorted(names) if not hasattr(loaded, n)]
        assert not missing, f"{module} lacks {missing}"


def _user_imports() -> list[tuple[str, str, str]]:
    """(where, module, name) of every ``from torchrl_extoken... import`` users are shown:
    the README's and the docs' Python blocks, and the examples."""
    pages = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    sources = [(p, "\n".join(re.findall(r"```python\n(.*?)```", p.read_text(), re.S)))
               for p in pages if p != DOC]
    sources += [(p, p.read_text()) for p in sorted((REPO / "examples").glob("*.py"))]
    out = []
    for where, text in sources:
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
                    "torchrl_extoken"):
                out += [(where.name, node.module, a.name) for a in node.names]
    return out


def test_the_readme_the_docs_and_the_examples_import_only_public_names():
    public = _public_imports()
    bad = [f"{where}: from {m} import {n}" for where, m, n in _user_imports()
           if n not in public.get(m, ())]
    assert not bad, "imports missing from ARCHITECTURE.md's public list:\n" + "\n".join(bad)
