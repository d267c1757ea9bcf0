from fault_battery import tally_table


def pytest_terminal_summary(terminalreporter):
    """Prints the battery's size per surface: cases, and each outcome's count."""
    lines = tally_table()
    if not lines:
        return
    terminalreporter.section("fault battery")
    for line in lines:
        terminalreporter.write_line(line)
