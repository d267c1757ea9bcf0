from fault_battery import TALLY


def pytest_terminal_summary(terminalreporter):
    """Prints the battery's size per surface: cases, clear errors, warnings."""
    if not TALLY:
        return
    terminalreporter.section("fault battery")
    total = {"cases": 0, "clear": 0, "warned": 0}
    for surface, counts in sorted(TALLY.items()):
        terminalreporter.write_line(f"{surface:<28} cases {counts['cases']:>4}  clear "
                                    f"{counts['clear']:>4}  warned {counts['warned']:>3}")
        for k in total:
            total[k] += counts[k]
    terminalreporter.write_line(f"{'total':<28} cases {total['cases']:>4}  clear "
                                f"{total['clear']:>4}  warned {total['warned']:>3}")
