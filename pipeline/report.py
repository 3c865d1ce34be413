"""DAG progress for people: one line per event on stderr; the running stages' progress
(training: step, loss and ETA; other stages: items done of total, rate and ETA), read
from the `progress.json` their rank 0 keeps up to date; and a summary table at the end.
Rich prints plain lines when stderr is not a terminal."""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

from rich import box
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from pipeline.skips import left_out_lines
from pipeline.skips import lines as skip_lines

STATUS_STYLE = {
    "ran": "green",
    "resumed": "green",
    "cached": "cyan",
    "failed": "bold red",
    "stopped": "yellow",
    "skipped": "yellow",
}
PROGRESS_EVERY_S = 5.0


def _fmt_eta(seconds) -> str:
    if seconds is None:
        return "?"
    seconds = int(seconds)
    return (
        f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"
    )


class Reporter:
    def __init__(self, quiet: bool = False, stream=None):
        self.console = Console(file=stream or sys.stderr, highlight=False, force_terminal=None, soft_wrap=True)
        self.quiet = quiet
        self._watched: dict[str, Path] = {}
        self._last: dict[str, tuple] = {}
        self._last_print = 0.0
        self._lock = threading.Lock()

    def _print(self, text: str) -> None:
        if not self.quiet:
            with self._lock:
                self.console.print(text)

    def started(self, stage: str, decision) -> None:
        why = "; ".join(decision.reasons)
        self._print(f"[bold]▶ {stage}[/bold]: running ({why})")

    def note(self, stage: str, text: str) -> None:
        self._print(f"  {stage}: {text}")

    def done(self, stage: str, result) -> None:
        style = STATUS_STYLE.get(result.status, "")
        art = f" → {result.artifact}" if result.artifact else ""
        if (result.reason or "").startswith(f"{result.status} "):  # "stopped at step 9 (SIGINT); ..."
            head, reason = result.reason, ""
        else:
            head, reason = result.status, f" ({result.reason})" if result.reason else ""
        self._print(f"[{style}]● {stage}: {escape(head)}[/{style}]{art}{reason}")
        skipped = getattr(result, "skipped", None)
        if skipped:
            # Every skipped item, also when the stage is cached: skipping is never silent.
            self._print(f"  {stage}: skipped {len(skipped)}:")
            for line in skip_lines(skipped):
                self._print(f"    {escape(line)}")
        # Parts of kept inputs left out (missing images, frames the source lacks): the
        # count and the first few, also when cached.
        for rec in getattr(result, "left_out", None) or ():
            head, *rest = left_out_lines(rec)
            self._print(f"  {stage}: {escape(head)}")
            for line in rest:
                self._print(f"    {escape(line)}")

    def watch(self, stage: str, progress_file: Path) -> None:
        with self._lock:
            self._watched[stage] = progress_file

    def unwatch(self, stage: str) -> None:
        with self._lock:
            self._watched.pop(stage, None)

    def tick(self) -> None:
        now = time.monotonic()
        if now - self._last_print < PROGRESS_EVERY_S:
            return
        self._last_print = now
        with self._lock:
            watched = dict(self._watched)
        for stage, path in watched.items():
            try:
                p = json.loads(path.read_text())
            except (FileNotFoundError, ValueError):
                continue
            key = (p.get("done"), p.get("total"))
            if self._last.get(stage) == key:
                continue
            self._last[stage] = key
            loss = p.get("loss")
            loss_txt = f" loss {loss:.4g}" if isinstance(loss, (int, float)) else ""
            if p.get("unit") == "steps":
                what = f"step {p.get('done')}/{p.get('total')}{loss_txt}"
            else:
                rate = p.get("rate") or 0.0
                what = f"{p.get('done')}/{p.get('total')} {p.get('unit', 'items')} ({rate:.3g}/s){loss_txt}"
            self._print(f"  {stage}: {what} eta {_fmt_eta(p.get('eta_s'))}")

    def summary(self, order: list[str], results: dict) -> None:
        """One row per stage of the run: status, wall time in this run, artifact."""
        if self.quiet:
            return
        table = Table(title="run summary", title_justify="left", box=box.SIMPLE_HEAD)
        for column, justify in (("stage", "left"), ("status", "left"), ("wall", "right"), ("artifact", "left")):
            table.add_column(column, justify=justify)
        for name in order:
            r = results.get(name)
            if r is None:
                continue
            style = STATUS_STYLE.get(r.status, "")
            wall = f"{r.wall_s:.1f} s" if r.wall_s is not None else "-"
            table.add_row(name, f"[{style}]{r.status}[/{style}]", wall, r.artifact or "-")
        with self._lock:
            self.console.print(table)
