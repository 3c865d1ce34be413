"""Optimizers and learning-rate schedules: config objects, one registry each.

A program's `TrainConfig` holds an optimizer config (`AdamW`) and a schedule config
(`WarmupCosine`, `Constant`); the trainer calls `build_optimizer` and `build_schedule`
once, after the model is parallelized.  `OPTIMIZERS` and `SCHEDULES` map a name to its
builder: adding an optimizer is a frozen dataclass with `check(root)` (a `FieldError` per
field out of range) and `build(param_groups)` and its entry in `OPTIMIZERS`; adding a
schedule is one with `factor(k, steps)` and `check(root)` and its entry in `SCHEDULES`.
The training stages' `optimizer` and `schedule` params offer every entry.

Weight decay applies to matrices (tensors of rank >= 2) only: biases and norm weights
(rank 0 and 1) form a second group with weight decay 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from base.errors import FieldError, UserError


@dataclass(frozen=True)
class AdamW:
    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    weight_decay: float = 0.0

    def check(self, root: str = "optimizer") -> None:
        if not self.lr > 0:
            raise FieldError(root, "lr", f"must be > 0, got {self.lr}")
        if len(self.betas) != 2:
            raise FieldError(root, "betas", f"must be two numbers, got {list(self.betas)}")
        for i, beta in enumerate(self.betas):
            if not 0.0 <= beta < 1.0:
                raise FieldError(root, f"betas[{i}]", f"must be in [0, 1), got {beta}")
        if not self.eps > 0:
            raise FieldError(root, "eps", f"must be > 0, got {self.eps}")
        if self.weight_decay < 0:
            raise FieldError(root, "weight_decay", f"must be >= 0, got {self.weight_decay}")

    def build(self, groups: list[dict]):
        import torch

        # foreach: the multi-tensor update, which torch picks by itself on GPUs only. It does
        # the per-tensor loop's arithmetic element for element (the same bits), in a third
        # less time on CPU, where the loop's per-tensor dispatch dominates small models.
        return torch.optim.AdamW(groups, lr=self.lr, betas=tuple(self.betas), eps=self.eps, foreach=True)


Optimizer = AdamW

# name -> the optimizer's config class (its `build` makes the torch optimizer)
# name -> (lr, betas, eps, weight_decay) -> the optimizer's config (an optimizer ignores
# what it has not; every one has lr and weight_decay, which `param_groups` reads)
OPTIMIZERS: dict[str, Callable[[float, tuple[float, float], float, float], Optimizer]] = {
    "adamw": lambda lr, betas, eps, weight_decay: AdamW(lr, tuple(betas), eps, weight_decay),
}


@dataclass(frozen=True)
class WarmupCosine:
    """Linear warmup over `warmup` steps, then cosine decay to `min_lr_ratio` x the peak."""

    warmup: int = 0
    min_lr_ratio: float = 0.0

    def factor(self, k: int, steps: int) -> float:
        """Multiplier of the peak lr for optimizer step k (0-based) of `steps`."""
        if k < self.warmup:
            return (k + 1) / self.warmup
        frac = min(1.0, (k - self.warmup) / max(1, steps - self.warmup))
        floor = self.min_lr_ratio
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * frac))

    def check(self, root: str = "schedule") -> None:
        if self.warmup < 0:
            raise FieldError(root, "warmup", f"must be >= 0, got {self.warmup}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise FieldError(root, "min_lr_ratio", f"must be in [0, 1], got {self.min_lr_ratio}")


@dataclass(frozen=True)
class Constant:
    """Linear warmup over `warmup` steps, then the peak lr to the end."""

    warmup: int = 0

    def factor(self, k: int, steps: int) -> float:
        return (k + 1) / self.warmup if k < self.warmup else 1.0

    def check(self, root: str = "schedule") -> None:
        if self.warmup < 0:
            raise FieldError(root, "warmup", f"must be >= 0, got {self.warmup}")


Schedule = WarmupCosine | Constant

# name -> (warmup, min_lr_ratio) -> the schedule's config (a schedule ignores what it has not)
SCHEDULES: dict[str, Callable[[int, float], Schedule]] = {
    "warmup-cosine": lambda warmup, min_lr_ratio: WarmupCosine(warmup, min_lr_ratio),
    "constant": lambda warmup, min_lr_ratio: Constant(warmup),
}


def optimizer_named(
    name: str, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8, weight_decay: float = 0.0
) -> Optimizer:
    """The optimizer a stage param names (a key of `OPTIMIZERS`) with these settings."""
    if name not in OPTIMIZERS:
        raise UserError(f"optimizer {name!r} is not one of {list(OPTIMIZERS)}")
    return OPTIMIZERS[name](lr, betas, eps, weight_decay)


def schedule_named(name: str, warmup: int, min_lr_ratio: float = 0.0) -> Schedule:
    """The schedule a stage param names (a key of `SCHEDULES`)."""
    if name not in SCHEDULES:
        raise UserError(f"schedule {name!r} is not one of {list(SCHEDULES)}")
    return SCHEDULES[name](warmup, min_lr_ratio)


def param_groups(model, weight_decay: float) -> list[dict]:
    """The trainable parameters in model order: matrices decayed, the rest not."""
    decay, no_decay = [], []
    for param in model.parameters():
        if param.requires_grad:
            (decay if param.ndim >= 2 else no_decay).append(param)
    if not decay and not no_decay:
        raise UserError("optimizer: the model has no trainable parameters")
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return [g for g in groups if g["params"]]


def build_optimizer(model, cfg: Optimizer):
    """The torch optimizer of `cfg` over the model's trainable parameters (`param_groups`)."""
    cfg.check()
    return cfg.build(param_groups(model, cfg.weight_decay))


def build_schedule(optimizer, schedule: Schedule, steps: int):
    """A LambdaLR stepping once per optimizer step; its state (the step count) checkpoints."""
    import torch

    schedule.check()

    # A plain function, not the config object: LambdaLR would put an object's fields
    # into its state dict, which the checkpoint stores as JSON.
    def factor(k: int) -> float:
        return schedule.factor(k, steps)

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
