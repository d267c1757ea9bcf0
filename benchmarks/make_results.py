"""Builds ``benchmarks/RESULTS.md`` and its plots from the benchmark cell records alone.

The sections live in the ``benchmarks/report/`` package, one module per section; this
file is the command.

Usage::

    python benchmarks/make_results.py --results results --out benchmarks/RESULTS.md
"""

import sys
from pathlib import Path

# benchmarks/ is not a package: the report package is found beside this file, also when
# the file is loaded by path (the tests do)
sys.path.insert(0, str(Path(__file__).resolve().parent))

from report import main  # noqa: E402

if __name__ == "__main__":
    main()
