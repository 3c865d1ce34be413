"""The fault knobs and the step wrapper that applies them."""

from __future__ import annotations

import dataclasses
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline.program import Param, Program, StageContext
from training.stops import PREEMPT_SIGNALS

from . import RELEASE, held_marker

# A hold no test releases (the test failed) ends the run rather than leaving it behind.
HOLD_TIMEOUT_S = 600.0

FAULT_PARAMS = {
    "hold_at_step": Param(
        int,
        -1,
        "every rank holds at the start of this step, first torchrun attempt only (-1 never)",
        affects_result=False,
    ),
    "hold_dir": Param(str, "", "folder of the hold's markers and of the release file", affects_result=False),
    "fail_at_step": Param(
        int, -1, "the last rank raises at this step, first torchrun attempt only (-1 never)", affects_result=False
    ),
    "nan_at_step": Param(int, -1, "the loss becomes NaN at this step (-1 never)"),
}


def _first_attempt() -> bool:
    # A torchrun restart (--max-restarts) counts up; a new launch starts at 0 again.
    return os.environ.get("TORCHELASTIC_RESTART_COUNT", "0") == "0"


@dataclasses.dataclass(frozen=True)
class Faults:
    stage: str
    hold_at_step: int = -1
    hold_dir: str = ""
    fail_at_step: int = -1
    nan_at_step: int = -1

    def wrap(self, task):
        """The task with its step wrapped (the `wrap_task` the training programs accept)."""
        return dataclasses.replace(task, step=self._step(task.step))

    def _step(self, inner: Callable) -> Callable:
        def step(module, batch, info):
            if info.micro == 0 and _first_attempt():
                if info.step == self.hold_at_step:
                    self._hold(info.step, info.rank)
                if info.step == self.fail_at_step and info.rank == info.world_size - 1:
                    raise RuntimeError(f"fail_at_step={info.step}: deliberate failure on rank {info.rank}")
            terms = inner(module, batch, info)
            if info.step == self.nan_at_step:
                terms = {**terms, "loss": terms["loss"] * float("nan")}
            return terms

        return step

    def _hold(self, step: int, rank: int) -> None:
        """Mark the hold, then wait for the release file or a preemption signal.

        The trainer's handlers only set a flag; ours records the signal too and calls
        theirs, so a signal sent once the marker exists ends the hold and the trainer
        saves at the end of this very step.
        """
        if not self.hold_dir:
            raise RuntimeError("hold_at_step needs hold_dir")
        folder = Path(self.hold_dir)
        folder.mkdir(parents=True, exist_ok=True)
        caught: list[int] = []
        previous = {sig: signal.getsignal(sig) for sig in PREEMPT_SIGNALS}

        def on_signal(signum, frame):
            caught.append(signum)
            handler = previous[signum]
            if callable(handler):
                handler(signum, frame)

        for sig in previous:
            signal.signal(sig, on_signal)
        try:
            held_marker(folder, self.stage, step, rank).write_text(f"{os.getpid()}\n")
            deadline = time.monotonic() + HOLD_TIMEOUT_S
            while not caught and not (folder / RELEASE).exists():
                if time.monotonic() > deadline:
                    raise RuntimeError(f"hold at step {step}: not released within {HOLD_TIMEOUT_S:.0f} s")
                time.sleep(0.01)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)


def fault_program(name: str, inner: Program) -> Program:
    """`inner`'s declaration plus the fault knobs, under another name."""
    return Program(
        name=name,
        output_kind=inner.output_kind,
        inputs=inner.inputs,
        params={**inner.params, **FAULT_PARAMS},
        doc=f"{inner.name} with fault injection (tests)",
    )


def run_with_faults(ctx: StageContext, program: Program, inner_main: Callable[..., Any]) -> Any:
    """Resolve the params, take the knobs out, run the wrapped program with them applied."""
    params = program.resolve_params(ctx.params, f"stage {ctx.stage}.params")
    faults = Faults(ctx.stage, **{key: params.pop(key) for key in FAULT_PARAMS})
    ctx.params = params
    return inner_main(ctx, wrap_task=faults.wrap)
