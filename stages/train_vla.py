"""train_vla — stage 2: the vision-language-action model (Qwen3-VL + VLA action expert).

Loss L_sem, the VLA expert's flow-matching loss (`model.loss_vla`).  The network is the
`vla-only` variant of the chosen model config: the stage-2 checkpoint is both the VLA
branch that stage 3 loads and the VLA-only model of the paper's ablation.  Outputs as
in train_wam (val plans, having no video branch, take no video steps).
"""

from __future__ import annotations

from pipeline.program import Input, Param, Program, StageContext, need_folder
from tasks.params import common_params, metric_cache_input, model_fields, scoring_params
from tasks.run import WrapTask

PROGRAM = Program(
    name="train_vla",
    output_kind="checkpoint",
    show=("learning.md",),
    inputs={"cache": Input("latent-cache", "cached training samples (train and val splits)"), **metric_cache_input()},
    params={
        **common_params(),
        **model_fields(),
        **scoring_params(video_steps=None),
        "variant": Param(
            str,
            "vla-only",
            "the model this stage trains: the VLA branch alone (also the paper's vla-only row)",
            choices=("vla-only",),
        ),
        "pretrained_vlm": Param(
            str,
            "",
            "transformers Qwen3-VL-4B folder to start from (and its tokenizer); empty: random init, byte tokenizer",
        ),
    },
    doc="Stage 2: train the VLA branch (L_sem) on the latent cache.",
    preflight=lambda p: need_folder("pretrained_vlm", p["pretrained_vlm"]),
)


def reads_samples(p: dict):
    """The sample contract this stage reads from its cache (and its exported model reads)."""
    from tasks.params import stage_config

    return stage_config(p, "vla-only").data


def main(ctx: StageContext, wrap_task: WrapTask | None = None) -> dict:
    from tasks.brainwam import run_branch_stage

    return run_branch_stage(ctx, stage="vla", variant="vla-only", pretrained_key="pretrained_vlm", wrap_task=wrap_task)
