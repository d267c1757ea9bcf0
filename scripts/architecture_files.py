"""Writes the file table of ``docs/ARCHITECTURE.md`` from the tree: one row per module, its
docstring's first sentence. ``tests/test_architecture.py`` fails when the table is stale.

    python scripts/architecture_files.py           # print the table
    python scripts/architecture_files.py --write   # rewrite the "## Files" section in place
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="rewrite docs/ARCHITECTURE.md")
    args = parser.parse_args()
    table = file_table()
    if not args.write:
        print(table, end="")
        return
    text = DOC.read_text()
    new = re.sub(r"(^## Files\n\n)(.*?)(?=^## |\Z)", lambda m: m.group(1) + table + "\n",
                 text, flags=re.S | re.M)
    if new == text and "## Files" not in text:
        raise SystemExit("docs/ARCHITECTURE.md has no '## Files' section to rewrite")
    tmp = DOC.with_suffix(".md.tmp")
    tmp.write_text(new)
    tmp.replace(DOC)


if __name__ == "__main__":
    main()
