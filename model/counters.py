"""Counts of executed layers, so tests and benchmarks can prove what a sampler ran, and
of floating-point operations, so a benchmark can say how close a run comes to the
hardware's peak."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import Any


class LayerCounter(Counter):
    """Keys: video_layer, vlm_layer, vlm_vision, wam_expert_layer, vla_expert_layer, trimot_expert_layer."""

    def reset(self) -> None:
        self.clear()


def attention_flops(query_shape, key_shape, value_shape) -> int:
    """Multiply-adds x 2 of softmax(q k^T) v: 2 B H S T D for the scores, 2 B H S T Dv for
    the weighted sum (the softmax and the mask are not counted, as for a matmul)."""
    b, h, s, d = query_shape
    t, dv = key_shape[-2], value_shape[-1]
    return 2 * b * h * s * t * d + 2 * b * h * s * t * dv


def attention_backward_flops(query_shape, key_shape, value_shape) -> int:
    """Multiply-adds x 2 of the attention's backward, as a flash kernel runs it: the scores
    recomputed (2 B H S T D), then dP = dO v^T and dV = P^T dO (2 B H S T Dv each), then
    dQ = dS k and dK = dS^T q (2 B H S T D each)."""
    b, h, s, d = query_shape
    t, dv = key_shape[-2], value_shape[-1]
    return 2 * b * h * s * t * (3 * d + 2 * dv)


def _cpu_flash_attention_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    return attention_flops(query_shape, key_shape, value_shape)


def _cpu_flash_attention_backward_flops(
    grad_out_shape, query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs
) -> int:
    return attention_backward_flops(query_shape, key_shape, value_shape)


def _attention_mapping() -> dict:
    """FLOP formulas `FlopCounterMode` lacks: torch 2.13 has none for the CPU flash-attention
    kernels that `scaled_dot_product_attention` dispatches to on the CPU, forward and
    backward, and drops their FLOPs silently (15-19 % of a tiny or small plan's FLOPs)."""
    import torch

    out = {}
    for name, formula in (
        ("_scaled_dot_product_flash_attention_for_cpu", _cpu_flash_attention_flops),
        ("_scaled_dot_product_flash_attention_for_cpu_backward", _cpu_flash_attention_backward_flops),
    ):
        op = getattr(torch.ops.aten, name, None)
        if op is not None:
            out[op] = formula
    return out


def count_flops(fn: Callable[[], Any]) -> tuple[Any, int, dict[str, int]]:
    """Run `fn` once under `torch.utils.flop_counter.FlopCounterMode` with the attention
    formula added; returns (its result, total FLOPs, FLOPs per operator)."""
    from torch.utils.flop_counter import FlopCounterMode

    mode = FlopCounterMode(display=False, custom_mapping=_attention_mapping())
    with mode:
        out = fn()
    per_op = {str(op): int(n) for op, n in mode.get_flop_counts().get("Global", {}).items()}
    return out, int(mode.get_total_flops()), per_op
