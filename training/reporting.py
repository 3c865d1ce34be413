"""What a run reports, on rank 0: metrics.jsonl, TensorBoard, the progress line, progress.json.

Every `log_every` steps a record (step, lr, grad norm, throughput, the loss terms) goes
to `run/metrics.jsonl` and TensorBoard under `run/tb/`; a progress line (a rich bar on a
terminal) and `progress.json` in the work directory (for the engine) follow the
`progress_every_s` cadence.  `train_records` reads the train-loss curve back.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from artifacts.atomic import write_text
from training.config import TrainConfig
from training.env import RunEnv


class Reporter:
    """metrics.jsonl, TensorBoard, the progress line and progress.json.

    The engine clears out/ before each attempt, so the metrics history also lives in
    `checkpoint_dir/metrics.jsonl`; a resumed run carries the records up to its resume
    step into the new run/metrics.jsonl (and TensorBoard), dropping the steps that
    were computed after the last checkpoint and are about to be recomputed.
    """

    def __init__(self, env: RunEnv, cfg: TrainConfig, start: int, active: bool):
        self.env, self.cfg, self.start, self.active = env, cfg, start, active
        self.t0 = time.monotonic()
        self.last_emit = -math.inf
        self.printed = -1
        self.metrics = None
        self.tb = None
        self.bar = None
        if not active:
            return
        env.run_dir.mkdir(parents=True, exist_ok=True)
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(log_dir=str(env.run_dir / "tb"))
        history_path = env.checkpoint_dir / "metrics.jsonl"
        kept = [r for r in read_records(history_path) if r["step"] <= start] if start else []
        text = "".join(json.dumps(r, sort_keys=True) + "\n" for r in kept)
        write_text(history_path, text)
        (env.run_dir / "metrics.jsonl").write_text(text)
        for r in kept:
            self._tb_scalars(r)
        self.history = open(history_path, "a", encoding="utf-8")
        self.metrics = open(env.run_dir / "metrics.jsonl", "a", encoding="utf-8")
        if sys.stdout.isatty():
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(
                TextColumn(f"{env.name}"),
                BarColumn(),
                TextColumn("step {task.completed}/{task.total}"),
                TextColumn("loss {task.fields[loss]}"),
                TextColumn("{task.fields[rate]} it/s"),
                TimeRemainingColumn(),
            )
            self.bar.start()
            self.task = self.bar.add_task("train", total=cfg.steps, completed=start, loss="-", rate="-")

    def rate_eta(self, step: int) -> tuple[float, float]:
        elapsed = time.monotonic() - self.t0
        done = step - self.start
        rate = done / elapsed if elapsed > 0 and done > 0 else 0.0
        eta = (self.cfg.steps - step) / rate if rate > 0 else float("nan")
        return rate, eta

    def record(self, record: dict[str, Any]) -> None:
        if not self.active:
            return
        line = json.dumps(record, sort_keys=True) + "\n"
        for f in (self.metrics, self.history):
            f.write(line)
            f.flush()
        self._tb_scalars(record)

    def _tb_scalars(self, record: dict[str, Any]) -> None:
        for key, value in record.items():
            if key != "step" and isinstance(value, (int, float)):
                self.tb.add_scalar(key.replace(".", "/"), value, record["step"])

    def progress(
        self,
        step: int,
        loss: float | None,
        state: str = "running",
        force: bool = False,
        loss_step: int | None = None,
        **more: Any,
    ) -> None:
        """`loss_step`: the step `loss` was logged at, when an earlier one (log_every > 1)."""
        if not self.active:
            return
        now = time.monotonic()
        if not force and now - self.last_emit < self.cfg.progress_every_s:
            return
        self.last_emit = now
        rate, eta = self.rate_eta(step)
        finite_loss = loss if loss is not None and math.isfinite(loss) else None
        self.env.progress(
            step,
            self.cfg.steps,
            "steps",
            state=state,
            force=True,  # the cadence is this reporter's own
            rate=round(rate, 3),
            eta_s=round(eta, 1) if math.isfinite(eta) else None,
            loss=finite_loss,
            # the checkpoint step this attempt resumed from: the engine's lineage edge
            # for every checkpoint the attempt commits
            resumed_from=self.start or None,
            **more,
        )
        loss_text = f"{loss:.5g}" if loss is not None else "-"
        if loss is not None and loss_step is not None and loss_step != step:
            loss_text += f" (step {loss_step})"
        if self.bar is not None:
            self.bar.update(self.task, completed=step, loss=loss_text, rate=f"{rate:.2f}")
        elif step != self.printed:
            self.printed = step
            eta_text = f"{eta:.0f}s" if math.isfinite(eta) else "-"
            print(
                f"[{self.env.name}] step {step}/{self.cfg.steps} loss {loss_text} {rate:.2f} it/s eta {eta_text}",
                flush=True,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
        if self.tb is not None:
            self.tb.close()
        if self.metrics is not None:
            self.metrics.close()
            self.history.close()


def read_records(path: Path) -> list[dict[str, Any]]:
    """Metric records from a JSONL history; a torn last line (killed mid-write) is skipped."""
    records = []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        return records
    for line in lines:
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and isinstance(record.get("step"), int):
            records.append(record)
    return records


def train_records(run_dir: Path) -> list[dict]:
    """The train-loss records of run/metrics.jsonl ({"step", "loss"} each)."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            if isinstance(rec.get("loss"), (int, float)):
                out.append({"step": rec["step"], "loss": rec["loss"]})
    return out
