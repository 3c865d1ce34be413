"""The BrainWAM networks: Dual-MoT over the Wan2.2 DiT and Qwen3-VL, CAB, CIF, samplers."""

from .batch import batch_spec, random_batch, validate_batch
from .build import build
from .configs import CONFIGS, VARIANTS, ModelConfig, get_config, with_variant
from .freeze import freeze_branches, trainable_parameters
from .params import param_counts

__all__ = [
    "build",
    "get_config",
    "with_variant",
    "ModelConfig",
    "CONFIGS",
    "VARIANTS",
    "batch_spec",
    "random_batch",
    "validate_batch",
    "freeze_branches",
    "trainable_parameters",
    "param_counts",
]
