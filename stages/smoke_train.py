"""smoke_train: a small MLP regression trained with the shared resumable loop.

It exists to smoke-test a cluster setup and the engine end to end: torchrun, DDP over
gloo/NCCL, checkpoints, resume, preemption and restarts.  Data is synthetic, drawn from
the seed, unless a "dataset" artifact with `data.safetensors` (float tensors `x` [N, D]
and `y` [N, K]) is given.  Tests inject faults (hold at a step, fail, NaN) through a
test plugin program that wraps this one (`main`'s `wrap_task`), never through params.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from base.errors import UserError
from pipeline.program import Input, Param, Program, StageContext

PROGRAM = Program(
    name="smoke_train",
    output_kind="checkpoint",
    inputs={"dataset": Input("dataset", "x/y regression pairs in data.safetensors", optional=True)},
    params={
        "steps": Param(int, 40, "optimizer steps"),
        "batch_size": Param(int, 16, "global batch (all ranks together) per micro-batch"),
        "lr": Param(float, 1e-2, "peak AdamW learning rate"),
        "save_every": Param(int, 10, "checkpoint every N steps", affects_result=False),
        "keep_last": Param(int, 2, "complete checkpoints kept (>= 2)", affects_result=False),
        "hidden": Param(int, 32, "MLP hidden width"),
        "samples": Param(int, 256, "synthetic samples (ignored with a dataset input)"),
        "grad_accum": Param(int, 1, "micro-batches per optimizer step"),
        "grad_clip": Param(float, 1.0, "max gradient norm (<= 0 disables)"),
        "bf16": Param(bool, False, "bfloat16 autocast"),
        "progress_every_s": Param(
            float, 2.0, "seconds between progress lines and progress.json updates", affects_result=False
        ),
    },
    doc="Tiny MLP regression for smoke-testing training, checkpoints and resume.",
)

SYNTH_IN = 8
SYNTH_OUT = 2


def synthetic_data(seed: int, samples: int):
    """A fixed nonlinear target with noise, drawn from a generator seeded by `seed`."""
    import torch

    from base.seeds import derive_seed

    gen = torch.Generator().manual_seed(derive_seed(seed, "smoke-data"))
    x = torch.randn(samples, SYNTH_IN, generator=gen)
    w1 = torch.randn(SYNTH_IN, 16, generator=gen) / SYNTH_IN**0.5
    w2 = torch.randn(16, SYNTH_OUT, generator=gen) / 4.0
    y = torch.tanh(x @ w1) @ w2 + 0.01 * torch.randn(samples, SYNTH_OUT, generator=gen)
    return x, y


def load_dataset(path) -> tuple[Any, Any]:
    """x/y from a dataset artifact's data.safetensors, checked; UserError names the problem."""
    import torch

    from artifacts.checkpoint import read_safetensors

    tensors = read_safetensors(path, "dataset file")
    for key in ("x", "y"):
        if key not in tensors:
            raise UserError(f"{path}: missing tensor {key!r} (has {sorted(tensors)})")
        t = tensors[key]
        if t.ndim != 2 or not t.is_floating_point():
            raise UserError(f"{path}: tensor {key!r} must be a 2-D float tensor, got {t.dtype} {tuple(t.shape)}")
        if not torch.isfinite(t).all():
            raise UserError(f"{path}: tensor {key!r} holds NaN or inf")
    x, y = tensors["x"].float(), tensors["y"].float()
    if x.shape[0] != y.shape[0]:
        raise UserError(f"{path}: x has {x.shape[0]} rows but y has {y.shape[0]}")
    return x, y


def build_task(ctx: StageContext):
    """The training hooks: an MLP on x -> y, batches shuffled per epoch, MSE."""
    from torch import nn

    from training.data import ShuffledSource
    from training.task import TrainTask

    p = ctx.params
    if "dataset" in ctx.inputs:
        x, y = load_dataset(ctx.inputs["dataset"].file("data.safetensors"))
    else:
        x, y = synthetic_data(ctx.seed, p["samples"])

    def build_model(_gen):
        return nn.Sequential(
            nn.Linear(x.shape[1], p["hidden"]),
            nn.Tanh(),
            nn.Linear(p["hidden"], p["hidden"]),
            nn.Tanh(),
            nn.Linear(p["hidden"], y.shape[1]),
        )

    def build_data(spec):
        return ShuffledSource(
            lambda idx: (x[idx], y[idx]), x.shape[0], p["batch_size"], spec, where=f"stage {ctx.stage}"
        )

    def step(model, batch, info):
        xb, yb = (t.to(info.device) for t in batch)
        err = model(xb).float() - yb
        return {"loss": err.pow(2).mean(), "mae": err.abs().mean().detach()}

    return TrainTask(build_model=build_model, build_data=build_data, step=step, name=ctx.stage)


def train_config(p: dict[str, Any]):
    """AdamW (weight decay 0.01), linear warmup over 10 % of the steps, cosine to 10 %."""
    from training.config import TrainConfig
    from training.optim import AdamW, WarmupCosine

    return TrainConfig(
        steps=p["steps"],
        optimizer=AdamW(lr=p["lr"], weight_decay=0.01),
        schedule=WarmupCosine(warmup=max(1, p["steps"] // 10), min_lr_ratio=0.1),
        save_every=p["save_every"],
        keep_last=p["keep_last"],
        grad_clip=p["grad_clip"],
        grad_accum=p["grad_accum"],
        bf16=p["bf16"],
        progress_every_s=p["progress_every_s"],
    )


def main(ctx: StageContext, wrap_task: Callable[[Any], Any] | None = None) -> dict:
    """Train; `wrap_task` (tests) receives the TrainTask and returns the one to train."""
    from tasks.env import run_env
    from training.loop import train

    ctx.params = PROGRAM.resolve_params(ctx.params, f"stage {ctx.stage}.params")
    task = build_task(ctx)
    if wrap_task is not None:
        task = wrap_task(task)
    return train(run_env(ctx), train_config(ctx.params), task)
