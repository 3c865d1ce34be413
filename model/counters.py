"""Counts of executed layers, so tests and benchmarks can prove what a sampler ran."""

from __future__ import annotations

from collections import Counter


class LayerCounter(Counter):
    """Keys: video_layer, vlm_layer, vlm_vision, wam_expert_layer, vla_expert_layer, trimot_expert_layer."""

    def reset(self) -> None:
        self.clear()
