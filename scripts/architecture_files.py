"""Writes two sections of ``docs/ARCHITECTURE.md`` from the tree: "Public imports" (each
package's ``__all__``) and "Files" (one row per module, its docstring's first sentence).
``tests/test_architecture.py`` fails when either is stale.

    python scripts/architecture_files.py           # print both sections
    python scripts/architecture_files.py --write   # rewrite them in place
"""

from __future__ import annotations

import argparse
import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "torchrl_extoken"
DOC = REPO / "docs" / "ARCHITECTURE.md"
MAX_SUMMARY = 200
PUBLIC_INTRO = ("What the README, the examples and these docs import: each package's `__all__`. "
                "These names\nstay; a module path below a package is not a public import.\n\n")


def _summary(path: Path) -> str:
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    paragraph = " ".join(doc.split("\n\n")[0].split())
    match = re.match(r"(.+?\.)(\s|$)", paragraph)
    sentence = match.group(1) if match else paragraph
    if len(sentence) > MAX_SUMMARY:
        sentence = sentence[: MAX_SUMMARY - 1].rsplit(" ", 1)[0] + " …"
    return sentence.replace("|", "\\|")


def file_table(root: Path = PACKAGE) -> str:
    """The Markdown table: every ``.py`` file under ``root`` and what its docstring says.

    Args:
        root (Path): the package folder.

    Example:
        >>> print(file_table().splitlines()[0])
        | file | what it holds |
    """
    rows = ["| file | what it holds |", "|---|---|"]
    for path in sorted(root.rglob("*.py"), key=lambda p: p.relative_to(root).parts):
        rel = path.relative_to(root.parent).as_posix()
        rows.append(f"| `{rel}` | {_summary(path) or '(no docstring)'} |")
    return "\n".join(rows) + "\n"


#: the modules whose ``__all__`` is the public API: the packages (their files' names are
#: public through them) and the optional hooks
PUBLIC_PACKAGES = ("envs", "transforms", "tokens", "modules", "objectives", "evaluation",
                   "analysis", "training", "recipes", "checkpoint", "validation",
                   # imported explicitly: their optional dependencies load only when used
                   "modules.hf", "modules.hf_vision")


def public_imports() -> str:
    """The public API as import lines: each package's ``__all__``, sorted, 96 columns wide.

    Example:
        >>> public_imports().splitlines()[0]
        'from torchrl_extoken.analysis import ('
    """
    import importlib

    lines = []
    for name in sorted(PUBLIC_PACKAGES):
        module = importlib.import_module(f"torchrl_extoken.{name}")
        names = sorted(module.__all__, key=lambda n: (n.lower(), n))
        lines.append(f"from torchrl_extoken.{name} import (")
        row = "   "
        for n in names:
            if len(row) + len(n) + 2 > 92:
                lines.append(row)
                row = "   "
            row += f" {n},"
        lines.append(row)
        lines.append(")")
    return "\n".join(lines) + "\n"


def _replace_section(text: str, title: str, body: str) -> str:
    pattern = rf"(^## {re.escape(title)}\n\n)(.*?)(?=^## |\Z)"
    if not re.search(pattern, text, flags=re.S | re.M):
        raise SystemExit(f"docs/ARCHITECTURE.md has no '## {title}' section to rewrite")
    return re.sub(pattern, lambda m: m.group(1) + body + "\n", text, flags=re.S | re.M)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="rewrite docs/ARCHITECTURE.md")
    args = parser.parse_args()
    table, public = file_table(), PUBLIC_INTRO + "```python\n" + public_imports() + "```\n"
    if not args.write:
        print(public + "\n" + table, end="")
        return
    new = _replace_section(_replace_section(DOC.read_text(), "Files", table),
                           "Public imports", public)
    tmp = DOC.with_suffix(".md.tmp")
    tmp.write_text(new)
    tmp.replace(DOC)


if __name__ == "__main__":
    main()
