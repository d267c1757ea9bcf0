"""envs/ by audience: no root module and no adapter imports the embedded suite.

Static imports only (deferred ones inside functions included), followed through every
module they reach. The package ``__init__`` files are not followed: importing any module
runs them, and ``torchrl_extoken.envs`` exports the whole folder on purpose.
"""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "torchrl_extoken"
ENVS = "torchrl_extoken.envs"
SUITE = f"{ENVS}.suite"


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imports(module: str, path: Path, known: set[str]) -> set[str]:
    """The modules of ``known`` that ``module``'s code imports (and their parents)."""
    found = set()
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + (node.module.split(".") if node.module else []))
            else:
                target = node.module or ""
            names = [target] + [f"{target}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        for name in names:
            parts = name.split(".")
            found |= {".".join(parts[:k]) for k in range(1, len(parts) + 1)} & known
    return found - {module}


def test_no_root_module_or_adapter_imports_the_suite():
    modules = _modules()
    edges = {m: _imports(m, p, set(modules)) for m, p in modules.items()}
    inits = {"torchrl_extoken", ENVS}
    checked = [m for m in modules if m.startswith(f"{ENVS}.") and not m.startswith(SUITE)
               and (m.startswith(f"{ENVS}.adapters") or m.count(".") == 2)]
    assert f"{ENVS}.spec" in checked and f"{ENVS}.adapters.libero" in checked
    bad = []
    for start in checked:
        seen, stack = {start}, [[start]]
        while stack:
            chain = stack.pop()
            for nxt in sorted(edges[chain[-1]] - inits):
                if nxt == SUITE or nxt.startswith(f"{SUITE}."):
                    bad.append(" -> ".join(chain + [nxt]))
                elif nxt not in seen:
                    seen.add(nxt)
                    stack.append(chain + [nxt])
    assert not bad, "envs/ root or adapter modules that reach the suite:\n" + "\n".join(bad)
