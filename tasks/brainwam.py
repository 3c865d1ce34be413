"""The task of the three BrainWAM training stages.

Each stage (`train_wam`, `train_vla`, `train_coord`) describes how to build its network
and which loss it optimises as a `StagePlan`; `run_stage` turns that into the trainer's
hooks (`training.task.TrainTask`): `build_model` (the objective of `model.objective`,
probe-frozen parameters, the standardisation statistics of `tasks.cache_data`),
`parallelize` (activation checkpointing, then DDP or FSDP2 ZeRO-2, from
`training.parallel`), `validate` (the val loss of `training.validation`, recorded in
val.jsonl; with a `metric_cache` input also `drive.pdm.validation.ValScorer`'s val PDMS,
ADE and FDE of planned scenes), `export` (`tasks.export`).  The exported weights are those
of the best validation (`tasks.run.selection_for`): by val PDMS when the stage has a
metric cache, else by val loss.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from base.errors import UserError
from pipeline.program import StageContext
from tasks.cache_data import CacheSource, open_cache, train_action_statistics, train_ego_statistics
from tasks.params import check_params, resolve_sharding, stage_config
from tasks.run import WrapTask, selection_for, train_and_record, val_summary


@dataclass
class StagePlan:
    """What differs between the three stages."""

    stage: str  # model loss: wam | vla | fuse
    config: Any  # the ModelConfig (variant applied)
    config_name: str
    variant: str
    build_net: Callable[[], Any]  # -> the model with its starting weights
    build_kwargs: dict[str, Any]  # recorded by model.persist.save_model
    prepare: Callable[[Any], list[str]] | None = None  # (net) -> frozen module names, stage 3
    extra: dict[str, Any] = field(default_factory=dict)  # recorded in model.json
    build_replica: Callable[[], Any] | None = None  # a net to receive final weights (default build_net)
    ego_stats: tuple[Any, Any] | None = None  # (mean, std) checked by the stage; default: from the cache
    action_stats: Any = None  # the action std checked by the stage; default: from the cache


def run_branch_stage(
    ctx: StageContext, *, stage: str, variant: str, pretrained_key: str, wrap_task: WrapTask | None = None
) -> dict[str, Any]:
    """Stage 1 or 2: one branch alone (`wam-only` or `vla-only`), from the pretrained folder
    named by the `pretrained_key` param or from random init, on the latent cache."""
    import model

    p = ctx.params
    check_params(p, ctx.stage)
    cfg = stage_config(p, variant)
    kwargs = {"seed": ctx.seed, pretrained_key: p[pretrained_key] or None}
    plan = StagePlan(
        stage=stage,
        config=cfg,
        config_name=p["model"],
        variant=variant,
        build_net=lambda: model.build(cfg, **kwargs),
        build_kwargs=kwargs,
    )
    return run_stage(ctx, plan, ctx.inputs["cache"], wrap_task)


def run_stage(ctx: StageContext, plan: StagePlan, cache_artifact, wrap_task: WrapTask | None = None) -> dict[str, Any]:
    """Train `plan` with the shared loop and export its best validation; the outputs are
    model.json/model.safetensors, learning.md, run/val.jsonl, run/learning_curve.png and
    the summary."""
    from tasks.env import run_env
    from training.validation import Validator, ValLog

    p = ctx.params
    cache = open_cache(cache_artifact, plan.config)
    env = run_env(ctx)
    where = env.placement
    validator = Validator(
        cache, ctx.seed, p["val_samples"], max(1, p["batch_size"] // where.world_size), where.rank, where.world_size
    )
    scorer = val_scorer(ctx, plan, cache, where)
    ego_stats = plan.ego_stats or train_ego_statistics(cache)
    action_stats = plan.action_stats if plan.action_stats is not None else train_action_statistics(cache, plan.config)
    val_log = ValLog(env)
    task = stage_task(
        ctx, env, plan, cache, validator, val_log, scorer, ego_stats, selection_for(scorer), action_stats=action_stats
    )
    if wrap_task is not None:
        task = wrap_task(task)
    summary, history = train_and_record(ctx, env, task, val_log, scorer)
    if scorer is not None:
        summary["val_scored_scenes"] = scorer.scenes
    summary.update(stage_loss=plan.stage, model=plan.config_name, variant=plan.variant)
    summary.update(val_summary(history, validator.samples))
    return summary


def val_scorer(ctx: StageContext, plan: StagePlan, cache, where):
    """The stage's ValScorer when it has a metric_cache input, else None."""
    if "metric_cache" not in ctx.inputs:
        return None
    from drive.pdm.validation import ValScorer

    p = ctx.params
    video_steps = p.get("score_video_steps", 0) if plan.config.uses_video else 0
    if not 0 <= video_steps <= plan.config.action_steps:
        raise UserError(
            f"stage {ctx.stage}.params.score_video_steps: must be in 0..{plan.config.action_steps} "
            f"(the model's action steps), got {video_steps}"
        )
    return ValScorer(
        ctx.inputs["metric_cache"].path,
        cache,
        scenes=p["score_scenes"],
        video_steps=video_steps,
        action_steps=plan.config.action_steps,
        zero_noise=p["score_noise"] == "zero",
        seed=ctx.seed,
        rank=where.rank,
        world_size=where.world_size,
    )


@contextlib.contextmanager
def planning(objective, sharding: str):
    """The network ready to plan: eval mode, no autograd and, under FSDP2, every unit's
    parameters gathered (the sampler calls submodules itself, so no root forward would
    gather the root unit's); resharded and back in its mode afterwards."""
    import torch

    was = objective.training
    objective.eval()
    units = []
    if sharding == "zero2":
        from torch.distributed.fsdp import FSDPModule

        units = [m for m in objective.body.modules() if isinstance(m, FSDPModule)]
    try:
        for unit in units:
            unit.unshard()
        with torch.no_grad():
            yield objective.net
    finally:
        for unit in units:
            unit.reshard()
        objective.train(was)


def stage_task(
    ctx: StageContext,
    env,
    plan: StagePlan,
    cache,
    validator,
    val_log,
    scorer=None,
    ego_stats: tuple[Any, Any] | None = None,
    selection=None,
    action_stats: Any = None,
):
    """The trainer's hooks for one stage; with a `selection` (run_stage gives one) the best
    validation's weights are exported, else the final ones."""
    import torch

    from model.objective import freeze_unreached, make_objective
    from tasks.export import count_parameters, full_state, write_model
    from training.parallel import apply_activation_checkpointing, replicate, shard_zero2
    from training.task import TrainTask

    p = ctx.params
    sharding = resolve_sharding(p)
    device = env.placement.device

    def build_model(_gen):
        net = plan.build_net()
        if ego_stats is not None and net.cfg.ego_norm == "train":
            net.set_ego_stats(*ego_stats)
        if action_stats is not None:
            net.set_action_stats(action_stats)
        frozen_modules = plan.prepare(net) if plan.prepare is not None else []
        objective = make_objective(net, plan.stage).to(device)
        objective.frozen_modules = frozen_modules
        objective.unreached = freeze_unreached(objective, plan.config, plan.stage, device)
        return objective

    def parallelize(objective, where):
        if p["activation_checkpointing"]:
            apply_activation_checkpointing(objective)
        if sharding != "zero2":
            return replicate(objective, where)
        if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
            raise UserError(
                f"stage {ctx.stage}.params.sharding: zero2 needs torch.distributed (run with nproc_per_node >= 2)"
            )
        shard_zero2(objective.body)
        return objective

    def build_data(spec):
        return CacheSource(cache, p["batch_size"], spec.seed, spec.rank, spec.world_size, where=f"stage {ctx.stage}")

    def step(module, batch, info):
        return module({k: v.to(info.device) for k, v in batch.items()}, info.generator)

    def validate(objective, steps_done: int) -> dict[str, float]:
        terms = validator.evaluate(objective, device)
        scores = {}
        if scorer is not None:
            with planning(objective, sharding) as net:
                scores = scorer.evaluate(net, device)
        val_log.add(steps_done, terms, scores)
        return {"val_loss": terms["loss"], **scores}

    def export(objective, chosen=None) -> dict[str, Any]:
        full = full_state(objective, sharding)  # the one gather (collective under zero2)
        if ctx.is_rank0:
            write_model(ctx, plan, full, objective, sharding, chosen)
        return {
            "sharding": sharding,
            "trainable_parameters": count_parameters(objective, True),
            "frozen_parameters": count_parameters(objective, False),
            "unreached_parameters": len(objective.unreached),
        }

    return TrainTask(
        build_model=build_model,
        build_data=build_data,
        step=step,
        parallelize=parallelize,
        validate=validate,
        export=export,
        name=ctx.stage,
        selection=selection,
    )
