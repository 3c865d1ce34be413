"""The training/inference batch: a dict of tensors with a leading batch dimension.

Its keys, dtypes and per-sample shapes are the sample contract (`base/sample.py`, the
table there), at the sizes of the config's `data`; `target` is needed for training only.
"""

from __future__ import annotations

import math

import torch

from base.errors import UserError
from base.sample import SampleContract

from .configs import ModelConfig

INSTRUCTIONS = (
    "turn left at the next intersection",
    "go straight and keep the lane",
    "turn right after the crosswalk",
    "follow the road and stop at the red light",
    "change to the left lane and continue",
    "slow down and yield to the pedestrian",
)


def batch_spec(cfg: ModelConfig) -> SampleContract:
    """The sample contract the model reads: `cfg.data` itself, the object a latent cache
    for this config is built with (`.shapes()`: key -> (per-sample shape, dtype))."""
    return cfg.data


def validate_batch(batch: dict, cfg: ModelConfig, *, need_target: bool = True, where: str = "batch") -> int:
    """Check keys, dtypes, shapes and finiteness; returns the batch size."""
    if not isinstance(batch, dict):
        raise UserError(f"{where}: expected a dict of tensors, got {type(batch).__name__}")
    spec = batch_spec(cfg).shapes()
    unknown = sorted(set(batch) - set(spec))
    if unknown:
        raise UserError(f"{where}: unknown key {unknown[0]!r} (expected {', '.join(spec)})")
    size = None
    for key, (shape, dtype) in spec.items():
        if key not in batch:
            if key == "target" and not need_target:
                continue
            raise UserError(f"{where}: missing key {key!r}")
        x = batch[key]
        if not isinstance(x, torch.Tensor):
            raise UserError(f"{where}: key {key!r} is {type(x).__name__}, expected a tensor")
        if x.dtype != dtype:
            raise UserError(f"{where}: key {key!r} has dtype {x.dtype}, expected {dtype}")
        if tuple(x.shape[1:]) != shape:
            raise UserError(
                f"{where}: key {key!r} has shape {tuple(x.shape)}, expected [B, {', '.join(map(str, shape))}]"
            )
        if size is None:
            size = x.shape[0]
        elif x.shape[0] != size:
            raise UserError(f"{where}: key {key!r} has batch size {x.shape[0]}, others have {size}")
        if x.is_floating_point() and not torch.isfinite(x).all():
            raise UserError(f"{where}: key {key!r} holds non-finite values")
    if not size:
        raise UserError(f"{where}: empty batch")
    return size


def encode_instruction(text: str, length: int = 64) -> torch.Tensor:
    raw = text.encode("utf-8")[:length]
    out = torch.zeros(length, dtype=torch.uint8)
    out[: len(raw)] = torch.tensor(list(raw), dtype=torch.uint8)
    return out


def random_batch(
    cfg: ModelConfig, batch_size: int, generator: torch.Generator | None = None, with_target: bool = True
) -> dict[str, torch.Tensor]:
    """A valid batch with plausible driving values (straight-ish motion at 5-15 m/s).

    Text features: one random entry per instruction text, zero past the text's tokens as
    the byte-level umT5 stand-in counts them (UTF-8 bytes + `</s>`), shared by the rows
    with that text as in a cache."""
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    d = cfg.data
    b = batch_size
    speed = 5.0 + 10.0 * torch.rand(b, generator=g)
    curv = 0.02 * torch.randn(b, generator=g)
    t_fut = 0.5 * torch.arange(1, d.waypoints + 1, dtype=torch.float32)
    t_past = -0.5 * torch.arange(d.history, 0, -1, dtype=torch.float32)

    def poses(ts):
        # Constant-curvature arc: x = sin(h)/k, y = (1 - cos h)/k with h = k s, written
        # through sinc so that k -> 0 is exact.
        s = speed[:, None] * ts[None]
        h = curv[:, None] * s
        x = s * torch.sinc(h / math.pi)
        y = s * torch.sin(h / 2) * torch.sinc(h / (2 * math.pi))
        return torch.stack([x, y, h], -1)

    command = torch.randint(0, 4, (b,), generator=g)
    status = torch.zeros(b, d.status_dim)
    status[:, 0] = speed
    status[:, 2] = 0.5 * torch.randn(b, generator=g)
    status[torch.arange(b), 4 + command] = 1.0
    which = torch.randint(0, len(INSTRUCTIONS), (b,), generator=g)
    instr = torch.stack([encode_instruction(INSTRUCTIONS[int(i)], d.instruction_len) for i in which])
    batch = {
        "video_latents": torch.randn(b, *d.latent_shape, generator=g),
        "images": torch.randint(0, 256, (b, d.num_views, 3, *d.image_hw), generator=g, dtype=torch.uint8),
        "instruction": instr,
        "ego_history": poses(t_past),
        "ego_status": status,
    }
    if with_target:
        batch["target"] = poses(t_fut)
    # Drawn last, so the other keys are what they were before text features existed.
    table = torch.randn(len(INSTRUCTIONS), d.text_len, d.text_dim, generator=g)
    for k, text in enumerate(INSTRUCTIONS):
        table[k, min(len(text.encode("utf-8")) + 1, d.text_len) :] = 0.0
    batch["text_features"] = table[which]
    return batch
