"""Progress reads well in a log: whole lines, a handful per loop, and a bar only at a terminal."""

from __future__ import annotations

import io

import pytest
from tqdm.auto import tqdm

from torchrl_extoken.progress import LineProgress, progress_bar
from torchrl_extoken.recipes import make_demos


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_long_loop_in_a_log_writes_about_ten_whole_lines():
    out = io.StringIO()
    bar = progress_bar(total=3000, desc="warm-up SFT", stream=out)
    assert isinstance(bar, LineProgress)
    for i in range(3000):
        bar.update()
        bar.set_postfix(loss=1.0 / (i + 1))  # a postfix refresh must not add lines
    bar.close()
    text = out.getvalue()
    lines = text.splitlines()
    assert "\r" not in text and 10 <= len(lines) <= 12
    assert lines[0].startswith("warm-up SFT:   0%") and lines[-1].startswith("warm-up SFT: 100%")
    assert all(line.strip() for line in lines)  # no blank line from tqdm's close


def test_a_bar_at_a_terminal_lines_on_request_and_silence():
    assert type(progress_bar(total=3, stream=_Terminal())) is tqdm
    assert isinstance(progress_bar(total=3, stream=_Terminal(), progress="lines"), LineProgress)
    quiet = io.StringIO()
    assert list(progress_bar(range(3), progress=False, stream=quiet)) == [0, 1, 2]
    assert quiet.getvalue() == ""
    with pytest.raises(ValueError, match="progress must be True .* got 'bar'"):
        progress_bar(total=3, progress="bar")


def test_a_slow_loop_gets_a_line_per_interval_but_none_without_progress():
    out = io.StringIO()
    bar = LineProgress(total=1000, desc="slow", file=out, seconds=0.0)
    bar.update(1)
    bar.update(1)
    bar.refresh()  # nothing new: no line
    bar.close()
    assert len(out.getvalue().splitlines()) == 3  # the start, then 1 and 2


def test_the_package_loops_write_lines_where_stderr_is_not_a_terminal(capsys):
    make_demos("spatial", 1, tasks=[0, 1, 2], progress=True)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("demos[spatial]")]
    assert "\r" not in err and 2 <= len(lines) <= 4, err
