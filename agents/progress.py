"""What a user sees while training, on every engine.

On a terminal the engine shows its own live bar (SB3's tqdm/rich bar); elsewhere (a log file, CI, a
batch job) :class:`StatusLine` prints one line every ``every`` steps::

    train: 400,000/2,500,000 steps (16%), 13,412 steps/s, held-out steady RMS 0.123 m, 2m37s left

Steps are follower decisions, the unit of ``TrainConfig.total_timesteps`` on every engine. The rate is measured
over this session only (a resumed run does not count the steps it inherited), and the time left is the
remaining steps at that rate.
"""

from __future__ import annotations

import math
import sys
import time


def is_terminal(stream=None) -> bool:
    """True when ``stream`` (default stdout) is an interactive terminal."""
    stream = sys.stdout if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or file-like stream without isatty
        return False


PROGRESS_MODES = ("auto", "bar", "lines")
"""``TrainConfig.progress_bar``: the engine's live bar on a terminal and status lines elsewhere, always the bar,
or always the lines"""


def shows_bar(mode: str, stream=None) -> bool:
    """Whether a run with ``progress_bar=mode`` shows the engine's live bar (else :class:`StatusLine` lines)."""
    if mode not in PROGRESS_MODES:
        raise ValueError(f"progress_bar must be one of {', '.join(PROGRESS_MODES)}, got {mode!r}")
    return mode == "bar" or (mode == "auto" and is_terminal(stream))


def format_duration(seconds: float) -> str:
    """``2m37s``, ``1h04m``, ``45s``; ``?`` when unknown."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{(s % 3600) // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


def status_text(steps: int, total: int, rate: float, rms: float | None, label: str = "train") -> str:
    """The status line for ``steps`` of ``total`` at ``rate`` steps/s with the latest held-out steady RMS."""
    pct = 100.0 * steps / total if total > 0 else 100.0
    parts = [f"{label}: {steps:,}/{total:,} steps ({pct:.0f}%)"]
    parts.append(f"{rate:,.0f} steps/s" if rate > 0 and math.isfinite(rate) else "- steps/s")
    if rms is not None and math.isfinite(rms):
        parts.append(f"held-out steady RMS {rms:.3g} m")
    else:
        parts.append("held-out steady RMS -")
    left = (total - steps) / rate if rate > 0 else float("nan")
    parts.append(f"{format_duration(max(left, 0.0))} left")
    return ", ".join(parts)


class StatusLine:
    """One line every ``every`` steps (and on :meth:`finish`), for output that is not a terminal.

    ``start`` is the step count the session begins at (a resumed run's checkpoint), so the rate and the
    time left are this session's. ``clock`` is injectable for tests.
    """

    def __init__(self, total: int, every: int, start: int = 0, stream=None, label: str = "train",
                 clock=time.perf_counter):  # fmt: skip
        if every < 1:
            raise ValueError(f"every must be >= 1 step, got {every!r}")
        self.total = int(total)
        self.every = int(every)
        self.start = int(start)
        self.stream = stream
        self.label = label
        self.clock = clock
        self.t0 = clock()
        self.next_at = self.start + self.every
        self.rms = None
        self.lines = 0

    def rate(self, steps: int) -> float:
        dt = self.clock() - self.t0
        return (steps - self.start) / dt if dt > 0 else float("nan")

    def update(self, steps: int, rms: float | None = None) -> str | None:
        """Record the latest held-out RMS (if given); print and return the line when ``steps`` passed the next
        multiple of ``every``, else return None."""
        if rms is not None:
            self.rms = rms
        if steps < self.next_at:
            return None
        self.next_at = (steps // self.every + 1) * self.every
        return self._emit(steps)

    def finish(self, steps: int, rms: float | None = None) -> str:
        if rms is not None:
            self.rms = rms
        return self._emit(steps)

    def _emit(self, steps: int) -> str:
        line = status_text(steps, self.total, self.rate(steps), self.rms, self.label)
        print(line, file=self.stream if self.stream is not None else sys.stdout, flush=True)
        self.lines += 1
        return line
