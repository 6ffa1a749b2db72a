"""agents.progress: the status line of a training run that is not watched on a terminal, with an injected clock."""

from __future__ import annotations

import io

import pytest

from agents.progress import StatusLine, format_duration, is_terminal, shows_bar, status_text


class Clock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


@pytest.mark.parametrize("seconds, text", [(0, "0s"), (44.6, "45s"), (157, "2m37s"), (3600, "1h00m"), (3840, "1h04m"),
                                           (-1, "?"), (float("nan"), "?"), (float("inf"), "?")])  # fmt: skip
def test_format_duration(seconds, text):
    assert format_duration(seconds) == text


def test_status_text_has_steps_rate_rms_and_time_left():
    line = status_text(400_000, 2_500_000, 13_412.4, 0.1234)
    assert line == "train: 400,000/2,500,000 steps (16%), 13,412 steps/s, held-out steady RMS 0.123 m, 2m37s left"
    unknown = status_text(0, 1000, float("nan"), None, label="rllib")
    assert unknown == "rllib: 0/1,000 steps (0%), - steps/s, held-out steady RMS -, ? left"
    assert status_text(10, 10, 5.0, float("nan")).endswith("held-out steady RMS -, 0s left")


def test_status_line_prints_at_every_multiple_with_this_sessions_rate():
    clock, out = Clock(), io.StringIO()
    s = StatusLine(total=1000, every=100, stream=out, clock=clock)
    clock.t += 1.0
    assert s.update(99) is None and out.getvalue() == ""
    line = s.update(128, rms=0.5)  # past 100: one line, the rate over the session so far
    assert line == "train: 128/1,000 steps (13%), 128 steps/s, held-out steady RMS 0.5 m, 7s left"
    assert s.update(150) is None  # the next line is due at 200
    clock.t += 1.0
    second = s.update(450)
    assert second.startswith("train: 450/1,000 steps (45%), 225 steps/s, held-out steady RMS 0.5 m")
    assert s.update(480) is None  # 450 passed 200, 300 and 400 at once: one line, the next due at 500
    clock.t += 2.0
    final = s.finish(1000, rms=0.25)
    assert final == "train: 1,000/1,000 steps (100%), 250 steps/s, held-out steady RMS 0.25 m, 0s left"
    assert out.getvalue().splitlines() == [line, second, final]
    assert s.lines == 3


def test_a_resumed_session_counts_only_its_own_steps():
    clock, out = Clock(), io.StringIO()
    s = StatusLine(total=1000, every=100, start=600, stream=out, clock=clock)
    clock.t += 2.0
    assert s.update(650) is None  # the first line is due 100 steps after the start
    line = s.update(700)
    assert line.startswith("train: 700/1,000 steps (70%), 50 steps/s,") and line.endswith(", 6s left")


def test_status_line_refuses_a_zero_interval():
    with pytest.raises(ValueError, match="every must be >= 1"):
        StatusLine(total=10, every=0)


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_bar_on_a_terminal_lines_elsewhere():
    assert is_terminal(_Tty()) and not is_terminal(io.StringIO()) and not is_terminal(object())
    closed = io.StringIO()
    closed.close()
    assert not is_terminal(closed)
    assert shows_bar("auto", _Tty()) and not shows_bar("auto", io.StringIO())
    assert shows_bar("bar", io.StringIO()) and not shows_bar("lines", _Tty())
    with pytest.raises(ValueError, match="progress_bar must be one of auto, bar, lines"):
        shows_bar("yes")
