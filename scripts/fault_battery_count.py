"""Runs the fault battery (``tests/faults``) and prints its count per surface.

Each case gives one outcome (``tests/faults/fault_battery.py``): ``clear`` (an error that
names the argument, the value and what is allowed, or the file and the key), ``warned``
(a documented fallback's warning that names them), or one that the battery fails on:
``silent`` (accepted), ``unclear`` (an error of another type, or one that misses a
name), ``hung`` (no answer in the battery's time limit). The table is what the closing
note of issue #34 and docs/RELIABILITY.md carry.

    python scripts/fault_battery_count.py               # the fast lane (not slow)
    python scripts/fault_battery_count.py --slow        # every case, the slow lane too
    python scripts/fault_battery_count.py --markdown    # the table for docs/RELIABILITY.md

It exits non-zero when a test of the battery failed.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BATTERY = REPO / "tests" / "faults"


class _Failures:
    """Counts the battery's tests that did not pass, cases or not."""

    def __init__(self):
        self.failed: list[str] = []

    def pytest_runtest_logreport(self, report):
        if report.failed:
            self.failed.append(report.nodeid)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--slow", action="store_true", help="run the slow lane too")
    parser.add_argument("--markdown", action="store_true", help="a Markdown table")
    parser.add_argument("pytest_args", nargs="*", help="more pytest arguments (e.g. -k device)")
    args = parser.parse_args(argv)
    failures = _Failures()
    start = time.perf_counter()
    lane = [] if args.slow else ["-m", "not slow"]
    # pytest's own report is kept for the failures: the table below is the output
    report = io.StringIO()
    with contextlib.redirect_stdout(report):
        code = pytest.main(["-q", "-p", "no:cacheprovider", *lane, str(BATTERY),
                            *args.pytest_args], plugins=[failures])
    seconds = time.perf_counter() - start
    # the battery's module, as its conftest imported it (tests/faults on sys.path)
    battery = sys.modules.get("fault_battery")
    if battery is None:
        print("the fault battery did not run", file=sys.stderr)
        return 2
    for line in battery.tally_table(markdown=args.markdown):
        print(line)
    lane_name = "every lane" if args.slow else "the fast lane (-m 'not slow')"
    print(f"\n{lane_name}: {seconds:.0f} s; tests failed: {len(failures.failed)}")
    for nodeid in failures.failed:
        print(f"  {nodeid}")
    if code not in (0, 5) and not failures.failed:  # a collection or usage error
        print(report.getvalue()[-4000:])
    return int(code)


if __name__ == "__main__":
    sys.exit(main())
