"""The trainer's plain data: its config, a data source's spec, a step's info.

`TrainConfig` is what a program sets of the loop (steps, the optimizer and schedule
config objects of `training.optim`, cadence, switches); the others are what the loop
hands to the program's hooks (`training.task.TrainTask`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from artifacts.checkpoint import check_cadence
from base.errors import FieldError
from training.optim import AdamW, Constant, Schedule


@dataclass
class TrainConfig:
    """What a program sets of the loop; `check` checks it before anything is built."""

    steps: int
    optimizer: AdamW = field(default_factory=AdamW)
    schedule: Schedule = field(default_factory=Constant)
    save_every: int = 3000
    keep_last: int = 2
    grad_clip: float = 1.0  # max global grad norm; <= 0 disables clipping
    grad_accum: int = 1  # micro-batches per optimizer step
    bf16: bool = False  # autocast the step (and validation) to bfloat16
    log_every: int = 1  # metrics.jsonl / TensorBoard every N steps
    val_every: int = 0  # validate after every N-th step (0: after the last only)
    ema: float = 0.0  # decay of the weight average validated and exported (training.average); 0: none
    progress_every_s: float = 5.0  # progress line and progress.json cadence

    def check(self, root: str = "trainer") -> None:
        """Every range check of the loop's settings, before anything is built: a FieldError
        names the field by its path below `root` (`optimizer.lr`, `save_every`)."""
        for name in ("steps", "grad_accum", "log_every"):
            if getattr(self, name) < 1:
                raise FieldError(root, name, f"must be >= 1, got {getattr(self, name)}")
        for name in ("val_every", "progress_every_s"):
            if getattr(self, name) < 0:
                raise FieldError(root, name, f"must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.ema < 1.0:
            raise FieldError(root, "ema", f"must be 0 (no weight average) or a decay in (0, 1), got {self.ema}")
        check_cadence(self.save_every, self.keep_last, root)
        self.optimizer.check(f"{root}.optimizer")
        self.schedule.check(f"{root}.schedule")


@dataclass(frozen=True)
class DataSpec:
    """What `build_data` gets: the run's seed and this rank's place."""

    seed: int
    rank: int
    world_size: int


@dataclass
class StepInfo:
    """What `step` gets besides the module and the batch."""

    step: int  # 1-based index of the optimizer step being computed
    micro: int  # micro-batch index within the step
    rank: int
    world_size: int
    device: Any
    generator: Any  # this rank's torch.Generator (noise, timesteps, dropout masks)
