"""What the training loop needs of the process it runs in: `RunEnv`.

The loop knows nothing of the pipeline that starts it.  A stage program builds its
RunEnv from its StageContext (`tasks/env.py`) and calls `train(env, config,
task)`; a test or a script can build one directly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from training.device import Placement


@dataclass(frozen=True)
class RunEnv:
    name: str  # the run's name (the stage): progress and error lines
    seed: int  # every generator of the run derives from it
    out_dir: Path  # the exported weights, train_state.json, run/ (metrics, TensorBoard)
    checkpoint_dir: Path  # checkpoints, the metrics history and best-validation weights
    work_dir: Path  # the run's scratch folder (its progress record lives there)
    placement: Placement  # this process's rank, the world size, its device
    log: Callable[[str], None]  # one line of the run's own output
    # The run's progress record for whoever watches it: (done, total, unit, *, state,
    # force, **fields), as pipeline.program.StageContext.progress writes it.
    progress: Callable[..., Any]
    exit_preempted: int  # the exit code of a run saved on a signal (resumable)
    exit_nonfinite: int  # the exit code of a run stopped on a non-finite loss or gradient
    # Retention deletes only the checkpoints the runner has registered (docs/checkpoints.md).
    registers_checkpoints: bool = False

    @property
    def run_dir(self) -> Path:
        """Run records (metrics.jsonl, TensorBoard events) in the output."""
        return self.out_dir / "run"

    @property
    def is_rank0(self) -> bool:
        return self.placement.rank == 0
