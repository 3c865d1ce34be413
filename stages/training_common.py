"""What the three BrainWAM training stages share: params, data, the stage task, output.

Each stage (`train_wam`, `train_vla`, `train_coord`) describes how to build its network
and which loss it optimises as a `StagePlan`; `run_stage` turns that into the trainer's
hooks (`training.task.TrainTask`): `build_model` (the objective of `model.objective`,
probe-frozen parameters), `parallelize` (activation checkpointing, then DDP or FSDP2
ZeRO-2, from `training.parallel`), `validate` (the val loss of `training.validation`,
recorded in val.jsonl), `export` (one gather of the final weights, written through
`model.persist` so eval loads them).  The exported weights are those of the best
validation (the trainer's `Selection`): by val PDMS when the stage has a metric cache,
else by val loss.

It stays a stage-side module because it joins what no lower floor may join: the
pipeline's params, the model, the latent cache (drive/cache), the PDM scorer
(drive/pdm) and the learning-curve report (drive/report).

Pieces, each small (the params every training stage declares, and the TrainConfig and
ModelConfig they make, are `stages.training_params`):

* `CacheSource` — the trainer's `EpochSource` over the latent cache's train split, in
  `drive.cache.loader.CacheLoader`'s order; its position follows from the global sample
  count, so a run saved on 2 ranks resumes on 1.
* `stage_task` — the hooks of one stage; with a `metric_cache` input,
  `drive.pdm.validation.ValScorer` adds val PDMS, ADE and FDE of planned scenes to each
  validation.
* `train_ego_statistics` — the ego inputs' mean and std over the cache's train split,
  set into the model's buffers at build time (every rank and attempt alike);
  `train_action_statistics` likewise the std of the flow's action offsets
  (`action_norm = "train"`).
* `write_learning_curves` — the validation table (`learning.md`, shown by brainwam) and
  the learning-curve plot (`run/learning_curve.png`).
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from base.errors import UserError
from pipeline.program import StageContext
from stages.training_params import check_params, resolve_sharding, stage_config, train_config
from training.config import DataSpec
from training.data import EpochSource

# -- data ----------------------------------------------------------------------------


class CacheSource(EpochSource):
    """The trainer's DataSource over the latent cache's train split.

    `global_batch` samples per micro-batch across all ranks; rank r gets its slice.  The
    epoch order is `CacheLoader.order` (the one every loader of this split and seed uses).
    """

    def __init__(
        self, cache, global_batch: int, seed: int, rank: int, world_size: int, split: str = "train", where: str = "data"
    ):
        from drive.cache.loader import CacheLoader
        from drive.cache.threads import cpu_threads

        if global_batch < 1 or global_batch % world_size:
            raise UserError(f"{where}: batch size {global_batch} is not a positive multiple of world size {world_size}")
        loader = CacheLoader(
            cache, global_batch // world_size, seed=seed, split=split, rank=rank, world_size=world_size, workers=0
        )

        def fetch(rows):
            # One thread: a parallel copy of a small batch loses to its own wake-up cost.
            with cpu_threads(1):
                return loader.cache.gather(rows, loader.keys)

        super().__init__(loader.order, fetch, len(loader.rows), global_batch, DataSpec(seed, rank, world_size), where)


def open_cache(artifact, cfg) -> Any:
    """Open the latent cache and check one row against the model's batch contract."""
    from drive.cache.store import LatentCache
    from model import validate_batch

    cache = LatentCache.open(artifact.path)
    if len(cache) == 0:
        raise UserError(f"latent cache {artifact.path}: holds no samples")
    try:
        validate_batch(cache.gather([0]), cfg)
    except UserError as exc:
        raise UserError(f"latent cache {artifact.path} does not fit model config {cfg.name!r}: {exc}") from None
    return cache


def train_action_statistics(cache, cfg) -> Any:
    """The action standardisation's std over the cache's train split
    (model.brainwam.action_statistics), or None where `cfg.action_norm` keeps none."""
    from model.brainwam import action_statistics

    if cfg.action_norm != "train":
        return None
    rows = cache.rows_of("train")
    if len(rows) == 0:
        raise UserError(f"latent cache {cache.path}: the train split is empty (the action statistics come from it)")
    batch = cache.gather(rows, ("target", "ego_status"))
    return action_statistics(cfg, batch["target"], batch["ego_status"])


def train_ego_statistics(cache) -> tuple[Any, Any]:
    """(mean, std) of the ego inputs over the cache's train split (model.brainwam.ego_statistics):
    exactly rounded sums, so every rank and every attempt gets the same bits."""
    from model.brainwam import ego_statistics

    rows = cache.rows_of("train")
    if len(rows) == 0:
        raise UserError(f"latent cache {cache.path}: the train split is empty (the ego statistics come from it)")
    batch = cache.gather(rows, ("ego_history", "ego_status"))
    return ego_statistics(batch["ego_history"], batch["ego_status"])


# -- the stage -----------------------------------------------------------------------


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


# Receives a stage's TrainTask and returns the one to train: the seam through which test
# plugins wrap `step` to inject faults (a hold at a step, a failure, a NaN).
WrapTask = Callable[[Any], Any]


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
    from stages.train_env import run_env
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
    first, last = history[0], history[-1]
    if scorer is not None:
        summary["val_scored_scenes"] = scorer.scenes
    summary.update(
        stage_loss=plan.stage,
        model=plan.config_name,
        variant=plan.variant,
        val_samples=validator.samples,
        val_loss_initial=first["val_loss"],
        val_loss_initial_step=first["step"],
        val_loss_final=last["val_loss"],
        val_loss_final_step=last["step"],
        val_loss_ratio=last["val_loss"] / first["val_loss"] if first["val_loss"] else None,
    )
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


def selection_for(scorer) -> Any:
    """Export the best val PDMS (ties: the lower val loss) when scoring, else the best val loss."""
    from training.selection import Selection

    if scorer is not None:
        return Selection(by=(("val_pdms", "max"), ("val_loss", "min")))
    return Selection(by=(("val_loss", "min"),))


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


def train_and_record(ctx: StageContext, env, task, val_log, scorer) -> tuple[dict[str, Any], list[dict]]:
    """Train `task` with the shared loop; rank 0 then writes run/val.jsonl, learning.md and
    the learning-curve plot.  Returns the trainer's summary and the validation records."""
    from artifacts.atomic import write_text
    from training.loop import train
    from training.validation import VAL_FILE

    try:
        summary = train(env, train_config(ctx.params), task)
        history = val_log.history()
        if ctx.is_rank0:
            ctx.run_dir.mkdir(parents=True, exist_ok=True)
            write_text(ctx.run_dir / VAL_FILE, "".join(json.dumps(r, sort_keys=True) + "\n" for r in history))
            write_learning_curves(ctx, history, summary["selection"], scorer.scenes if scorer else None)
    finally:
        val_log.close()
    return summary, history


def write_learning_curves(ctx: StageContext, history: list[dict], chosen: dict, scored: int | None) -> None:
    """Rank 0: learning.md (the validation table) and run/learning_curve.png."""
    from artifacts.atomic import write_text
    from drive.report.learning import LEARNING_PLOT, LEARNING_TABLE, learning_table, write_learning_plot
    from training.reporting import train_records

    write_text(ctx.out_dir / LEARNING_TABLE, learning_table(ctx.stage, history, chosen, scored))
    write_learning_plot(ctx.run_dir / LEARNING_PLOT, ctx.stage, history, train_records(ctx.run_dir), chosen["step"])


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
        full = _full_state(objective, sharding)  # the one gather (collective under zero2)
        if ctx.is_rank0:
            _write_model(ctx, plan, full, objective, sharding, chosen)
        return {
            "sharding": sharding,
            "trainable_parameters": _count(objective, True),
            "frozen_parameters": _count(objective, False),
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


def _count(module, trainable: bool) -> int:
    return sum(param.numel() for param in module.parameters() if param.requires_grad == trainable)


def _full_state(objective, sharding: str) -> dict[str, Any]:
    """The model's full state dict on CPU, `body.net.` prefix stripped (collective under zero2)."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    if sharding == "zero2":
        state = get_model_state_dict(objective, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    else:
        state = objective.state_dict()
    prefix = "body.net."
    return {k[len(prefix) :]: v.detach().to("cpu") for k, v in state.items() if k.startswith(prefix)}


def _write_model(ctx: StageContext, plan: StagePlan, full: dict, objective, sharding: str, chosen) -> None:
    """Rank 0: model.json + model.safetensors through model.persist (the one write)."""
    from model.persist import save_model

    # A plain replica carries the final weights (under FSDP2 the trained one holds DTensors).
    net = (plan.build_replica or plan.build_net)()
    net.load_state_dict(full, strict=True)
    extra = {
        "stage": ctx.stage,
        "stage_loss": plan.stage,
        "sharding": sharding,
        "frozen_modules": objective.frozen_modules,
        "unreached_parameters": objective.unreached,
        **plan.extra,
    }
    if chosen is not None:  # which validation's weights these are, by which figure, from which curve
        extra["selection"] = chosen.as_json()
    save_model(ctx.out_dir, net, plan.config_name, plan.variant, extra=extra, **plan.build_kwargs)
