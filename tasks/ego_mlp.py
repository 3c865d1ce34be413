"""The ego-status MLP's training task: its rows in memory, its data source, its objective
and the trainer's hooks (`training.task.TrainTask`) of `train_ego_mlp`."""

from __future__ import annotations

from typing import Any

from base.errors import UserError
from pipeline.program import StageContext
from tasks.run import selection_for
from training.data import EpochSource

EGO_KEYS = ("ego_status", "ego_history", "target")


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


def ego_val_scorer(ctx: StageContext, cache, placement):
    """The val scorer with a `metric_cache` input, else None.  The MLP plans without noise
    or denoising steps: the step counts are not read."""
    if "metric_cache" not in ctx.inputs:
        return None
    from drive.pdm.validation import ValScorer

    return ValScorer(
        ctx.inputs["metric_cache"].path,
        cache,
        scenes=ctx.params["score_scenes"],
        video_steps=0,
        action_steps=1,
        seed=ctx.seed,
        rank=placement.rank,
        world_size=placement.world_size,
    )


def ego_task(ctx: StageContext, device, cfg, rows: EgoRows, train_rows, validator, val_log, scorer):
    """The trainer's hooks: the MLP standardised on the train split, replicated with DDP,
    validated on the val split (and val scenes with a scorer), exported through
    model.persist by the same rule as the BrainWAM stages (best val PDMS, else best val
    loss), so every learned row of a report is chosen alike."""
    from model.ego_mlp import build_ego_mlp
    from model.persist import save_ego_mlp
    from training.task import TrainTask

    p = ctx.params
    where = f"stage {ctx.stage}"
    fit = rows.gather(train_rows)  # the standardisation's statistics: the train split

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
        terms = validator.evaluate(objective, device)
        scores = scorer.evaluate(objective.net, device) if scorer is not None else {}
        val_log.add(steps_done, terms, scores)
        return {"val_loss": terms["loss"], **scores}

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

    return TrainTask(
        build_model=build_model,
        build_data=build_data,
        step=step,
        parallelize=parallelize,
        validate=validate,
        export=export,
        name=ctx.stage,
        selection=selection_for(scorer),
    )
