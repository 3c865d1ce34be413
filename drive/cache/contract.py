"""The cached training sample: its keys, shapes, dtypes and value bounds.

One sample is one NAVSIM-style scene.  The model reads exactly these keys; the torchrl
`Composite` spec built here is checked whenever a cache is opened, so a cache written
for another layout (or damaged) fails with the offending key named instead of a shape
error deep inside a training step.

Six keys are stored per row (`ROW_KEYS`).  The seventh, `text_features` (the umT5
features of the instruction, Wan's cross-attention input), is stored once per distinct
text in a table; a row's value is the table entry its text index names (`TextRows`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from base.errors import UserError

LATENT_CHANNELS = 48
SPATIAL_FACTOR = 16
TEMPORAL_FACTOR = 4
INSTRUCTION_BYTES = 64
HISTORY_STEPS = 4
FUTURE_STEPS = 8
EGO_STATUS_DIM = 8
VIEW_ORDER = ("front", "left", "right")

# Value bounds: generous physical limits.  They exist to catch garbage (NaN/inf,
# unit mix-ups such as degrees or centimetres), not to clip real driving.
POSE_XY_MAX = 250.0  # m within 4 s at up to ~60 m/s
SPEED_MAX = 80.0  # m/s
ACCEL_MAX = 50.0  # m/s^2
LATENT_ABS_MAX = 1.0e4  # normalised latents; finite and sane
TEXT_ABS_MAX = 1.0e4  # umT5 features; finite and sane

ROW_KEYS = ("video_latents", "images", "instruction", "ego_history", "ego_status", "target")
TEXT_KEY = "text_features"
SAMPLE_KEYS = ROW_KEYS + (TEXT_KEY,)


class TextRows:
    """The per-row view of the deduplicated text table: row i is `table[index[i]]`.

    Indexing with rows gives fresh tensors, like indexing a memory-mapped row array.
    """

    def __init__(self, table: torch.Tensor, index: torch.Tensor) -> None:
        self.table = table  # [K, text_len, text_dim] float32
        self.index = index  # [N] int64 into the table

    @property
    def shape(self) -> torch.Size:
        return torch.Size([self.index.shape[0], *self.table.shape[1:]])

    @property
    def dtype(self) -> torch.dtype:
        return self.table.dtype

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def __getitem__(self, rows) -> torch.Tensor:
        return self.table[torch.as_tensor(self.index[rows])]

    def element_size(self) -> int:
        return self.table.element_size()


@dataclass(frozen=True)
class CacheLayout:
    """Sizes of one cached sample for a model config."""

    name: str
    frame_hw: tuple[int, int]  # VAE input frames (H, W)
    image_hw: tuple[int, int]  # VLM images (Hv, Wv)
    views: tuple[str, ...]  # camera views stored in `images`, in VIEW_ORDER
    future_frames: int = 8  # F future front frames at 2 Hz after the current one
    text_dim: int = 4096  # umT5 feature width = the DiT's text_dim
    text_len: int = 512  # umT5 tokens per text (Wan pads to 512)

    def __post_init__(self) -> None:
        h, w = self.frame_hw
        if h % SPATIAL_FACTOR or w % SPATIAL_FACTOR:
            raise UserError(f"cache layout {self.name!r}: frame size {h}x{w} is not a multiple of {SPATIAL_FACTOR}")
        if self.future_frames % TEMPORAL_FACTOR:
            raise UserError(
                f"cache layout {self.name!r}: future_frames={self.future_frames} is not a multiple of {TEMPORAL_FACTOR}"
            )
        unknown = [v for v in self.views if v not in VIEW_ORDER]
        if unknown or not self.views:
            raise UserError(f"cache layout {self.name!r}: views {list(self.views)} not a subset of {list(VIEW_ORDER)}")
        if self.text_dim < 1 or self.text_len < 1:
            raise UserError(
                f"cache layout {self.name!r}: text_dim {self.text_dim} and text_len {self.text_len} must be >= 1"
            )

    @property
    def latent_frames(self) -> int:
        return 1 + self.future_frames // TEMPORAL_FACTOR

    @property
    def clip_frames(self) -> int:
        return 1 + self.future_frames

    def shapes(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        h, w = self.frame_hw
        hv, wv = self.image_hw
        return {
            "video_latents": (
                (LATENT_CHANNELS, self.latent_frames, h // SPATIAL_FACTOR, w // SPATIAL_FACTOR),
                torch.float32,
            ),
            "images": ((len(self.views), 3, hv, wv), torch.uint8),
            "instruction": ((INSTRUCTION_BYTES,), torch.uint8),
            "ego_history": ((HISTORY_STEPS, 3), torch.float32),
            "ego_status": ((EGO_STATUS_DIM,), torch.float32),
            "target": ((FUTURE_STEPS, 3), torch.float32),
            TEXT_KEY: ((self.text_len, self.text_dim), torch.float32),
        }

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "frame_hw": list(self.frame_hw),
            "image_hw": list(self.image_hw),
            "views": list(self.views),
            "future_frames": self.future_frames,
            "text_dim": self.text_dim,
            "text_len": self.text_len,
        }

    @classmethod
    def from_json(cls, data: dict) -> CacheLayout:
        return cls(
            name=str(data["name"]),
            frame_hw=tuple(int(x) for x in data["frame_hw"]),
            image_hw=tuple(int(x) for x in data["image_hw"]),
            views=tuple(str(v) for v in data["views"]),
            future_frames=int(data["future_frames"]),
            text_dim=int(data["text_dim"]),
            text_len=int(data["text_len"]),
        )


LAYOUTS: dict[str, CacheLayout] = {
    # text_dim / text_len: the model config's video.text_dim and data.text_len.
    "tiny": CacheLayout("tiny", (64, 128), (64, 128), ("front",), text_dim=32, text_len=64),
    "small": CacheLayout("small", (128, 256), (128, 256), VIEW_ORDER, text_dim=64, text_len=64),
    # Wan2.2 TI2V's 704x1280 video; VLM views at 448x800 (multiples of Qwen3-VL's
    # 32-pixel merged patch).  Override with the stage params when the model says otherwise.
    "paper": CacheLayout("paper", (704, 1280), (448, 800), VIEW_ORDER),
}


def layout_for(
    config: str,
    frame_hw: tuple[int, int] | None = None,
    image_hw: tuple[int, int] | None = None,
    views: int | None = None,
    text_len: int | None = None,
) -> CacheLayout:
    """The layout of a model config, with optional size overrides."""
    base = LAYOUTS.get(config)
    if base is None:
        raise UserError(f"cache layout: unknown model config {config!r}; known: {sorted(LAYOUTS)}")
    if views is not None and not 1 <= views <= len(VIEW_ORDER):
        raise UserError(f"cache layout {config!r}: views={views} must be 1..{len(VIEW_ORDER)}")
    return CacheLayout(
        name=config,
        frame_hw=tuple(frame_hw) if frame_hw else base.frame_hw,
        image_hw=tuple(image_hw) if image_hw else base.image_hw,
        views=VIEW_ORDER[:views] if views else base.views,
        future_frames=base.future_frames,
        text_dim=base.text_dim,
        text_len=text_len or base.text_len,
    )


def _pose_bounds(steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    high = torch.tensor([POSE_XY_MAX, POSE_XY_MAX, math.pi + 1e-3]).expand(steps, 3).clone()
    return -high, high


def sample_spec(layout: CacheLayout):
    """The torchrl spec of one sample (add a leading batch with `.expand(N, ...)`)."""
    from torchrl.data import Bounded, Composite

    shapes = layout.shapes()
    status_high = torch.tensor([SPEED_MAX, SPEED_MAX, ACCEL_MAX, ACCEL_MAX, 1, 1, 1, 1], dtype=torch.float32)
    status_low = torch.tensor([-SPEED_MAX, -SPEED_MAX, -ACCEL_MAX, -ACCEL_MAX, 0, 0, 0, 0], dtype=torch.float32)
    hist_lo, hist_hi = _pose_bounds(HISTORY_STEPS)
    tgt_lo, tgt_hi = _pose_bounds(FUTURE_STEPS)
    return Composite(
        video_latents=Bounded(-LATENT_ABS_MAX, LATENT_ABS_MAX, shape=shapes["video_latents"][0], dtype=torch.float32),
        images=Bounded(0, 255, shape=shapes["images"][0], dtype=torch.uint8),
        instruction=Bounded(0, 255, shape=shapes["instruction"][0], dtype=torch.uint8),
        ego_history=Bounded(hist_lo, hist_hi, shape=shapes["ego_history"][0], dtype=torch.float32),
        ego_status=Bounded(status_low, status_high, shape=shapes["ego_status"][0], dtype=torch.float32),
        target=Bounded(tgt_lo, tgt_hi, shape=shapes["target"][0], dtype=torch.float32),
        text_features=Bounded(-TEXT_ABS_MAX, TEXT_ABS_MAX, shape=shapes[TEXT_KEY][0], dtype=torch.float32),
    )


def check_layout(arrays: dict[str, torch.Tensor], layout: CacheLayout, where: str) -> None:
    """Every key present with the layout's per-sample shape and dtype (leading dim free)."""
    spec = sample_spec(layout)
    for key in SAMPLE_KEYS:
        if key not in arrays:
            raise UserError(f"{where}: key {key!r} missing (have {sorted(arrays)})")
        value, want = arrays[key], spec[key]
        if value.dtype != want.dtype:
            raise UserError(f"{where}: key {key!r} has dtype {value.dtype}, expected {want.dtype}")
        if tuple(value.shape[1:]) != tuple(want.shape):
            raise UserError(
                f"{where}: key {key!r} has per-sample shape {list(value.shape[1:])}, expected {list(want.shape)}"
            )
    extra = sorted(set(arrays) - set(SAMPLE_KEYS))
    if extra:
        raise UserError(f"{where}: unknown key {extra[0]!r} (contract keys: {list(SAMPLE_KEYS)})")


def check_values(
    arrays: dict[str, torch.Tensor], layout: CacheLayout, where: str, rows: torch.Tensor | None = None
) -> None:
    """Values inside the spec's bounds (on `rows`, or all rows), plus one-hot commands."""
    spec = sample_spec(layout)
    for key in SAMPLE_KEYS:
        source = arrays[key]
        if isinstance(source, TextRows):
            _check_text_table(source, spec[key], where, rows)
            continue
        value = source if rows is None else source[rows]
        if value.shape[0] == 0:
            continue
        item = spec[key].expand(value.shape[0], *spec[key].shape)
        if not bool(item.is_in(value)):
            bad = _first_bad_row(spec[key], value)
            row = int(rows[bad]) if rows is not None else bad
            raise UserError(f"{where}: key {key!r} row {row} is outside the contract's bounds (or not finite)")
    status = arrays["ego_status"] if rows is None else arrays["ego_status"][rows]
    if status.shape[0]:
        command = status[:, 4:]
        ok = ((command == 0) | (command == 1)).all(dim=1) & (command.sum(dim=1) == 1)
        if not bool(ok.all()):
            bad = int(torch.nonzero(~ok)[0])
            row = int(rows[bad]) if rows is not None else bad
            raise UserError(f"{where}: key 'ego_status' row {row}: driving command is not one-hot")


def _check_text_table(source: TextRows, spec, where: str, rows: torch.Tensor | None) -> None:
    """The table entries the rows use (all of them for None), each checked once."""
    entries = torch.arange(source.table.shape[0]) if rows is None else torch.unique(source.index[rows])
    for k in entries.tolist():
        if not bool(spec.is_in(source.table[k])):
            raise UserError(
                f"{where}: key {TEXT_KEY!r} text entry {k} is outside the contract's bounds (or not finite)"
            )


def _first_bad_row(spec, value: torch.Tensor) -> int:
    for i in range(value.shape[0]):
        if not bool(spec.is_in(value[i])):
            return i
    return 0


def decode_instruction(row: torch.Tensor) -> str:
    """The instruction text of one `instruction` row (zero padding removed)."""
    return bytes(row.tolist()).rstrip(b"\0").decode("utf-8", errors="replace")
