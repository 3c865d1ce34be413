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
from stages.training_common import WrapTask
from stages.training_params import common_params, metric_cache_input, model_fields, scoring_params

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
        "ego_token": Param(
            str,
            "vla",
            "which action experts carry the ego-state token E: vla (the VLA "
            "expert only, the paper) or both (the WAM expert too)",
            choices=("vla", "both"),
        ),
        "mode": Param(
            str, "frozen", "frozen: only CAB, fusion and decoder train; full: everything", choices=("frozen", "full")
        ),
    },
    doc="Stage 3: load both branch checkpoints, freeze them, train CAB + CIF + decoder on L_fuse.",
)

BRANCHES = (("wam", "wam-only", "video"), ("vla", "vla-only", "vlm"))


def _where(artifact, name: str) -> str:
    return f"input {name} ({artifact.stage}:v{artifact.version}, {artifact.path})"


def load_branch(artifact, name: str, want_variant: str, config_name: str):
    """The branch model of an input artifact, checked against what stage 3 needs."""
    from base.errors import UserError
    from model.persist import load_model, read_model_json

    meta = read_model_json(artifact)
    where = _where(artifact, name)
    if meta["variant"] != want_variant:
        raise UserError(f"{where}: model variant is {meta['variant']!r}, stage 3 needs {want_variant!r}")
    if meta["config"] != config_name:
        raise UserError(f"{where}: model config is {meta['config']!r}, this stage trains {config_name!r}")
    return meta, load_model(artifact)


def _config(p: dict):
    from stages.training_params import stage_config

    return stage_config(p, p["variant"])


def reads_samples(p: dict):
    """The sample contract this stage reads from its cache (and its exported model reads)."""
    return _config(p).data


def main(ctx: StageContext, wrap_task: WrapTask | None = None) -> dict:
    import model
    from base.errors import UserError
    from model.branches import check_action_stats, check_branch_fields, check_ego_stats, check_ego_token
    from model.freeze import trainable_parameters
    from stages.training_common import StagePlan, open_cache, run_stage, train_action_statistics, train_ego_statistics
    from stages.training_params import check_params

    p = ctx.params
    check_params(p, ctx.stage)
    cfg = _config(p)
    # Recomputed from this stage's cache; the branches' experts were trained with the same.
    cache = open_cache(ctx.inputs["cache"], cfg)
    ego_stats = train_ego_statistics(cache)
    action_std = train_action_statistics(cache, cfg)
    branches = {}
    for name, variant, attr in BRANCHES:
        meta, net = load_branch(ctx.inputs[name], name, variant, p["model"])
        if p["variant"] != "tri-mot":
            where = _where(ctx.inputs[name], name)
            check_ego_token(net, name, where, p["ego_token"])
            check_branch_fields(net, name, where, cfg)
            check_ego_stats(net, name, where, ego_stats, ctx.inputs["cache"].path)
            check_action_stats(net, name, where, action_std, ctx.inputs["cache"].path)
        branches[name] = (meta, getattr(net, attr).state_dict())
    video = branches["wam"][0]["build"].get("pretrained_video")
    vlm = branches["vla"][0]["build"].get("pretrained_vlm")
    build_kwargs = {"seed": ctx.seed, "pretrained_video": video, "pretrained_vlm": vlm}

    def replica():
        return model.build(cfg, **build_kwargs)

    def build_net():
        net = replica()
        for name, _, attr in BRANCHES:
            target = getattr(net, attr)
            source = branches[name][1]
            if p["variant"] == "tri-mot":
                # Tri-MoT's branches are the backbones alone: take those tensors, not the experts'.
                source = {k: v for k, v in source.items() if k in target.state_dict()}
            try:
                target.load_state_dict(source, strict=True)
            except RuntimeError as exc:
                first = str(exc).strip().splitlines()
                detail = first[1].strip() if len(first) > 1 else first[0]
                raise UserError(
                    f"input {name} ({ctx.inputs[name].path}): its {attr} weights do not fit "
                    f"the {p['variant']} model: {detail}"
                ) from None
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
