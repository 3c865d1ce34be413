"""The params every training stage declares, and the configs they become.

* `common_params` — the recipe (the optimizer and schedule of `training.optim`'s
  `OPTIMIZERS` and `SCHEDULES`),
  cadence and switches every training stage declares; `check_params` their ranges;
  `train_config` turns them into the trainer's `TrainConfig`;
* `scoring_params`, `metric_cache_input` — how a stage plans and scores its val scenes;
* `model_fields` — `model.FIELD` params: any field of the stage's ModelConfig;
  `stage_config` is the ModelConfig the params make.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from base.errors import FieldError, UserError
from base.sample import CONFIG_NAMES
from pipeline.program import Input, Param, ParamSpace
from training.config import TrainConfig
from training.optim import OPTIMIZERS, SCHEDULES, optimizer_named, schedule_named

SHARDINGS = ("auto", "ddp", "zero2")


def common_params(**defaults: Any) -> dict[str, Param]:
    """The params of every training stage; `defaults` overrides a default per stage."""
    d = {
        "model": "tiny",
        "steps": 100_000,
        "batch_size": 48,
        "optimizer": "adamw",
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
        "ema": 0.0,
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
        "model": Param(str, d["model"], "model config", choices=CONFIG_NAMES),
        "steps": Param(int, d["steps"], "optimizer steps"),
        "batch_size": Param(
            int,
            d["batch_size"],
            "global batch per micro-batch, all ranks together (per-rank batch = batch_size / world size)",
        ),
        "optimizer": Param(
            str,
            d["optimizer"],
            "the optimizer (training.optim.OPTIMIZERS); lr and weight_decay set every one, adam_* Adam's",
            choices=tuple(OPTIMIZERS),
        ),
        "lr": Param(float, d["lr"], "peak learning rate"),
        "schedule": Param(
            str,
            d["schedule"],
            "lr schedule after the warmup: cosine decay to min_lr_ratio, or constant",
            choices=tuple(SCHEDULES),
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
        "ema": Param(
            float,
            d["ema"],
            "decay of a moving average of the weights, which validation scores and the export writes (0: none)",
        ),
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


def ego_token_param() -> dict[str, Param]:
    """Which action experts carry the ego-state token: a stage whose model has a WAM expert."""
    return {
        "ego_token": Param(
            str,
            "vla",
            "which action experts carry the ego-state token E: vla (the VLA "
            "expert only, the paper) or both (the WAM expert too)",
            choices=("vla", "both"),
        )
    }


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
        return [(_refused_field(p), str(exc))]
    return []


def _refused_field(p: dict[str, Any]) -> str:
    """The `model.FIELD` param the config refuses on its own (the first one, when only
    their combination is refused): a config check names no key, and a stage may set
    several fields."""
    keys = model_field_params(p)
    others = {k: v for k, v in p.items() if k not in keys}
    for key in keys:
        try:
            stage_config({**others, key: p[key]}, p["variant"])
        except UserError:
            return key
    return keys[0]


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


# The common params named otherwise than the TrainConfig field they set (by its path).
PARAM_OF_FIELD = {
    "optimizer.lr": "lr",
    "optimizer.betas[0]": "adam_beta1",
    "optimizer.betas[1]": "adam_beta2",
    "optimizer.eps": "adam_eps",
    "optimizer.weight_decay": "weight_decay",
    "schedule.warmup": "warmup",
    "schedule.min_lr_ratio": "min_lr_ratio",
}


def check_params(p: dict[str, Any], stage: str) -> None:
    """The ranges of a training stage's params; one line naming the key.  The trainer's
    settings are checked by `TrainConfig.check` (the one home of those rules), under the
    names of the params that set them; here only what the loop does not know."""
    where = f"stage {stage}.params"
    # A stage's validations are the candidates for its exported weights: it validates
    # periodically, where the loop alone may validate only at the end (val_every = 0).
    for key in ("batch_size", "val_every"):
        if p[key] < 1:
            raise UserError(f"{where}.{key}: must be >= 1, got {p[key]}")
    for key in ("val_samples", "score_scenes"):
        if p[key] < 0:
            raise UserError(f"{where}.{key}: must be >= 0, got {p[key]}")
    try:
        train_config(p).check("trainer")
    except FieldError as exc:
        field = f"{exc.root}.{exc.key}".removeprefix("trainer.")
        raise UserError(f"{where}.{PARAM_OF_FIELD.get(field, field)}: {exc.problem}") from None


def resolve_sharding(p: dict[str, Any]) -> str:
    return ("zero2" if p["model"] == "paper" else "ddp") if p["sharding"] == "auto" else p["sharding"]


def train_config(p: dict[str, Any]) -> TrainConfig:
    """The trainer's config for a stage's params: AdamW, the lr schedule, cadence, switches."""
    return TrainConfig(
        steps=p["steps"],
        optimizer=optimizer_named(
            p["optimizer"], p["lr"], (p["adam_beta1"], p["adam_beta2"]), p["adam_eps"], p["weight_decay"]
        ),
        schedule=schedule_named(p["schedule"], p["warmup"], p["min_lr_ratio"]),
        save_every=p["save_every"],
        keep_last=p["keep_last"],
        grad_clip=p["grad_clip"],
        grad_accum=p["grad_accum"],
        ema=p["ema"],
        bf16=p["bf16"],
        log_every=p["log_every"],
        val_every=p["val_every"],
        progress_every_s=p["progress_every_s"],
    )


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
