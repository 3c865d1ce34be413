"""train_coord — stage 3: freeze both branches, train CAB, CIF and the fused decoder.

Inputs: the latent cache and the two branch checkpoints (`wam` from train_wam, `vla`
from train_vla), each a model artifact (model.json + model.safetensors).  The network is
the chosen variant (`brainwam`, `cab-only`, `cif-only`) with its `video.*` weights
from the WAM checkpoint and its `vlm.*` weights from the VLA checkpoint.  `tri-mot`
(the baseline with one shared action expert) takes only the two backbones from them and
trains with `mode = "full"`.
`mode = "frozen"` (the paper's recipe): both backbones and both experts are frozen and in
eval mode, the optimizer holds only CAB, fusion and decoder parameters, and the frozen
parts build no autograd graph except where a trainable CAB output flows through them.
`mode = "full"`: every parameter trains (the paper's full fine-tuning ablation).
Loss: L_fuse (`model.loss_fuse`).
Ego standardisation: the statistics are recomputed from the `cache` input's train split,
and every branch expert that reads the ego token must hold the same ones bit for bit
(both branches were trained on that cache); a mismatch is one line naming the input.
Outputs as in train_wam.
"""

from __future__ import annotations

from pipeline.program import Input, Param, Program, StageContext
from tasks.params import common_params, ego_token_param, metric_cache_input, model_fields, scoring_params
from tasks.run import WrapTask

PROGRAM = Program(
    name="train_coord",
    output_kind="checkpoint",
    show=("learning.md",),
    inputs={
        "cache": Input("latent-cache", "cached training samples (train and val splits)"),
        "wam": Input("checkpoint", "the stage-1 model artifact (train_wam)"),
        "vla": Input("checkpoint", "the stage-2 model artifact (train_vla)"),
        **metric_cache_input(),
    },
    params={
        **common_params(),
        **model_fields(),
        **scoring_params(),
        "variant": Param(
            str, "brainwam", "model variant trained in stage 3", choices=("brainwam", "cab-only", "cif-only", "tri-mot")
        ),
        **ego_token_param(),
        "mode": Param(
            str, "frozen", "frozen: only CAB, fusion and decoder train; full: everything", choices=("frozen", "full")
        ),
    },
    doc="Stage 3: load both branch checkpoints, freeze them, train CAB + CIF + decoder on L_fuse.",
)


def _config(p: dict):
    from tasks.params import stage_config

    return stage_config(p, p["variant"])


def reads_samples(p: dict):
    """The sample contract this stage reads from its cache (and its exported model reads)."""
    return _config(p).data


def main(ctx: StageContext, wrap_task: WrapTask | None = None) -> dict:
    import model
    from model.freeze import trainable_parameters
    from tasks.brainwam import StagePlan, run_stage
    from tasks.cache_data import open_cache, train_action_statistics, train_ego_statistics
    from tasks.coordination import BRANCHES, load_branch_weights, load_branches
    from tasks.params import check_params

    p = ctx.params
    check_params(p, ctx.stage)
    cfg = _config(p)
    # Recomputed from this stage's cache; the branches' experts were trained with the same.
    cache = open_cache(ctx.inputs["cache"], cfg)
    ego_stats = train_ego_statistics(cache)
    action_std = train_action_statistics(cache, cfg)
    branches = load_branches(ctx.inputs, p, cfg, ego_stats, action_std)
    video = branches["wam"][0]["build"].get("pretrained_video")
    vlm = branches["vla"][0]["build"].get("pretrained_vlm")
    build_kwargs = {"seed": ctx.seed, "pretrained_video": video, "pretrained_vlm": vlm}

    def replica():
        return model.build(cfg, **build_kwargs)

    def build_net():
        net = replica()
        load_branch_weights(net, branches, p["variant"], ctx.inputs)
        return net

    def prepare(net) -> list[str]:
        trainable_parameters(net, p["mode"])
        return [attr for _, _, attr in BRANCHES] if p["mode"] == "frozen" else []

    plan = StagePlan(
        stage="fuse",
        config=cfg,
        config_name=p["model"],
        variant=p["variant"],
        build_net=build_net,
        build_kwargs=build_kwargs,
        prepare=prepare,
        build_replica=replica,
        extra={"mode": p["mode"], "branches": {n: ctx.inputs[n].digest for n, _, _ in BRANCHES}},
        ego_stats=ego_stats,
        action_stats=action_std,
    )
    summary = run_stage(ctx, plan, ctx.inputs["cache"], wrap_task)
    summary["mode"] = p["mode"]
    return summary
