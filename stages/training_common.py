"""What the three BrainWAM training stages share: params, data, objective, validation, output.

Each stage (`train_wam`, `train_vla`, `train_coord`) describes how to build its network
and which loss it optimises as a `StagePlan`; `run_stage` turns that into the trainer's
hooks (`stages/trainer.py`): `build_model` (objective, probe-frozen parameters),
`parallelize` (activation checkpointing, then DDP or FSDP2 ZeRO-2), `validate` (the val
loss, recorded in val.jsonl), `export` (one gather of the final weights, written through
`stages.model_io` so eval loads them).  The exported weights are those of the best
validation (the trainer's `Selection`): by val PDMS when the stage has a metric cache,
else by val loss.

Pieces, each small:

* `common_params` — the params every training stage declares (recipe, cadence, switches);
  `train_config` turns them into the trainer's config (AdamW and schedule objects).
* `CacheSource` — the trainer's `EpochSource` over the latent cache's train split, in
  `drive.cache.loader.CacheLoader`'s order; its position follows from the global sample
  count, so a run saved on 2 ranks resumes on 1.
* `make_objective` — wraps the model so that one `forward(batch, generator)` computes the
  stage loss: DDP (and FSDP2) see a real module call.
* `freeze_unreached` — a probe backward pass; parameters the stage loss never reaches get
  `requires_grad=False` (DDP cannot wrap parameters that never receive a gradient).
* `apply_activation_checkpointing` — recompute per-layer FFNs in backward.
* `shard_zero2` — FSDP2 `fully_shard(reshard_after_forward=False)`: parameters, gradients
  and optimizer state sharded, parameters kept gathered between forward and backward.
* `Validator` — the mean stage loss over a fixed slice of the val split with fixed noise,
  so successive values compare the weights and nothing else; with a `metric_cache`
  input, `stages.val_scoring.ValScorer` adds val PDMS, ADE and FDE of planned scenes.
* `train_ego_statistics` — the ego inputs' mean and std over the cache's train split,
  set into the model's buffers at build time (every rank and attempt alike);
  `train_action_statistics` likewise the std of the flow's action offsets
  (`action_norm = "train"`).
* `write_learning_curves` — the validation table (`learning.md`, shown by brainwam) and
  the learning-curve plot (`run/learning_curve.png`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from base.errors import UserError
from pipeline.program import Input, Param, ParamSpace, StageContext
from stages.optim import SCHEDULES, AdamW, schedule_named
from stages.trainer import DataSpec, EpochSource, TrainConfig

VAL_FILE = "val.jsonl"  # in checkpoint_dir (kept across attempts) and in out/run/
SHARDINGS = ("auto", "ddp", "zero2")


def common_params(**defaults: Any) -> dict[str, Param]:
    """The params of every training stage; `defaults` overrides a default per stage."""
    d = {
        "model": "tiny",
        "steps": 100_000,
        "batch_size": 48,
        "lr": 5e-5,
        "schedule": "warmup-cosine",
        "warmup": 200,
        "min_lr_ratio": 0.0,
        "weight_decay": 0.01,
        "adam_beta1": 0.9,
        "adam_beta2": 0.999,
        "adam_eps": 1e-8,
        "save_every": 3000,
        "keep_last": 2,
        "grad_clip": 1.0,
        "grad_accum": 1,
        "bf16": False,
        "activation_checkpointing": False,
        "sharding": "auto",
        "val_every": 1000,
        "val_samples": 256,
        "score_scenes": 64,
        "log_every": 1,
        "progress_every_s": 2.0,
    }
    unknown = set(defaults) - set(d)
    if unknown:
        raise KeyError(f"common_params: unknown default {sorted(unknown)[0]!r}")
    d.update(defaults)
    return {
        "model": Param(str, d["model"], "model config", choices=("tiny", "small", "paper")),
        "steps": Param(int, d["steps"], "optimizer steps"),
        "batch_size": Param(
            int,
            d["batch_size"],
            "global batch per micro-batch, all ranks together (per-rank batch = batch_size / world size)",
        ),
        "lr": Param(float, d["lr"], "peak AdamW learning rate"),
        "schedule": Param(
            str,
            d["schedule"],
            "lr schedule after the warmup: cosine decay to min_lr_ratio, or constant",
            choices=SCHEDULES,
        ),
        "warmup": Param(int, d["warmup"], "linear warmup steps before the schedule"),
        "min_lr_ratio": Param(float, d["min_lr_ratio"], "cosine floor as a fraction of the peak lr"),
        "weight_decay": Param(float, d["weight_decay"], "AdamW weight decay (matrices only)"),
        "adam_beta1": Param(float, d["adam_beta1"], "AdamW beta1"),
        "adam_beta2": Param(float, d["adam_beta2"], "AdamW beta2"),
        "adam_eps": Param(float, d["adam_eps"], "AdamW epsilon"),
        "save_every": Param(int, d["save_every"], "DCP checkpoint every N steps", affects_result=False),
        "keep_last": Param(int, d["keep_last"], "complete checkpoints kept (>= 2)", affects_result=False),
        "grad_clip": Param(float, d["grad_clip"], "max global gradient norm (<= 0 disables)"),
        "grad_accum": Param(int, d["grad_accum"], "micro-batches per optimizer step"),
        "bf16": Param(bool, d["bf16"], "bfloat16 autocast of the forward pass"),
        "activation_checkpointing": Param(
            bool, d["activation_checkpointing"], "recompute per-layer FFN activations in backward"
        ),
        "sharding": Param(
            str,
            d["sharding"],
            "ddp (replicated), zero2 (FSDP2, reshard_after_forward=False); auto: zero2 for the paper config, else ddp",
            choices=SHARDINGS,
        ),
        # Validations are the candidates for the exported weights: both change the result.
        "val_every": Param(
            int,
            d["val_every"],
            "validate every N steps (and at the start and end); the exported weights are the best one's",
        ),
        "val_samples": Param(int, d["val_samples"], "val-split samples per validation loss (0: all)"),
        "score_scenes": Param(
            int,
            d["score_scenes"],
            "with a metric_cache input: val scenes planned and scored (PDMS, ADE/FDE) at each validation (0: all)",
        ),
        "log_every": Param(int, d["log_every"], "metrics.jsonl / TensorBoard every N steps", affects_result=False),
        "progress_every_s": Param(
            float,
            d["progress_every_s"],
            "seconds between progress lines and progress.json updates",
            affects_result=False,
        ),
    }


def scoring_params(video_steps: int | None = 2) -> dict[str, Param]:
    """How a BrainWAM stage plans its val scenes: the start noise (as eval_async's `noise`:
    select with the sampling the report will use) and, with a video branch
    (`video_steps` not None), the video denoising steps."""
    params = {
        "score_noise": Param(
            str,
            "draw",
            "with a metric_cache input: start of the val plans, a draw per batch or the prior's mean (eval's noise)",
            choices=("draw", "zero"),
        ),
    }
    if video_steps is not None:
        params["score_video_steps"] = Param(
            int, video_steps, "with a metric_cache input: video denoising steps of the val plans (0..action steps)"
        )
    return params


MODEL_FIELDS = "model"  # `model.flow.lambda_pred`: a field of the ModelConfig the stage trains


def model_fields() -> dict[str, ParamSpace]:
    """`model.FIELD`: any scalar or tuple field of the stage's ModelConfig, by its dotted
    path (`model.flow.lambda_pred`, `model.cab_layers`, `model.expert.width`), over the
    config `model` names.  A stage that sets none has the params (and fingerprint) it had."""
    return {
        f"{MODEL_FIELDS}.*": ParamSpace(
            _model_field,
            _model_field_keys,
            check=_check_model_fields,
            doc="a ModelConfig field by its dotted path (model/configs.py)",
        )
    }


def _model_field(key: str) -> Param | str | None:
    from model.configs import FIELD_CHOICES, field_refusal, settable_fields

    if (why := field_refusal(key)) is not None:
        return why
    kind = settable_fields().get(key)
    if kind is None:
        return None
    if kind.item is not None:
        return Param(list, None, f"ModelConfig.{key} (a list of {kind.item.__name__})")
    return Param(kind.type, None, f"ModelConfig.{key}", choices=FIELD_CHOICES.get(key))


def _model_field_keys() -> list[str]:
    from model.configs import settable_fields

    return list(settable_fields())


def _check_model_fields(p: dict[str, Any]) -> list[tuple[str, str]]:
    """The config `stage_config` builds from these params, or the key it refuses."""
    from model.configs import FieldError

    try:
        stage_config(p, p["variant"])
    except FieldError as exc:
        return [(f"{MODEL_FIELDS}.{exc.key.partition('[')[0]}", exc.problem)]
    except UserError as exc:
        return [(model_field_params(p)[0], str(exc))]
    return []


def model_field_params(p: dict[str, Any]) -> list[str]:
    """The `model.FIELD` params among `p` (sorted)."""
    return sorted(k for k in p if k.startswith(MODEL_FIELDS + "."))


def metric_cache_input() -> dict[str, Input]:
    """The optional input that makes a training stage score val scenes and select by PDMS."""
    return {
        "metric_cache": Input(
            "metric-cache",
            "PDM scorer inputs: val PDMS and ADE/FDE at every validation; the exported checkpoint is the best val PDMS",
            optional=True,
        )
    }


def check_params(p: dict[str, Any], stage: str) -> None:
    """Range checks the types alone cannot express; one line naming the key."""
    where = f"stage {stage}.params"
    for key in ("steps", "batch_size", "grad_accum", "val_every", "log_every", "save_every"):
        if p[key] < 1:
            raise UserError(f"{where}.{key}: must be >= 1, got {p[key]}")
    for key in ("warmup", "val_samples", "score_scenes", "progress_every_s"):
        if p[key] < 0:
            raise UserError(f"{where}.{key}: must be >= 0, got {p[key]}")
    if not p["lr"] > 0:
        raise UserError(f"{where}.lr: must be > 0, got {p['lr']}")
    if not 0.0 <= p["min_lr_ratio"] <= 1.0:
        raise UserError(f"{where}.min_lr_ratio: must be in [0, 1], got {p['min_lr_ratio']}")
    if p["weight_decay"] < 0:
        raise UserError(f"{where}.weight_decay: must be >= 0, got {p['weight_decay']}")
    for key in ("adam_beta1", "adam_beta2"):
        if not 0.0 <= p[key] < 1.0:
            raise UserError(f"{where}.{key}: must be in [0, 1), got {p[key]}")
    if not p["adam_eps"] > 0:
        raise UserError(f"{where}.adam_eps: must be > 0, got {p['adam_eps']}")


def resolve_sharding(p: dict[str, Any]) -> str:
    return ("zero2" if p["model"] == "paper" else "ddp") if p["sharding"] == "auto" else p["sharding"]


def train_config(p: dict[str, Any]) -> TrainConfig:
    """The trainer's config for a stage's params: AdamW, the lr schedule, cadence, switches."""
    return TrainConfig(
        steps=p["steps"],
        optimizer=AdamW(
            lr=p["lr"], betas=(p["adam_beta1"], p["adam_beta2"]), eps=p["adam_eps"], weight_decay=p["weight_decay"]
        ),
        schedule=schedule_named(p["schedule"], p["warmup"], p["min_lr_ratio"]),
        save_every=p["save_every"],
        keep_last=p["keep_last"],
        grad_clip=p["grad_clip"],
        grad_accum=p["grad_accum"],
        bf16=p["bf16"],
        log_every=p["log_every"],
        val_every=p["val_every"],
        progress_every_s=p["progress_every_s"],
    )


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


# -- the objective and its preparation -----------------------------------------------


def make_objective(net, stage: str):
    """`forward(batch, generator)` = the stage's loss terms; an nn.Module for DDP / FSDP2."""
    import torch.nn as nn

    class _Body(nn.Module):
        """The model and its stage loss as a forward (the root unit under FSDP2)."""

        def __init__(self) -> None:
            super().__init__()
            self.net = net

        def forward(self, batch: dict, generator) -> dict:
            return self.net.loss(stage, batch, generator)

    class _Objective(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body = _Body()
            # What build_model found, for model.json: branches frozen by the stage,
            # parameters the loss never reaches.
            self.frozen_modules: list[str] = []
            self.unreached: list[str] = []

        @property
        def net(self):
            return self.body.net

        def forward(self, batch: dict, generator) -> dict:
            return self.body(batch, generator)

    return _Objective()


def freeze_unreached(objective, cfg, stage: str, device) -> list[str]:
    """Freeze the parameters one stage-loss backward pass leaves without a gradient.

    Which parameters the loss reaches is fixed by the architecture (the prefix mask leaves
    the VLM's last layer's outputs unread, stage 1 never runs the VLA branch, ...), so one
    probe on a random batch decides it.  They would not move anyway (AdamW skips
    parameters without a gradient); frozen, DDP accepts the module.  Returns their names.
    """
    import torch

    from model import random_batch

    gen = torch.Generator().manual_seed(0)
    batch = random_batch(cfg, batch_size=1, generator=gen)
    batch = {k: v.to(device) for k, v in batch.items()}
    terms = objective(batch, gen)
    terms["loss"].backward()
    frozen = []
    for name, param in objective.named_parameters():
        if param.requires_grad and param.grad is None:
            param.requires_grad_(False)
            frozen.append(name)
        param.grad = None
    return frozen


def apply_activation_checkpointing(module) -> int:
    """Recompute every per-layer FFN (`…layers.N.mlp`, `…blocks.N.ffn`, expert FFNs) in
    backward instead of storing its wide hidden activations.  Returns how many.

    torch's composable `checkpoint` (non-reentrant, RNG state preserved) hooks the FFN
    module itself, so parameter names and state-dict keys stay as they are.
    """
    from torch.distributed._composable import checkpoint

    count = 0
    for name, sub in module.named_modules():
        parts = name.split(".")
        if len(parts) >= 2 and parts[-1] in ("ffn", "mlp") and parts[-2].isdigit():
            checkpoint(sub)
            count += 1
    return count


def shard_zero2(objective) -> int:
    """FSDP2 over every leaf module with parameters, then the root (the rest).

    The model calls the submodules of a backbone block one by one (norm, q/k/v, FFN)
    rather than the block's forward, so the unit of sharding is the leaf module, whose
    forward is what runs; raw parameters (e.g. AdaLN tables) belong to the root unit,
    gathered at the objective's forward.  `reshard_after_forward=False` keeps gathered
    parameters until backward: gradients and optimizer state stay sharded (ZeRO-2).
    """
    from torch.distributed.fsdp import fully_shard

    count = 0
    for name, sub in list(objective.body.named_modules()):
        if name and not list(sub.children()) and any(True for _ in sub.parameters(recurse=False)):
            fully_shard(sub, reshard_after_forward=False)
            count += 1
    fully_shard(objective.body, reshard_after_forward=False)
    return count


# -- validation ----------------------------------------------------------------------


class Validator:
    """Mean stage loss over the first `samples` rows of the val split, fixed noise.

    Val batch j (of `batch` rows, cache order) is evaluated by rank j mod world size with
    a generator seeded from (seed, j): the figure depends only on the weights.
    """

    def __init__(self, cache, seed: int, samples: int, batch: int, rank: int, world_size: int):
        import torch

        rows = cache.rows_of("val")
        if len(rows) == 0:
            raise UserError(f"latent cache {cache.path}: the val split is empty (validation needs it)")
        if samples > 0:
            rows = rows[:samples]
        chunks = list(torch.split(rows, max(1, batch)))
        self.cache = cache
        self.seed = seed
        self.rank = rank
        self.world_size = world_size
        self.mine = [(j, c) for j, c in enumerate(chunks) if j % world_size == rank]
        self.samples = len(rows)

    def evaluate(self, objective, device) -> dict[str, float]:
        """All ranks call this together; returns the global mean of every loss term."""
        import numpy as np
        import torch

        from base.ranks import Ranks
        from base.seeds import derive_seed

        sums: dict[str, float] = {}
        count = 0
        with torch.no_grad():
            for j, rows in self.mine:
                batch = {k: v.to(device) for k, v in self.cache.gather(rows).items()}
                gen = torch.Generator().manual_seed(derive_seed(self.seed, "val", j))
                terms = objective(batch, gen)
                n = len(rows)
                for key, value in terms.items():
                    sums[key] = sums.get(key, 0.0) + float(value.detach().float()) * n
                count += n
        keys = sorted(sums) if sums else []
        ranks = Ranks.current()
        if ranks.world_size > 1:
            # A rank without a val batch has no term names; it takes them from the others.
            keys = sorted({k for ks in ranks.gather(keys) for k in ks})
            vec = ranks.sum(np.array([sums.get(k, 0.0) for k in keys] + [float(count)], dtype=np.float64))
            values, count = vec[:-1].tolist(), int(vec[-1])
        else:
            values = [sums[k] for k in keys]
        return {k: v / max(1, count) for k, v in zip(keys, values)}


@dataclass
class ValLog:
    """Validation records: appended in checkpoint_dir (survives attempts), copied to out/run."""

    ctx: StageContext
    tb: Any = None
    records: list[dict] = field(default_factory=list)

    @property
    def path(self) -> Path:
        return self.ctx.checkpoint_dir / VAL_FILE

    def add(self, step: int, terms: dict[str, float], scores: dict[str, float] | None = None) -> None:
        if not self.ctx.is_rank0:
            return
        from artifacts.atomic import write_text

        record = {"step": step, **{f"val.{k}" if k != "loss" else "val_loss": v for k, v in terms.items()}}
        record.update(scores or {})
        lines = self.path.read_text().splitlines() if self.path.is_file() else []
        lines.append(json.dumps(record, sort_keys=True))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_text(self.path, "\n".join(lines) + "\n")
        if self.tb is None:
            from torch.utils.tensorboard import SummaryWriter

            self.ctx.run_dir.mkdir(parents=True, exist_ok=True)
            self.tb = SummaryWriter(log_dir=str(self.ctx.run_dir / "tb"), filename_suffix=".val")
        for key, value in record.items():
            if key != "step":
                self.tb.add_scalar(key.replace(".", "/"), value, step)
        self.tb.flush()

    def history(self) -> list[dict]:
        """One record per step (the last written wins), ascending."""
        if not self.path.is_file():
            return []
        by_step: dict[int, dict] = {}
        for line in self.path.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                by_step[int(rec["step"])] = rec
        return [by_step[s] for s in sorted(by_step)]

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
            self.tb = None


# -- the stage -----------------------------------------------------------------------


@dataclass
class StagePlan:
    """What differs between the three stages."""

    stage: str  # model loss: wam | vla | fuse
    config: Any  # the ModelConfig (variant applied)
    config_name: str
    variant: str
    build_net: Callable[[], Any]  # -> the model with its starting weights
    build_kwargs: dict[str, Any]  # recorded by model_io.save_model
    prepare: Callable[[Any], list[str]] | None = None  # (net) -> frozen module names, stage 3
    extra: dict[str, Any] = field(default_factory=dict)  # recorded in model.json
    build_replica: Callable[[], Any] | None = None  # a net to receive final weights (default build_net)
    ego_stats: tuple[Any, Any] | None = None  # (mean, std) checked by the stage; default: from the cache
    action_stats: Any = None  # the action std checked by the stage; default: from the cache


# Receives a stage's TrainTask and returns the one to train: the seam through which test
# plugins wrap `step` to inject faults (a hold at a step, a failure, a NaN).
WrapTask = Callable[[Any], Any]


def stage_config(p: dict[str, Any], variant: str):
    """The ModelConfig a BrainWAM training stage trains for its params: the named config
    as `variant`, with the params' ego token and `model.FIELD` values (which must leave it
    that variant).  Its `data` is the sample contract the stage reads from its cache and
    the exported model reads ever after."""
    import model
    from model.configs import FieldError, variant_name, with_fields

    cfg = model.with_variant(model.get_config(p["model"]), variant)
    if "ego_token" in p:
        cfg = dataclasses.replace(cfg, ego_token=p["ego_token"])
    keys = model_field_params(p)
    if keys:
        cfg = with_fields(cfg, {k[len(MODEL_FIELDS) + 1 :]: p[k] for k in keys})
        if variant_name(cfg) != variant:
            switch = next((k for k in keys if k.endswith((".fusion", ".cab_layers"))), keys[0])
            raise FieldError(
                switch[len(MODEL_FIELDS) + 1 :],
                f"makes the model {variant_name(cfg)!r}, this stage trains {variant!r} (set the variant instead)",
            )
    return cfg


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
    from stages.trainer import placement

    p = ctx.params
    cache = open_cache(cache_artifact, plan.config)
    where = placement(ctx)
    validator = Validator(
        cache, ctx.seed, p["val_samples"], max(1, p["batch_size"] // where.world_size), where.rank, where.world_size
    )
    scorer = val_scorer(ctx, plan, cache, where)
    ego_stats = plan.ego_stats or train_ego_statistics(cache)
    action_stats = plan.action_stats if plan.action_stats is not None else train_action_statistics(cache, plan.config)
    val_log = ValLog(ctx)
    task = stage_task(
        ctx, plan, cache, validator, val_log, scorer, ego_stats, selection_for(scorer), action_stats=action_stats
    )
    if wrap_task is not None:
        task = wrap_task(task)
    summary, history = train_and_record(ctx, task, val_log, scorer)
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
    from stages.val_scoring import ValScorer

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
    from stages.trainer import Selection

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


def train_and_record(ctx: StageContext, task, val_log: ValLog, scorer) -> tuple[dict[str, Any], list[dict]]:
    """Train `task` with the shared loop; rank 0 then writes run/val.jsonl, learning.md and
    the learning-curve plot.  Returns the trainer's summary and the validation records."""
    from artifacts.atomic import write_text
    from stages.trainer import train

    try:
        summary = train(ctx, train_config(ctx.params), task)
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
    from stages.val_scoring import LEARNING_PLOT, LEARNING_TABLE, learning_table, train_records, write_learning_plot

    write_text(ctx.out_dir / LEARNING_TABLE, learning_table(ctx.stage, history, chosen, scored))
    write_learning_plot(ctx.run_dir / LEARNING_PLOT, ctx.stage, history, train_records(ctx.run_dir), chosen["step"])


def stage_task(
    ctx: StageContext,
    plan: StagePlan,
    cache,
    validator: Validator,
    val_log: ValLog,
    scorer=None,
    ego_stats: tuple[Any, Any] | None = None,
    selection=None,
    action_stats: Any = None,
):
    """The trainer's hooks for one stage; with a `selection` (run_stage gives one) the best
    validation's weights are exported, else the final ones."""
    import torch

    from stages.trainer import TrainTask, placement, replicate

    p = ctx.params
    sharding = resolve_sharding(p)
    device = placement(ctx).device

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
        shard_zero2(objective)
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
    """Rank 0: model.json + model.safetensors through model_io (the one write)."""
    from stages.model_io import save_model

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
