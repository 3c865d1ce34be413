"""The BrainWAM networks: Dual-MoT over the Wan2.2 DiT and Qwen3-VL, CAB, CIF, samplers.

The names below are imported on first use (PEP 562), not with the package: the networks
pull in diffusers and transformers (seconds of start-up per process), which a process
that needs only `model.ego_mlp`, `model.configs` or `model.standardise` must not pay for.
"""

from __future__ import annotations

import importlib

# public name -> the submodule that defines it
_EXPORTS = {
    "batch_spec": "batch",
    "random_batch": "batch",
    "validate_batch": "batch",
    "build": "build",
    "CONFIGS": "configs",
    "VARIANTS": "configs",
    "ModelConfig": "configs",
    "get_config": "configs",
    "with_variant": "configs",
    "freeze_branches": "freeze",
    "trainable_parameters": "freeze",
    "param_counts": "params",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'model' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups skip this hook
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
