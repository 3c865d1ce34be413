"""Which validation's weights a run exports: `Selection`, `Chosen`, `BestSnapshots`.

With a `Selection` in the task, the exported weights are those of the best validation,
not the last: `validate`'s figures form the validation curve, which is part of every
checkpoint's state, and the weights of each new best are kept apart (`BestSnapshots`)
until no checkpoint or export can need them; `export(model, chosen)` gets the choice.
A resumed run chooses as an uninterrupted one would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from base.errors import UserError

SELECT_MODES = ("max", "min")


@dataclass(frozen=True)
class Selection:
    """Which validated weights `train` exports: the best validation by `by`, pairs of
    (figure `validate` returns, "max" | "min"); the first decides, the others break its
    ties, and a full tie goes to the earliest step.  A non-finite figure ranks below every
    finite one.  Without a Selection the final weights are exported."""

    by: tuple[tuple[str, str], ...]

    @property
    def metric(self) -> str:
        return self.by[0][0]

    def check(self, where: str) -> None:
        if not self.by:
            raise UserError(f"{where}: selection needs at least one (figure, mode) pair")
        for key, mode in self.by:
            if mode not in SELECT_MODES:
                raise UserError(f"{where}: selection mode for {key!r} is {mode!r}, not one of {list(SELECT_MODES)}")

    def rank(self, record: dict[str, Any]) -> tuple:
        """Sort key of a curve record: the best record sorts first."""
        key: list[Any] = []
        for name, mode in self.by:
            value = record.get(name)
            finite = isinstance(value, (int, float)) and math.isfinite(value)
            key.append((0, value if mode == "min" else -value) if finite else (1, 0.0))
        return (*key, record["step"])

    def best(self, curve: list[dict[str, Any]]) -> dict[str, Any] | None:
        """The chosen record of a validation curve ({"step", figure: value, ...} each)."""
        return min(curve, key=self.rank) if curve else None


@dataclass(frozen=True)
class Chosen:
    """The validation whose weights were exported, and the curve it was chosen from."""

    step: int
    metric: str
    value: float | None
    by: tuple[tuple[str, str], ...]
    curve: list[dict[str, Any]]

    def as_json(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "metric": self.metric,
            "value": self.value,
            "by": [list(pair) for pair in self.by],
            "curve": self.curve,
        }


BEST_DIR = "best"  # in checkpoint_dir
CURVE_KEY = "validation_curve"  # in each checkpoint's state.json extra


class BestSnapshots:
    """The full weights of validations that were the best so far, one safetensors file
    per step in `checkpoint_dir/best/`, written atomically by rank 0.

    A checkpoint holds the validation curve up to its step, so its best step follows from
    it; retention may delete that checkpoint's folder, never the weights its best needs.
    `prune` keeps the snapshot of the current best and of every complete checkpoint's
    best, and removes the rest (a new best's predecessor once no checkpoint names it, a
    killed attempt's snapshots past the checkpoint it resumes from, torn temporaries)."""

    def __init__(self, checkpoint_dir: Path, rank: int):
        self.dir = Path(checkpoint_dir) / BEST_DIR
        self.rank = rank

    def path(self, step: int) -> Path:
        from artifacts.checkpoint import step_name

        return self.dir / f"{step_name(step)}.safetensors"

    def write(self, step: int, model) -> None:
        """All ranks: gather the full weights (collective under FSDP2); rank 0 writes them."""
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

        from artifacts.checkpoint import export_safetensors

        full = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
        if self.rank == 0:
            export_safetensors(self.path(step), full)

    def load_into(self, step: int, model) -> None:
        """All ranks: replace the model's weights by the snapshot of `step` (bit for bit)."""
        from torch.distributed.checkpoint.state_dict import StateDictOptions, set_model_state_dict

        from artifacts.checkpoint import read_safetensors

        path = self.path(step)
        if not path.is_file():
            raise UserError(f"{path}: the weights of the best validation (step {step}) are missing")
        state = read_safetensors(path, "best-validation weights")
        set_model_state_dict(model, state, options=StateDictOptions(full_state_dict=True, strict=True))

    def prune(self, keep: set[int]) -> None:
        """Rank 0: remove every file of the folder but the snapshots of `keep`."""
        if self.rank != 0 or not self.dir.is_dir():
            return
        wanted = {self.path(step).name for step in keep}
        removed = False
        for child in self.dir.iterdir():
            if child.name not in wanted:
                child.unlink(missing_ok=True)
                removed = True
        if removed:
            from artifacts.atomic import fsync_dir

            fsync_dir(self.dir)
