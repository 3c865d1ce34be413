"""The hooks of a training program (`TrainTask`) and the default `parallelize`.

The hooks, in the order the loop (`training.loop.train`) calls them:

    build_model(generator) -> model        once, under an RNG seeded from the run's seed
    parallelize(model, placement) -> module   DDP / FSDP2 / activation checkpointing;
                                           default: DDP when world_size > 1
                                           (`training.parallel.replicate`)
    build_data(DataSpec) -> DataSource     the batches, with an exactly restorable position
    validate(model, k) -> values           the weights after k steps, for k % val_every == 0
                                           and after the last step (all ranks; timed apart);
                                           returns the validation figures ({name: float})
    step(module, batch, StepInfo) -> terms one micro-batch's loss terms ("loss" is optimised)
    export(model[, chosen]) -> dict        once at the end: write the exported weights (one
                                           gather, one write); returns summary additions;
                                           default: model.safetensors of the full state
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from training.config import DataSpec, StepInfo
from training.data import DataSource
from training.device import Placement
from training.parallel import replicate
from training.selection import Selection


@dataclass
class TrainTask:
    """The hooks of one training program (their order: the module docstring)."""

    build_model: Callable[[Any], Any]  # (init generator) -> nn.Module
    build_data: Callable[[DataSpec], DataSource]
    step: Callable[[Any, Any, StepInfo], dict[str, Any]]  # (module, batch, info) -> loss terms
    parallelize: Callable[[Any, Placement], Any] = replicate
    validate: Callable[[Any, int], dict[str, float] | None] | None = None  # (model, steps done) -> figures
    # (model) -> summary additions; with a selection (model, Chosen) -> summary additions
    export: Callable[..., dict[str, Any]] | None = None
    name: str = "train"
    selection: Selection | None = None  # export the best validation's weights, not the last
