"""train_wam — stage 1: the world-action model (Wan2.2 DiT + WAM action expert).

Loss L_WAM = L_vid + lambda * L_pred with independent video and action timesteps
(`model.loss_wam`).  The network is the `wam-only` variant of the chosen model config:
the stage-1 checkpoint is both the WAM branch that stage 3 loads and the WAM-only
model of the paper's ablation.  Output (kind checkpoint): model.json +
model.safetensors (model.persist) of the best validation (by val PDMS with a
`metric_cache` input, else by val loss), learning.md (the validation table),
train_state.json, run/ (metrics.jsonl, val.jsonl, TensorBoard events,
learning_curve.png); the DCP training state lives in the checkpoints.
"""

from __future__ import annotations

from pipeline.program import Input, Param, Program, StageContext, need_folder
from tasks.params import common_params, ego_token_param, metric_cache_input, model_fields, scoring_params
from tasks.run import WrapTask

PROGRAM = Program(
    name="train_wam",
    output_kind="checkpoint",
    show=("learning.md",),
    inputs={"cache": Input("latent-cache", "cached training samples (train and val splits)"), **metric_cache_input()},
    params={
        **common_params(),
        **model_fields(),
        **scoring_params(),
        "variant": Param(
            str,
            "wam-only",
            "the model this stage trains: the WAM branch alone (also the paper's wam-only row)",
            choices=("wam-only",),
        ),
        **ego_token_param(),
        "pretrained_video": Param(str, "", "diffusers Wan2.2-TI2V-5B folder to start from; empty: random init"),
    },
    doc="Stage 1: train the WAM branch (L_vid + lambda * L_pred) on the latent cache.",
    preflight=lambda p: need_folder("pretrained_video", p["pretrained_video"]),
)


def reads_samples(p: dict):
    """The sample contract this stage reads from its cache (and its exported model reads)."""
    from tasks.params import stage_config

    return stage_config(p, "wam-only").data


def main(ctx: StageContext, wrap_task: WrapTask | None = None) -> dict:
    from tasks.brainwam import run_branch_stage

    return run_branch_stage(
        ctx, stage="wam", variant="wam-only", pretrained_key="pretrained_video", wrap_task=wrap_task
    )
