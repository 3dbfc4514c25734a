"""Where a study is: runs done of the total, the running runs' episodes, an ETA.

On a terminal (and with ``tqdm`` installed) a progress bar over the runs, whose postfix
shows each running run's episode; messages are printed above it. Otherwise plain log
lines: one per finished run (with the ETA) and one per episode of a running run. Every
message also goes to the study's ``study.log``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

__all__ = ["Progress", "format_seconds"]


def format_seconds(s: float) -> str:
    """``"42 s"``, ``"7.5 min"`` or ``"3.2 h"``."""
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


class Progress:
    """Progress display and log of a study.

    Parameters
    ----------
    total : runs to compute in this session
    workers : number of workers (for the ETA)
    log_path : file the messages are appended to (None: none)
    stream : where to print (default ``sys.stdout``)
    tty : force the terminal mode on or off (default: ``stream.isatty()``)
    """

    def __init__(self, total: int, workers: int = 1, log_path=None, stream=None,
                 tty: bool | None = None) -> None:
        self.stream = stream or sys.stdout
        self.total = int(total)
        self.workers = max(1, int(workers))
        self.done = 0
        self.t0 = time.perf_counter()
        self.durations: list[float] = []
        self.running: dict[str, dict] = {}
        self.finished: set[str] = set()
        self.log_path = Path(log_path) if log_path else None
        is_tty = self.stream.isatty() if tty is None else tty
        self.bar = None
        if is_tty and self.total > 0:
            try:
                from tqdm import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                self.bar = tqdm(total=self.total, unit="run", file=self.stream,
                                dynamic_ncols=True)

    # ------------------------------------------------------------------ messages
    def message(self, text: str) -> None:
        """Print a log line (above the bar on a terminal) and append it to the log."""
        if self.bar is not None:
            self.bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)
        if self.log_path is not None:
            with open(self.log_path, "a") as fh:
                fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {text}\n")

    def eta(self) -> float | None:
        """Seconds left: mean duration of the finished runs x runs left / workers."""
        if not self.durations:
            return None
        left = self.total - self.done
        return sum(self.durations) / len(self.durations) * left / min(self.workers,
                                                                       max(left, 1))

    # ------------------------------------------------------------------- events
    def episode(self, event: dict) -> None:
        """A worker's progress event (``key``, ``episode``, ``of``, optional ``reward``)."""
        key = event.get("key")
        if key is None or key in self.finished:
            return
        last = self.running.get(key)
        if last is not None and last.get("episode") == event.get("episode"):
            return
        self.running[key] = event
        if self.bar is not None:
            self.bar.set_postfix_str(self._postfix(), refresh=True)
        elif event.get("episode", 0) > 0:
            r = event.get("reward")
            self.message(f"[{self.done}/{self.total} runs] {key}: episode "
                         f"{event['episode']}/{event.get('of', '?')}"
                         + (f" reward {r:.2f}" if r is not None else ""))

    def _postfix(self) -> str:
        return "; ".join(f"{k} ep {e.get('episode', 0)}/{e.get('of', '?')}"
                         for k, e in sorted(self.running.items()))

    def run_done(self, key: str, seconds: float | None, text: str) -> None:
        """A run finished (or failed): count it and report."""
        self.finished.add(key)
        self.running.pop(key, None)
        self.done += 1
        if seconds is not None:
            self.durations.append(float(seconds))
        eta = self.eta()
        line = (f"[{self.done}/{self.total} runs] {key}: {text}"
                + (f"; ETA {format_seconds(eta)}" if eta is not None and self.done < self.total
                   else ""))
        self.message(line)
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix_str(self._postfix(), refresh=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
