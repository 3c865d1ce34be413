"""train_vla — stage 2: the vision-language-action model (Qwen3-VL + VLA action expert).

Loss L_sem, the VLA expert's flow-matching loss (`model.loss_vla`).  The network is the
`vla-only` variant of the chosen model config: the stage-2 checkpoint is both the VLA
branch that stage 3 loads and the VLA-only model of the paper's ablation.  Outputs as
in train_wam.
"""

from __future__ import annotations

from pipeline.program import Input, Param, Program, StageContext
from stages.training_common import common_params

PROGRAM = Program(
    name="train_vla",
    output_kind="checkpoint",
    inputs={"cache": Input("latent-cache", "cached training samples (train and val splits)")},
    params={
        **common_params(),
        "variant": Param(str, "vla-only", "the model this stage trains: the VLA branch alone "
                         "(also the paper's vla-only row)", choices=("vla-only",)),
        "pretrained_vlm": Param(str, "", "transformers Qwen3-VL-4B folder to start from (and its "
                                "tokenizer); empty: random init, byte tokenizer"),
    },
    doc="Stage 2: train the VLA branch (L_sem) on the latent cache.",
    resumable=True,
)

VARIANT = "vla-only"


def main(ctx: StageContext) -> dict:
    import model
    from stages.training_common import StagePlan, check_params, run_stage

    ctx.params = PROGRAM.resolve_params(ctx.params, f"stage {ctx.stage}.params")
    p = ctx.params
    check_params(p, ctx.stage)
    cfg = model.with_variant(model.get_config(p["model"]), VARIANT)
    vlm = p["pretrained_vlm"] or None
    plan = StagePlan(
        stage="vla", config=cfg, config_name=p["model"], variant=VARIANT,
        build_net=lambda: model.build(cfg, pretrained_vlm=vlm, seed=ctx.seed),
        build_kwargs={"seed": ctx.seed, "pretrained_vlm": vlm},
    )
    return run_stage(ctx, plan, ctx.inputs["cache"])
