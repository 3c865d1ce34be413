"""A BrainWAM network and one training stage's loss as one module call: the objective.

`make_objective(net, stage)` wraps the network so that `forward(batch, generator)`
computes the stage loss (`net.loss(stage, ...)`): DDP and FSDP2 see a real module call.
`freeze_unreached` freezes what that loss never reaches (DDP cannot wrap parameters
that never receive a gradient).
"""

from __future__ import annotations


def make_objective(net, stage: str):
    """`forward(batch, generator)` = the stage's loss terms; an nn.Module for DDP / FSDP2."""
    import torch.nn as nn

    class _Body(nn.Module):
        """The model and its stage loss as a forward (the root unit under FSDP2)."""

        def __init__(self) -> None:
            super().__init__()
            self.net = net

        def forward(self, batch: dict, generator) -> dict:
            return self.net.loss(stage, batch, generator)

    class _Objective(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body = _Body()
            # What build_model found, for model.json: branches frozen by the stage,
            # parameters the loss never reaches.
            self.frozen_modules: list[str] = []
            self.unreached: list[str] = []

        @property
        def net(self):
            return self.body.net

        def forward(self, batch: dict, generator) -> dict:
            return self.body(batch, generator)

    return _Objective()


def freeze_unreached(objective, cfg, stage: str, device) -> list[str]:
    """Freeze the parameters one stage-loss backward pass leaves without a gradient.

    Which parameters the loss reaches is fixed by the architecture (the prefix mask leaves
    the VLM's last layer's outputs unread, stage 1 never runs the VLA branch, ...), so one
    probe on a random batch decides it.  They would not move anyway (AdamW skips
    parameters without a gradient); frozen, DDP accepts the module.  Returns their names.
    """
    import torch

    from model import random_batch

    gen = torch.Generator().manual_seed(0)
    batch = random_batch(cfg, batch_size=1, generator=gen)
    batch = {k: v.to(device) for k, v in batch.items()}
    terms = objective(batch, gen)
    terms["loss"].backward()
    frozen = []
    for name, param in objective.named_parameters():
        if param.requires_grad and param.grad is None:
            param.requires_grad_(False)
            frozen.append(name)
        param.grad = None
    return frozen
