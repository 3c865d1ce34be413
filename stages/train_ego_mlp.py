"""train_ego_mlp — NAVSIM's ego-status MLP baseline, trained on the latent cache.

The network (`model.ego_mlp`) maps the ego status (velocity, acceleration, driving
command; with `history = true` also the 4 past poses) to the 8 future poses, with
NAVSIM's width, depth and L1 loss.  Its inputs are standardised with the mean and std of
the cache's train split, stored as buffers in the weights.  It trains on the train split
with the shared trainer (`training.loop`: checkpoints, bit-identical resume,
validation on the val split, metrics) and exports the best validation's weights (with a
`metric_cache` input: the best val PDMS, as the BrainWAM stages choose; else the best val
loss) as a model artifact that
`model.persist.load_model(..., network="ego_status_mlp")` rebuilds; eval_async scores it
as the method `ego_status_mlp` (its input `ego_mlp`).

Training reads only the three ego keys of the cache, once, into memory (44 floats a row);
val scoring reads the rows of its few scored scenes.

Output (kind checkpoint), `out/`: model.json + model.safetensors (model.persist),
train_state.json, run/ (metrics.jsonl with loss, loss.xy, loss.heading; val.jsonl;
TensorBoard; summary.json).
"""

from __future__ import annotations

from typing import Any

from base.errors import UserError
from pipeline.program import Input, Param, Program, StageContext
from stages.training_common import WrapTask
from stages.training_params import common_params, metric_cache_input
from training.data import EpochSource

EGO_KEYS = ("ego_status", "ego_history", "target")
# common_params entries that mean nothing for a 0.5M-parameter MLP: no model config, no
# sharding (it is replicated with DDP), no per-layer FFNs to recompute.
NOT_HERE = ("model", "sharding", "activation_checkpointing")


def _params() -> dict[str, Param]:
    # NAVSIM's recipe: Adam at lr 1e-4 (AdamW without decay makes the same update), batch
    # 64, constant lr, no gradient clipping.  Validating an MLP is cheap: the whole val split.
    common = common_params(
        batch_size=64, lr=1e-4, schedule="constant", warmup=0, weight_decay=0.0, grad_clip=0.0, val_samples=0
    )
    return {k: v for k, v in common.items() if k not in NOT_HERE}


PROGRAM = Program(
    name="train_ego_mlp",
    output_kind="checkpoint",
    show=("learning.md",),
    inputs={
        "cache": Input("latent-cache", "cached samples: ego status, history and target (train and val splits)"),
        **metric_cache_input(),
    },
    params={
        **_params(),
        "hidden": Param(int, 512, "hidden width (NAVSIM's hidden_layer_dim: 512)"),
        "hidden_layers": Param(int, 3, "hidden Linear + ReLU layers before the read-out (NAVSIM: 3)"),
        "history": Param(bool, False, "also feed the 4 past ego poses (NAVSIM's agent reads the ego status only)"),
    },
    doc="NAVSIM's ego-status MLP baseline (velocity, acceleration, command -> 8 poses, L1) on the latent cache.",
)

# It reads no fixed sample contract: the MLP takes its sizes from the cache (EgoRows.config).
SAMPLES_FROM_CACHE = True


class EgoRows:
    """The ego keys of every cache row, in memory.  Cache-like (`path`, `rows_of`,
    `gather`) for the trainer's data source and for the Validator (training.validation)."""

    def __init__(self, cache) -> None:
        import torch

        self.cache = cache
        self.path = cache.path
        self.arrays = cache.gather(torch.arange(len(cache)), EGO_KEYS)

    def rows_of(self, split: str | None):
        return self.cache.rows_of(split)

    def gather(self, rows, keys: tuple[str, ...] = EGO_KEYS) -> dict:
        import torch

        rows = torch.as_tensor(rows, dtype=torch.long)
        return {k: self.arrays[k][rows] for k in keys}

    def config(self, p: dict[str, Any]):
        """The network's config: the params' width, depth and history switch; the cache's shapes."""
        from model.ego_mlp import EgoMLPConfig

        status, history, target = (self.arrays[k] for k in EGO_KEYS)
        return EgoMLPConfig(
            hidden=p["hidden"],
            hidden_layers=p["hidden_layers"],
            history=p["history"],
            status_dim=int(status.shape[1]),
            history_len=int(history.shape[1]),
            pose_dim=int(target.shape[2]),
            horizon=int(target.shape[1]),
        )


class EgoSource(EpochSource):
    """The train split in `CacheLoader`'s epoch order (the one every loader of this split and
    seed uses), rank r taking its slice of each global batch; rows come from memory."""

    def __init__(self, rows: EgoRows, global_batch: int, spec, where: str):
        from drive.cache.loader import CacheLoader

        if global_batch < 1 or global_batch % spec.world_size:
            raise UserError(
                f"{where}: batch size {global_batch} is not a positive multiple of world size {spec.world_size}"
            )
        loader = CacheLoader(
            rows.cache,
            global_batch // spec.world_size,
            seed=spec.seed,
            split="train",
            rank=spec.rank,
            world_size=spec.world_size,
            workers=0,
        )
        super().__init__(loader.order, rows.gather, len(loader.rows), global_batch, spec, where)


def make_objective(net):
    """The MLP and its L1 loss as one module call (`forward(batch, generator)` -> terms),
    the form DDP wraps and the Validator (training.validation) evaluates."""
    import torch.nn as nn

    class _Objective(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = net

        def forward(self, batch: dict, generator=None) -> dict:
            return self.net.loss(batch)

    return _Objective()


def main(ctx: StageContext, wrap_task: WrapTask | None = None) -> dict:
    """Train; `wrap_task` (tests) receives the TrainTask and returns the one to train."""
    from drive.cache.store import LatentCache
    from model.ego_mlp import build_ego_mlp
    from model.persist import save_ego_mlp
    from stages.train_env import run_env
    from stages.training_common import selection_for, train_and_record
    from stages.training_params import check_params
    from training.task import TrainTask
    from training.validation import Validator, ValLog

    p = ctx.params
    # The training stages' range checks; the common keys this stage drops take their
    # defaults, which pass them.
    check_params({**{k: v.default for k, v in common_params().items()}, **p}, ctx.stage)
    where = f"stage {ctx.stage}"
    cache = LatentCache.open(ctx.inputs["cache"].path)
    rows = EgoRows(cache)
    cfg = rows.config(p)
    cfg.check(f"{where}.params")
    train_rows = cache.rows_of("train")
    if len(train_rows) == 0:
        raise UserError(f"{where}: latent cache {cache.path} has an empty train split")
    fit = rows.gather(train_rows)  # the standardisation's statistics: the train split
    env = run_env(ctx)
    at = env.placement
    val_batch = max(1, p["batch_size"] // at.world_size)
    validator = Validator(rows, ctx.seed, p["val_samples"], val_batch, at.rank, at.world_size)
    val_log = ValLog(env)
    scorer = None
    if "metric_cache" in ctx.inputs:
        from drive.pdm.validation import ValScorer

        # The MLP plans without noise or denoising steps: the step counts are not read.
        scorer = ValScorer(
            ctx.inputs["metric_cache"].path,
            cache,
            scenes=p["score_scenes"],
            video_steps=0,
            action_steps=1,
            seed=ctx.seed,
            rank=at.rank,
            world_size=at.world_size,
        )

    def build_model(_gen):
        net = build_ego_mlp(cfg, seed=ctx.seed)
        net.fit_standardisation(fit["ego_status"], fit["ego_history"])
        return make_objective(net)

    def parallelize(objective, placed):
        if placed.world_size == 1:
            return objective
        from torch.nn.parallel import DistributedDataParallel

        # The only buffers are the input statistics, equal on every rank from the start:
        # DDP's default would broadcast them before every forward, a collective per step.
        ids = [placed.device.index] if placed.device.type == "cuda" else None
        return DistributedDataParallel(objective, device_ids=ids, broadcast_buffers=False)

    def build_data(spec):
        return EgoSource(rows, p["batch_size"], spec, where)

    def step(module, batch, info):
        return module({k: v.to(info.device) for k, v in batch.items()})

    def validate(objective, steps_done: int) -> dict[str, float]:
        terms = validator.evaluate(objective, at.device)
        scores = scorer.evaluate(objective.net, at.device) if scorer is not None else {}
        val_log.add(steps_done, terms, scores)
        return {"val_loss": terms["loss"], **scores}

    # The same rule as the BrainWAM stages (best val PDMS, else best val loss), so every
    # learned row of a report is chosen alike.
    def export(objective, chosen=None) -> dict[str, Any]:
        net = objective.net
        if ctx.is_rank0:
            extra = {
                "stage": ctx.stage,
                "stage_loss": "l1",
                "train_samples": len(train_rows),
                "input_mean": net.input_mean.tolist(),
                "input_std": net.input_std.tolist(),
            }
            if chosen is not None:
                extra["selection"] = chosen.as_json()
            save_ego_mlp(ctx.out_dir, net, seed=ctx.seed, extra=extra)
        return {"trainable_parameters": sum(q.numel() for q in net.parameters() if q.requires_grad)}

    task = TrainTask(
        build_model=build_model,
        build_data=build_data,
        step=step,
        parallelize=parallelize,
        validate=validate,
        export=export,
        name=ctx.stage,
        selection=selection_for(scorer),
    )
    if wrap_task is not None:
        task = wrap_task(task)
    summary, history = train_and_record(ctx, env, task, val_log, scorer)
    first, last = history[0], history[-1]
    summary.update(
        stage_loss="l1",
        network="ego_status_mlp",
        history=cfg.history,
        train_samples=len(train_rows),
        val_samples=validator.samples,
        val_loss_initial=first["val_loss"],
        val_loss_initial_step=first["step"],
        val_loss_final=last["val_loss"],
        val_loss_final_step=last["step"],
        val_loss_ratio=last["val_loss"] / first["val_loss"] if first["val_loss"] else None,
    )
    return summary
