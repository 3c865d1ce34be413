"""Stage 3's two branches: each input's model, checked against the coordination model,
and the network that takes their weights (`video.*` from the WAM branch, `vlm.*` from the
VLA branch)."""

from __future__ import annotations

from typing import Any

from base.errors import UserError

# (input name, the variant it must hold, the network attribute it fills)
BRANCHES = (("wam", "wam-only", "video"), ("vla", "vla-only", "vlm"))


def branch_where(artifact, name: str) -> str:
    return f"input {name} ({artifact.stage}:v{artifact.version}, {artifact.path})"


def load_branch(artifact, name: str, want_variant: str, config_name: str):
    """The branch model of an input artifact, checked against what stage 3 needs."""
    from model.persist import load_model, read_model_json

    meta = read_model_json(artifact)
    where = branch_where(artifact, name)
    if meta["variant"] != want_variant:
        raise UserError(f"{where}: model variant is {meta['variant']!r}, stage 3 needs {want_variant!r}")
    if meta["config"] != config_name:
        raise UserError(f"{where}: model config is {meta['config']!r}, this stage trains {config_name!r}")
    return meta, load_model(artifact)


def load_branches(inputs, p: dict[str, Any], cfg, ego_stats, action_std) -> dict[str, tuple[dict, dict]]:
    """Each branch's (model.json, weights of the part stage 3 takes).  Every branch but
    Tri-MoT's must have been trained under `cfg`'s shaping fields, ego token and the
    `cache` input's standardisation (model/branches.py)."""
    from model.branches import check_action_stats, check_branch_fields, check_ego_stats, check_ego_token

    branches = {}
    for name, variant, attr in BRANCHES:
        meta, net = load_branch(inputs[name], name, variant, p["model"])
        if p["variant"] != "tri-mot":
            where = branch_where(inputs[name], name)
            check_ego_token(net, name, where, p["ego_token"])
            check_branch_fields(net, name, where, cfg)
            check_ego_stats(net, name, where, ego_stats, inputs["cache"].path)
            check_action_stats(net, name, where, action_std, inputs["cache"].path)
        branches[name] = (meta, getattr(net, attr).state_dict())
    return branches


def load_branch_weights(net, branches, variant: str, inputs) -> None:
    """Fill `net`'s branch parts with the branches' weights; one line naming the input
    whose weights do not fit."""
    for name, _, attr in BRANCHES:
        target = getattr(net, attr)
        source = branches[name][1]
        if variant == "tri-mot":
            # Tri-MoT's branches are the backbones alone: take those tensors, not the experts'.
            source = {k: v for k, v in source.items() if k in target.state_dict()}
        try:
            target.load_state_dict(source, strict=True)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()
            detail = first[1].strip() if len(first) > 1 else first[0]
            raise UserError(
                f"input {name} ({inputs[name].path}): its {attr} weights do not fit the {variant} model: {detail}"
            ) from None
