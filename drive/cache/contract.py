"""The cached sample's storage and its checks: keys per row, value bounds, the torchrl spec.

What one sample holds (keys, shapes, dtypes, sizes per model config) is the sample
contract, `base.sample.SampleContract`; a cache is built for the contract of a model
config (`ModelConfig.data`, which stages/cache_latents.py hands to the builder) and
records it in its index.  The torchrl `Composite` spec built here from a contract adds
value bounds and is checked whenever a cache is opened, so a cache written for another
contract (or damaged) fails with the offending key named instead of a shape error deep
inside a training step.

Six keys are stored per row (`ROW_KEYS`).  The seventh, `text_features` (the umT5
features of the instruction, Wan's cross-attention input), is stored once per distinct
text in a table; a row's value is the table entry its text index names (`TextRows`).
"""

from __future__ import annotations

import math

import torch

from base.errors import UserError
from base.sample import FUTURE_STEPS, HISTORY_STEPS, SAMPLE_KEYS, SampleContract

# Value bounds: generous physical limits.  They exist to catch garbage (NaN/inf,
# unit mix-ups such as degrees or centimetres), not to clip real driving.
POSE_XY_MAX = 250.0  # m within 4 s at up to ~60 m/s
SPEED_MAX = 80.0  # m/s
ACCEL_MAX = 50.0  # m/s^2
LATENT_ABS_MAX = 1.0e4  # normalised latents; finite and sane
TEXT_ABS_MAX = 1.0e4  # umT5 features; finite and sane

TEXT_KEY = "text_features"  # stored once per distinct text; the other keys once per row
ROW_KEYS = tuple(k for k in SAMPLE_KEYS if k != TEXT_KEY)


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


def _pose_bounds(steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    high = torch.tensor([POSE_XY_MAX, POSE_XY_MAX, math.pi + 1e-3]).expand(steps, 3).clone()
    return -high, high


def sample_spec(layout: SampleContract):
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


def check_layout(arrays: dict[str, torch.Tensor], layout: SampleContract, where: str) -> None:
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
    arrays: dict[str, torch.Tensor], layout: SampleContract, where: str, rows: torch.Tensor | None = None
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
