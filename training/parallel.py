"""How a model spreads over the ranks: DDP replicas, FSDP2 ZeRO-2, activation checkpointing.

`replicate` is a task's default `parallelize`; a program that shards or recomputes
composes the others in its own hook.
"""

from __future__ import annotations

from training.device import Placement


def replicate(model, where: Placement):
    """The default `parallelize`: DDP across ranks, the model itself on one rank."""
    if where.world_size == 1:
        return model
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(model, device_ids=[where.device.index] if where.device.type == "cuda" else None)


def apply_activation_checkpointing(module) -> int:
    """Recompute every per-layer FFN (`…layers.N.mlp`, `…blocks.N.ffn`, expert FFNs) in
    backward instead of storing its wide hidden activations.  Returns how many.

    torch's composable `checkpoint` (non-reentrant, RNG state preserved) hooks the FFN
    module itself, so parameter names and state-dict keys stay as they are.
    """
    from torch.distributed._composable import checkpoint

    count = 0
    for name, sub in module.named_modules():
        parts = name.split(".")
        if len(parts) >= 2 and parts[-1] in ("ffn", "mlp") and parts[-2].isdigit():
            checkpoint(sub)
            count += 1
    return count


def shard_zero2(root) -> int:
    """FSDP2 over every leaf module of `root` with parameters, then `root` (the rest).

    The model calls the submodules of a backbone block one by one (norm, q/k/v, FFN)
    rather than the block's forward, so the unit of sharding is the leaf module, whose
    forward is what runs; raw parameters (e.g. AdaLN tables) belong to the root unit,
    gathered at the root's forward.  `reshard_after_forward=False` keeps gathered
    parameters until backward: gradients and optimizer state stay sharded (ZeRO-2).
    """
    from torch.distributed.fsdp import fully_shard

    count = 0
    for name, sub in list(root.named_modules()):
        if name and not list(sub.children()) and any(True for _ in sub.parameters(recurse=False)):
            fully_shard(sub, reshard_after_forward=False)
            count += 1
    fully_shard(root, reshard_after_forward=False)
    return count
