"""The sample contract: what one training sample holds, written once for both sides.

One sample is one NAVSIM-style scene.  The latent cache writes it and the model reads it,
so its definition sits below both (model/ and drive/ import it, neither defines it):

- `SAMPLES` below is the one table of sizes, one contract per model config name;
- `model/configs.py` gives each model config its entry as `ModelConfig.data` (and derives
  the DiT's text width from it), and `ModelConfig.check_sample` checks the sizes against
  the networks' patch rules;
- `stages/cache_latents.py` builds the cache with the entry of the model config it names
  (`writes_samples`), and `drive/cache/` writes and checks rows against it
  (`drive.cache.contract.sample_spec` adds the value bounds);
- `model.batch.batch_spec(cfg)` is `cfg.data`: the very object a cache for that config
  was built with, and what `validate_batch` checks a batch against.

The table sits here rather than in model/configs.py so that the cache stage need not
import model/: a stage's code version is every project file its program imports, and a
cache whose code version held the networks' would be recomputed (hours on the paper
path) after any change to them.

| key            | dtype   | shape per sample        | meaning |
|----------------|---------|-------------------------|---------|
| video_latents  | float32 | [48, 1 + F/4, H/16, W/16] | normalised Wan2.2-VAE latents of the front clip, frame 0 = current (clean) |
| images         | uint8   | [V, 3, Hv, Wv]          | current camera views for the VLM, in VIEW_ORDER |
| instruction    | uint8   | [64]                    | UTF-8 navigation instruction, zero padded |
| ego_history    | float32 | [4, 3]                  | past poses (x, y, heading) at -2.0 .. -0.5 s, current rear-axle frame |
| ego_status     | float32 | [8]                     | vx, vy, ax, ay, command one-hot (left, straight, right, unknown) |
| target         | float32 | [8, 3]                  | future poses at 0.5 .. 4.0 s (training only) |
| text_features  | float32 | [Lt, text_dim]          | umT5 features of the instruction (the DiT's cross-attention input), zero past its tokens |

The sizes that vary by config are the fields of `SampleContract`; the rest are NAVSIM's
and fixed (the constants below).  No torch at import: `shapes()` imports it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from base.errors import UserError

VIEW_ORDER = ("front", "left", "right")
LATENT_CHANNELS = 48  # Wan2.2 VAE z_dim
SPATIAL_FACTOR = 16  # Wan2.2 VAE: pixels per latent cell (the DiT's 2 x 2 patch makes a token 32 px)
TEMPORAL_FACTOR = 4  # Wan2.2 VAE: frames per latent frame after the first
INSTRUCTION_BYTES = 64
HISTORY_STEPS = 4  # past poses at -2.0 ... -0.5 s
FUTURE_STEPS = 8  # future poses (waypoints) at 0.5 ... 4.0 s
STEP_S = 0.5  # the 2 Hz grid of poses and future frames
EGO_STATUS_DIM = 8  # vx, vy, ax, ay, command one-hot (4)
POSE_DIM = 3  # x, y, heading

SAMPLE_KEYS = ("video_latents", "images", "instruction", "ego_history", "ego_status", "target", "text_features")


@dataclass(frozen=True)
class SampleContract:
    """The sizes of one sample for a model config (`name`)."""

    name: str
    frame_hw: tuple[int, int]  # camera frames fed to the Wan VAE (H, W)
    image_hw: tuple[int, int]  # VLM image size per view (Hv, Wv)
    views: tuple[str, ...]  # camera views in `images`, in VIEW_ORDER
    future_frames: int = 8  # F future front frames at 2 Hz after the current one
    text_dim: int = 4096  # umT5 feature width = the DiT's text_dim
    text_len: int = 512  # umT5 tokens per text (Wan pads to 512)

    def __post_init__(self) -> None:
        h, w = self.frame_hw
        if h % SPATIAL_FACTOR or w % SPATIAL_FACTOR or h < 1 or w < 1:
            raise UserError(f"sample contract {self.name!r}: frame size {h}x{w} is not a multiple of {SPATIAL_FACTOR}")
        hv, wv = self.image_hw
        if hv < 1 or wv < 1:
            raise UserError(f"sample contract {self.name!r}: image size {hv}x{wv} must be positive")
        if self.future_frames < 0 or self.future_frames % TEMPORAL_FACTOR:
            raise UserError(
                f"sample contract {self.name!r}: future_frames={self.future_frames} is not a multiple of {TEMPORAL_FACTOR}"
            )
        unknown = [v for v in self.views if v not in VIEW_ORDER]
        if unknown or not self.views or list(self.views) != [v for v in VIEW_ORDER if v in self.views]:
            raise UserError(
                f"sample contract {self.name!r}: views {list(self.views)} not a subset of {list(VIEW_ORDER)} in that order"
            )
        if self.text_dim < 1 or self.text_len < 1:
            raise UserError(
                f"sample contract {self.name!r}: text_dim {self.text_dim} and text_len {self.text_len} must be >= 1"
            )

    # -- NAVSIM's fixed parts, under the names the model code reads
    @property
    def num_views(self) -> int:
        return len(self.views)

    @property
    def instruction_len(self) -> int:
        return INSTRUCTION_BYTES

    @property
    def history(self) -> int:
        return HISTORY_STEPS

    @property
    def waypoints(self) -> int:
        return FUTURE_STEPS

    @property
    def waypoint_interval_s(self) -> float:
        return STEP_S

    @property
    def status_dim(self) -> int:
        return EGO_STATUS_DIM

    @property
    def pose_dim(self) -> int:
        return POSE_DIM

    @property
    def latent_channels(self) -> int:
        return LATENT_CHANNELS

    @property
    def ego_dim(self) -> int:
        return self.history * self.pose_dim + self.status_dim

    @property
    def latent_frames(self) -> int:
        return 1 + self.future_frames // TEMPORAL_FACTOR

    @property
    def clip_frames(self) -> int:
        return 1 + self.future_frames

    @property
    def latent_shape(self) -> tuple[int, int, int, int]:
        h, w = self.frame_hw
        return (LATENT_CHANNELS, self.latent_frames, h // SPATIAL_FACTOR, w // SPATIAL_FACTOR)

    def shapes(self) -> dict:
        """key -> (per-sample shape, torch dtype), in SAMPLE_KEYS order."""
        import torch

        hv, wv = self.image_hw
        return {
            "video_latents": (self.latent_shape, torch.float32),
            "images": ((self.num_views, 3, hv, wv), torch.uint8),
            "instruction": ((INSTRUCTION_BYTES,), torch.uint8),
            "ego_history": ((HISTORY_STEPS, POSE_DIM), torch.float32),
            "ego_status": ((EGO_STATUS_DIM,), torch.float32),
            "target": ((FUTURE_STEPS, POSE_DIM), torch.float32),
            "text_features": ((self.text_len, self.text_dim), torch.float32),
        }

    def resized(
        self,
        frame_hw: tuple[int, int] | None = None,
        image_hw: tuple[int, int] | None = None,
        views: int | None = None,
        text_len: int | None = None,
    ) -> SampleContract:
        """This contract with the sizes given replaced (None: keep); itself when none is."""
        if views is not None and not 1 <= views <= len(VIEW_ORDER):
            raise UserError(f"sample contract {self.name!r}: views={views} must be 1..{len(VIEW_ORDER)}")
        changes = {}
        if frame_hw is not None:
            changes["frame_hw"] = tuple(int(x) for x in frame_hw)
        if image_hw is not None:
            changes["image_hw"] = tuple(int(x) for x in image_hw)
        if views is not None:
            changes["views"] = VIEW_ORDER[:views]
        if text_len is not None:
            changes["text_len"] = int(text_len)
        changes = {k: v for k, v in changes.items() if getattr(self, k) != v}
        return replace(self, **changes) if changes else self

    def differences(self, other: SampleContract) -> list[str]:
        """'field: mine vs theirs' for every field that differs (empty when equal)."""
        return [
            f"{key}: {getattr(self, key)!r} vs {getattr(other, key)!r}"
            for key in self.__dataclass_fields__
            if getattr(self, key) != getattr(other, key)
        ]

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
    def from_json(cls, data: dict) -> SampleContract:
        return cls(
            name=str(data["name"]),
            frame_hw=tuple(int(x) for x in data["frame_hw"]),
            image_hw=tuple(int(x) for x in data["image_hw"]),
            views=tuple(str(v) for v in data["views"]),
            future_frames=int(data["future_frames"]),
            text_dim=int(data["text_dim"]),
            text_len=int(data["text_len"]),
        )


SAMPLES: dict[str, SampleContract] = {
    # text_dim: the DiT's text width (model/configs.py takes it from here for tiny and
    # small; the paper's is umT5-XXL's 4096, Wan2.2's text_dim); text_len: umT5 tokens.
    "tiny": SampleContract("tiny", frame_hw=(64, 128), image_hw=(64, 128), views=("front",), text_dim=32, text_len=64),
    "small": SampleContract(
        "small", frame_hw=(128, 256), image_hw=(128, 256), views=VIEW_ORDER, text_dim=64, text_len=64
    ),
    "paper": SampleContract(
        "paper",
        # Wan2.2-TI2V-5B's 720p frame (its pipeline's 704 x 1280): 44 x 80 latent cells,
        # 22 x 40 DiT tokens (VAE stride 16, patch 2: both sides multiples of 32).
        frame_hw=(704, 1280),
        # The VLM views.  Neither the paper's numbers we hold (/work/shared/DESIGN.md) nor
        # the reference notes state a VLM input size, so it follows Qwen3-VL's rules: each
        # side a multiple of 32 (16-px patches, 2 x 2 merge) and the camera's aspect kept,
        # as Qwen3-VL's processor keeps it (`smart_resize`; our decode resizes without a
        # crop).  NAVSIM's 1920 x 1080 cameras at 14 merged tokens high give 14 x 25 = 350
        # tokens a view: 448 x 800, what smart_resize(1080, 1920, factor=32,
        # max_pixels=360_000) returns (aspect 1.786 vs 1.778).  384 x 768 (2:1) would
        # squash every view by 11 %.
        image_hw=(448, 800),
        views=VIEW_ORDER,
        text_dim=4096,
        text_len=512,  # Wan pads its prompts to 512 tokens
    ),
}
# The model configs' names (model/configs.py makes one config of each).
CONFIG_NAMES: tuple[str, ...] = tuple(SAMPLES)


def sample_contract(config: str) -> SampleContract:
    """The contract of a model config by name (the table's own object)."""
    if config not in SAMPLES:
        raise UserError(f"sample contract: unknown model config {config!r}; known: {sorted(SAMPLES)}")
    return SAMPLES[config]
