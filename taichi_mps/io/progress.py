"""Run progress: simulated time / end time, steps per second, ETA.

A rich progress bar when the stream is a terminal; otherwise a plain line at most every
``interval`` seconds of wall time (default 5 s) and one at the end. ``update`` is cheap enough to
call every step: between refreshes it only reads the clock.

To keep log lines from tearing the bar, give the logging handler the same console::

    with Progress(t_end) as prog:
        handler = rich.logging.RichHandler(console=prog.console)  # prog.console is None in plain mode
"""
from __future__ import annotations

import sys
import time
from collections import deque
from typing import Any, Mapping, Optional, TextIO


def _fmt_duration(seconds: Optional[float]) -> str:
    if seconds is None or seconds != seconds or seconds < 0 or seconds == float("inf"):
        return "--:--"
    s = int(round(seconds))
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def _fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float) or type(v).__name__.startswith("float"):
        return f"{float(v):.3g}"
    return str(v)


def _fmt_extra(extra: Optional[Mapping[str, Any]]) -> str:
    if not extra:
        return ""
    return "  ".join(f"{k}={_fmt_value(v)}" for k, v in extra.items())


class Progress:
    """Context manager showing the progress of a run toward ``t_end`` (simulated seconds).

    ``update(t, step, extra)`` takes the simulated time, the step count and a few values to show
    (``{"dt": 1e-4, "iters": 35}``). ``stream`` defaults to ``sys.stdout``; ``enabled=False`` makes
    every call a no-op. ``t_start`` is the time a restart begins at (default: the first update's).
    """

    def __init__(self, t_end: float, enabled: bool = True, stream: Optional[TextIO] = None, *,
                 interval: float = 5.0, refresh: float = 0.2, use_rich: Optional[bool] = None,
                 t_start: Optional[float] = None):
        self.t_end = float(t_end)
        self.enabled = bool(enabled)
        self.stream = stream if stream is not None else sys.stdout
        self.interval = float(interval)
        self.refresh = float(refresh)
        if use_rich is None:
            isatty = getattr(self.stream, "isatty", None)
            try:
                use_rich = bool(isatty and isatty())
            except (ValueError, OSError):  # closed stream
                use_rich = False
        self.use_rich = use_rich and self.enabled
        self.console = None
        self._bar = None
        self._task = None
        self._t0 = t_start
        self._step0: Optional[int] = None
        self._wall0: Optional[float] = None
        self._next = 0.0
        self._last: Optional[tuple[float, int, Optional[Mapping[str, Any]]]] = None
        self._samples: deque = deque(maxlen=64)  # (wall, t, step) at each refresh, for the rates
        self._printed_last: Optional[tuple[float, int]] = None
        self._open = False

    # ------------------------------------------------------------------------------------------
    def __enter__(self) -> "Progress":
        self.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(interrupted=exc_type is not None)

    def start(self) -> None:
        if not self.enabled or self._open:
            return
        self._open = True
        if self.use_rich:
            from rich.console import Console
            from rich.progress import BarColumn, Progress as RichProgress, TextColumn

            self.console = Console(file=self.stream)
            self._bar = RichProgress(
                TextColumn("[bold]t[/] {task.fields[t]}"),
                BarColumn(bar_width=16),
                TextColumn("{task.percentage:>5.1f}%"),
                TextColumn("step {task.fields[step]}"),
                TextColumn("{task.fields[rate]}"),
                TextColumn("ETA {task.fields[eta]}"),
                TextColumn("{task.fields[extra]}"),
                console=self.console, auto_refresh=False, transient=False,
            )
            self._bar.start()
            self._task = self._bar.add_task("run", total=max(self.t_end, 1e-300), t=f"-/{self.t_end:.4g} s",
                                            step="-", rate="", eta="--:--", extra="")

    # ------------------------------------------------------------------------------------------
    def update(self, t: float, step: int, extra: Optional[Mapping[str, Any]] = None) -> None:
        """Record the state after a step; redraws at most every ``refresh`` s (plain: ``interval`` s)."""
        if not self.enabled:
            return
        now = time.monotonic()
        self._last = (t, step, extra)
        if now < self._next:
            return
        if not self._open:
            self.start()
        first = self._wall0 is None
        if first:
            self._wall0 = now
            if self._t0 is None:
                self._t0 = float(t)
            self._step0 = int(step)
        self._samples.append((now, float(t), int(step)))
        self._next = now + (self.refresh if self.use_rich else self.interval)
        self._show(now, float(t), int(step), extra)

    def _rates(self, now: float, t: float, step: int) -> tuple[Optional[float], Optional[float]]:
        """(steps per wall second, simulated seconds per wall second) over the last ~30 s."""
        if not self._samples:
            return None, None
        w0, t0, s0 = self._samples[0]
        for w, tt, s in self._samples:  # oldest sample within the window
            if now - w <= 30.0:
                w0, t0, s0 = w, tt, s
                break
        if now - w0 < 1e-3 and self._wall0 is not None and now - self._wall0 >= 1e-3:
            w0, t0, s0 = self._wall0, self._t0 or 0.0, self._step0 or 0
        dw = now - w0
        if dw < 1e-3:
            return None, None
        return (step - s0) / dw, (t - t0) / dw

    def _status(self, now: float, t: float, step: int) -> tuple[str, str]:
        steps_rate, sim_rate = self._rates(now, t, step)
        rate = f"{steps_rate:.1f} steps/s" if steps_rate is not None else "- steps/s"
        eta = _fmt_duration(max(self.t_end - t, 0.0) / sim_rate) if sim_rate and sim_rate > 0 else "--:--"
        return rate, eta

    def _show(self, now: float, t: float, step: int, extra) -> None:
        rate, eta = self._status(now, t, step)
        if self._bar is not None:
            done = min(max(t, 0.0), self.t_end)
            self._bar.update(self._task, completed=done, t=f"{t:.4g}/{self.t_end:.4g} s", step=step,
                             rate=rate, eta=eta, extra=_fmt_extra(extra))
            self._bar.refresh()
        else:
            pct = 100.0 * t / self.t_end if self.t_end > 0 else 0.0
            line = f"t = {t:.4g} / {self.t_end:.4g} s ({pct:5.1f}%)  step {step}  {rate}  ETA {eta}"
            ex = _fmt_extra(extra)
            self._write(line + (f"  {ex}" if ex else ""))
            self._printed_last = (t, step)

    def _write(self, line: str) -> None:
        try:
            self.stream.write(line + "\n")
            self.stream.flush()
        except (ValueError, OSError):  # closed stream: progress is never worth a crash
            self.enabled = False

    # ------------------------------------------------------------------------------------------
    def close(self, interrupted: bool = False) -> None:
        """Show the final state (plain mode: one last line) and stop the bar."""
        if not self.enabled or not self._open:
            return
        self._open = False
        now = time.monotonic()
        if self._last is not None:
            t, step, extra = self._last
            t, step = float(t), int(step)
            wall = now - (self._wall0 if self._wall0 is not None else now)
            if self._bar is not None:
                self._samples.append((now, t, step))
                self._show(now, t, step, extra)
            else:
                steps = step - (self._step0 or 0)
                rate = f"{steps / wall:.1f} steps/s" if wall > 0 else "- steps/s"
                word = "stopped" if interrupted else "done"
                ex = _fmt_extra(extra)
                self._write(f"{word}: t = {t:.4g} / {self.t_end:.4g} s  step {step}  {steps} steps in "
                            f"{_fmt_duration(wall)} ({rate})" + (f"  {ex}" if ex else ""))
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
