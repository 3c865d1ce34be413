"""A stage-3 branch, checked against the coordination model that takes its weights.

Stage 3 loads the WAM branch's `video.*` and the VLA branch's `vlm.*` weights into one
network; they only mean what they meant in training if the branch was trained under the
same shaping fields, the same ego token and the same standardisation of ego inputs and
actions.  Each check raises one line naming `where` (the input) and what differs.
"""

from __future__ import annotations

# The ModelConfig fields (dotted paths) a branch's weights were trained under and stage 3
# runs them under: each must agree. Loss weights, timestep samplers and stage-3-only
# switches (CAB, fusion) are not among them: they shape no branch computation.
BRANCH_FIELDS = {
    "common": (
        "expert",
        "mask",
        "ego_norm",
        "action_norm",
        "action_origin",
        "action_reach",
        "action_low",
        "action_high",
    ),
    "wam": ("video", "flow.video_shift"),
    "vla": ("vlm",),
}


def check_branch_fields(net, name: str, where: str, cfg) -> None:
    """The branch was trained with the model fields stage 3 builds (`model.FIELD` params
    included): one line naming the first field that differs."""
    import operator

    from base.errors import UserError

    for key in BRANCH_FIELDS["common"] + BRANCH_FIELDS[name]:
        get = operator.attrgetter(key)
        held, want = get(net.cfg), get(cfg)
        if held != want:
            shown = "differs" if hasattr(held, "__dataclass_fields__") else f"is {held!r}, this stage builds {want!r}"
            raise UserError(f"{where}: its model field {key} {shown}")


def check_ego_token(net, name: str, where: str, want: str) -> None:
    """The WAM checkpoint's expert must carry the ego token the stage-3 model expects."""
    from base.errors import UserError

    if name == "wam" and net.cfg.ego_token != want:
        raise UserError(
            f"{where}: its WAM expert was trained with ego_token {net.cfg.ego_token!r}, this stage builds {want!r}"
        )


def check_ego_stats(net, name: str, where: str, stats, cache_path) -> None:
    """A branch whose expert reads the ego token must have been trained with the ego
    standardisation stage 3 uses: the statistics of the cache's train split, bit for bit."""
    import torch

    from base.errors import UserError

    reads_ego = name == "vla" or net.cfg.ego_token == "both"
    if not reads_ego:
        return
    held = net.ego_stats()
    if held is None:
        raise UserError(
            f"{where}: its expert reads raw ego inputs (ego_norm 'none', from before ego standardisation); "
            "stage 3 standardises them: retrain the branch"
        )
    if not all(torch.equal(a, b) for a, b in zip(held, stats)):
        diff = max(float((a - b).abs().max()) for a, b in zip(held, stats))
        raise UserError(
            f"{where}: its ego statistics differ from the train split of latent cache {cache_path} "
            f"(by up to {diff:.3g}): the branch was trained on another cache"
        )


def check_action_stats(net, name: str, where: str, std, cache_path) -> None:
    """A branch's action expert must have learnt the flow on the actions stage 3 plans in:
    the same action standardisation (the std of the cache's train split, bit for bit)."""
    import torch

    from base.errors import UserError

    held = net.action_stats()
    if (held is None) != (std is None) or (held is not None and not torch.equal(held, std)):
        said = "a config-derived scale" if held is None else "other statistics"
        raise UserError(
            f"{where}: its actions were standardised with {said} than this stage's "
            f"(action_norm {net.cfg.action_norm!r}, train split of latent cache {cache_path}): retrain the branch"
        )
