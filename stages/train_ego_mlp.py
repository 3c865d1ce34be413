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

from base.errors import UserError
from pipeline.program import Input, Param, Program, StageContext
from tasks.params import common_params, metric_cache_input
from tasks.run import WrapTask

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


def main(ctx: StageContext, wrap_task: WrapTask | None = None) -> dict:
    """Train; `wrap_task` (tests) receives the TrainTask and returns the one to train."""
    from drive.cache.store import LatentCache
    from tasks.ego_mlp import EgoRows, ego_task, ego_val_scorer
    from tasks.env import run_env
    from tasks.params import check_params
    from tasks.run import train_and_record, val_summary
    from training.validation import Validator, ValLog

    p = ctx.params
    # The training stages' range checks; the common keys this stage drops take their
    # defaults, which pass them.
    check_params({**{k: v.default for k, v in common_params().items()}, **p}, ctx.stage)
    cache = LatentCache.open(ctx.inputs["cache"].path)
    rows = EgoRows(cache)
    cfg = rows.config(p)
    cfg.check(f"stage {ctx.stage}.params")
    train_rows = cache.rows_of("train")
    if len(train_rows) == 0:
        raise UserError(f"stage {ctx.stage}: latent cache {cache.path} has an empty train split")
    env = run_env(ctx)
    at = env.placement
    validator = Validator(
        rows, ctx.seed, p["val_samples"], max(1, p["batch_size"] // at.world_size), at.rank, at.world_size
    )
    val_log = ValLog(env)
    scorer = ego_val_scorer(ctx, cache, at)
    task = ego_task(ctx, at.device, cfg, rows, train_rows, validator, val_log, scorer)
    if wrap_task is not None:
        task = wrap_task(task)
    summary, history = train_and_record(ctx, env, task, val_log, scorer)
    summary.update(stage_loss="l1", network="ego_status_mlp", history=cfg.history, train_samples=len(train_rows))
    summary.update(val_summary(history, validator.samples))
    return summary
