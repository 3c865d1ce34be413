"""The exported model of a BrainWAM training stage: one gather of the trained weights
(collective under FSDP2), written by rank 0 through `model.persist` so eval loads them."""

from __future__ import annotations

from typing import Any

from pipeline.program import StageContext


def count_parameters(module, trainable: bool) -> int:
    return sum(param.numel() for param in module.parameters() if param.requires_grad == trainable)


def full_state(objective, sharding: str) -> dict[str, Any]:
    """The model's full state dict on CPU, `body.net.` prefix stripped (collective under zero2)."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    if sharding == "zero2":
        state = get_model_state_dict(objective, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    else:
        state = objective.state_dict()
    prefix = "body.net."
    return {k[len(prefix) :]: v.detach().to("cpu") for k, v in state.items() if k.startswith(prefix)}


def write_model(ctx: StageContext, plan, full: dict, objective, sharding: str, chosen) -> None:
    """Rank 0: `plan`'s (a tasks.brainwam.StagePlan) model.json + model.safetensors through
    model.persist (the one write)."""
    from model.persist import save_model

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
