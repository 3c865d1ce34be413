"""Named model configurations (`tiny`, `small`, `paper`) and the variant switches.

A config fixes both the networks' sizes and the sample the data side must produce: its
`data` is its entry of `base.sample.SAMPLES`, the very object the latent cache for this
config is built with, checked here against the networks (`ModelConfig.check_sample`).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field

from base import errors
from base.errors import UserError
from base.sample import (
    EGO_STATUS_DIM,
    FUTURE_STEPS,
    HISTORY_STEPS,
    INSTRUCTION_BYTES,
    LATENT_CHANNELS,
    POSE_DIM,
    SPATIAL_FACTOR,
    STEP_S,
    VIEW_ORDER,
    SampleContract,
    sample_contract,
)

VARIANTS = ("brainwam", "wam-only", "vla-only", "tri-mot", "cab-only", "cif-only")
FUSIONS = ("cif", "mlp", "gated", "mean")
MASKS = ("prefix", "bidirectional")
SAMPLERS = ("uniform", "logit_normal", "beta")
ACTION_NORMS = ("train", "residual", "global")
ACTION_ORIGINS = ("velocity", "turn")
EGO_TOKENS = ("vla", "both")
EGO_NORMS = ("train", "none")
CIF_TIMES = ("linear", "mlp")


@dataclass(frozen=True)
class VideoBackboneConfig:
    """diffusers `WanTransformer3DModel` arguments (Wan2.2-TI2V-5B at paper size)."""

    num_layers: int = 30
    num_heads: int = 24
    head_dim: int = 128
    ffn_dim: int = 14336
    text_dim: int = 4096
    freq_dim: int = 256
    in_channels: int = 48
    patch_size: tuple[int, int, int] = (1, 2, 2)
    rope_max_seq_len: int = 1024
    eps: float = 1e-6

    def diffusers_kwargs(self) -> dict:
        return dict(
            patch_size=tuple(self.patch_size),
            num_attention_heads=self.num_heads,
            attention_head_dim=self.head_dim,
            in_channels=self.in_channels,
            out_channels=self.in_channels,
            text_dim=self.text_dim,
            freq_dim=self.freq_dim,
            ffn_dim=self.ffn_dim,
            num_layers=self.num_layers,
            cross_attn_norm=True,
            qk_norm="rms_norm_across_heads",
            eps=self.eps,
            image_dim=None,
            added_kv_proj_dim=None,
            rope_max_seq_len=self.rope_max_seq_len,
        )


@dataclass(frozen=True)
class VLMBackboneConfig:
    """transformers Qwen3-VL arguments (Qwen3-VL-4B at paper size)."""

    hidden: int = 2560
    num_layers: int = 36
    num_heads: int = 32
    num_kv_heads: int = 8
    head_dim: int = 128
    intermediate: int = 9728
    vocab_size: int = 151936
    rope_theta: float = 5e6
    mrope_section: tuple[int, int, int] = (24, 20, 20)
    max_positions: int = 262144
    rms_eps: float = 1e-6
    vision_depth: int = 24
    vision_hidden: int = 1024
    vision_intermediate: int = 4096
    vision_heads: int = 16
    patch_size: int = 16
    temporal_patch_size: int = 2
    spatial_merge_size: int = 2
    vision_positions: int = 2304
    deepstack_indexes: tuple[int, ...] = (5, 11, 17)
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    image_std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    bos_token_id: int = 151643
    eos_token_id: int = 151645
    pad_token_id: int = 151643
    image_token_id: int = 151655
    video_token_id: int = 151656
    vision_start_token_id: int = 151652
    vision_end_token_id: int = 151653
    byte_token_offset: int = 16  # byte-level tokenizer (random-init configs): id = byte + offset

    def hf_config(self):
        from transformers import Qwen3VLConfig

        text = dict(
            hidden_size=self.hidden,
            intermediate_size=self.intermediate,
            num_hidden_layers=self.num_layers,
            num_attention_heads=self.num_heads,
            num_key_value_heads=self.num_kv_heads,
            head_dim=self.head_dim,
            vocab_size=self.vocab_size,
            max_position_embeddings=self.max_positions,
            rms_norm_eps=self.rms_eps,
            hidden_act="silu",
            attention_bias=False,
            rope_parameters={
                "rope_type": "default",
                "mrope_section": list(self.mrope_section),
                "mrope_interleaved": True,
                "rope_theta": self.rope_theta,
            },
            bos_token_id=self.bos_token_id,
            eos_token_id=self.eos_token_id,
            pad_token_id=self.pad_token_id,
            tie_word_embeddings=True,
        )
        vision = dict(
            depth=self.vision_depth,
            hidden_size=self.vision_hidden,
            intermediate_size=self.vision_intermediate,
            num_heads=self.vision_heads,
            out_hidden_size=self.hidden,
            patch_size=self.patch_size,
            spatial_merge_size=self.spatial_merge_size,
            temporal_patch_size=self.temporal_patch_size,
            num_position_embeddings=self.vision_positions,
            deepstack_visual_indexes=list(self.deepstack_indexes),
            hidden_act="gelu_pytorch_tanh",
        )
        return Qwen3VLConfig(
            text_config=text,
            vision_config=vision,
            image_token_id=self.image_token_id,
            video_token_id=self.video_token_id,
            vision_start_token_id=self.vision_start_token_id,
            vision_end_token_id=self.vision_end_token_id,
            tie_word_embeddings=True,
        )


@dataclass(frozen=True)
class ExpertConfig:
    width: int = 1024
    ffn_dim: int = 4096
    freq_dim: int = 256


@dataclass(frozen=True)
class FlowConfig:
    """Rectified flow: x_t = (1 - t) x0 + t eps, target eps - x0, noise at t = 1."""

    video_sampler: str = "logit_normal"
    action_sampler: str = "beta"
    beta_alpha: float = 1.5
    beta_beta: float = 1.0
    logit_mean: float = 0.0
    logit_std: float = 1.0
    t_min: float = 0.001
    lambda_pred: float = 1.0  # L_WAM = L_vid + lambda * L_pred
    # Wan's flow shift on the video times, t' = s t / (1 + (s - 1) t), in training and in
    # sampling (Wan2.2-TI2V-5B samples with 5.0; 1.0 is no shift). Actions are not shifted.
    video_shift: float = 5.0


@dataclass(frozen=True)
class ModelConfig:
    name: str
    video: VideoBackboneConfig
    vlm: VLMBackboneConfig
    expert: ExpertConfig
    data: SampleContract  # the sample it reads = what its latent cache holds (base/sample.py)
    flow: FlowConfig = field(default_factory=FlowConfig)
    variant: str = "brainwam"  # brainwam | wam-only | vla-only | tri-mot
    cab_layers: tuple[int, ...] = (9, 18)  # 0-based expert layer indices; CAB runs after them
    cab_heads: int = 8
    cab_head_dim: int = 128
    fusion: str = "cif"  # cif | mlp | gated | mean
    fusion_dim: int = 1024
    fusion_layers: int = 2
    fusion_heads: int = 8
    fusion_ffn: int = 4096
    # CIF's action-time embedding. "linear": a sinusoid of width fusion_dim and one Linear
    # (the layout that gives the paper's 49.3M); "mlp": the experts' freq_dim sinusoid and
    # 2-layer MLP (what CIF had before this field existed).
    cif_time: str = "linear"
    # Which action experts carry the ego-state token E. "vla": the VLA expert only (the
    # paper, Eq. 7); "both": the WAM expert too (what models before this field had).
    ego_token: str = "vla"
    # How the ego vector (history poses, speed/acceleration, command one-hot) enters the
    # ego token. "train": standardised by the model's ego_mean / ego_std buffers, which a
    # training stage sets from its cache's train split; "none": raw (models before this
    # field).
    ego_norm: str = "train"
    mask: str = "prefix"  # prefix | bidirectional
    action_steps: int = 3
    video_steps: int = 2
    # How waypoints (x, y, heading) become the flow's actions.
    # "train": the offset from the constant-velocity rollout of the current speed, divided
    #   per waypoint and coordinate by that offset's std over the training stage's train
    #   split (the `action_scale` buffer, set with `set_action_stats`, travels with the
    #   weights), so the flow's targets have unit spread like its Gaussian source.
    # "residual": the same offset divided by action_reach scaled to each waypoint's time
    #   t (x, y by (t / T)^2, as a bounded acceleration moves a car a t^2 / 2 off that
    #   rollout; heading by t / T).
    # "global": every waypoint min-max mapped from [action_low, action_high] to [-1, 1].
    action_norm: str = "train"
    # The rollout "train" and "residual" measure the offset from, from the current ego
    # status: "velocity" keeps the speed straight ahead; "turn" keeps the speed and the
    # yaw rate (lateral acceleration over speed), an arc of constant curvature.
    action_origin: str = "velocity"
    action_reach: tuple[float, float, float] = (20.0, 20.0, 1.8)  # at the last waypoint
    action_low: tuple[float, float, float] = (-1.57, -19.68, -1.67)
    action_high: tuple[float, float, float] = (65.17, 22.32, 1.86)

    def __post_init__(self) -> None:
        if self.variant not in ("brainwam", "wam-only", "vla-only", "tri-mot"):
            raise UserError(f"model config {self.name}: unknown variant {self.variant!r} (use {', '.join(VARIANTS)})")
        if self.fusion not in FUSIONS:
            raise UserError(f"model config {self.name}: unknown fusion {self.fusion!r} (use {', '.join(FUSIONS)})")
        if self.action_norm not in ACTION_NORMS:
            raise UserError(
                f"model config {self.name}: unknown action_norm {self.action_norm!r} (use {', '.join(ACTION_NORMS)})"
            )
        if self.action_origin not in ACTION_ORIGINS:
            raise UserError(
                f"model config {self.name}: unknown action_origin {self.action_origin!r} "
                f"(use {', '.join(ACTION_ORIGINS)})"
            )
        if self.ego_token not in EGO_TOKENS:
            raise UserError(
                f"model config {self.name}: unknown ego_token {self.ego_token!r} (use {', '.join(EGO_TOKENS)})"
            )
        if self.ego_norm not in EGO_NORMS:
            raise UserError(
                f"model config {self.name}: unknown ego_norm {self.ego_norm!r} (use {', '.join(EGO_NORMS)})"
            )
        if self.cif_time not in CIF_TIMES:
            raise UserError(
                f"model config {self.name}: unknown cif_time {self.cif_time!r} (use {', '.join(CIF_TIMES)})"
            )
        if not self.flow.lambda_pred >= 0:
            raise UserError(f"model config {self.name}: flow.lambda_pred must be >= 0, got {self.flow.lambda_pred}")
        if not self.flow.video_shift > 0:
            raise UserError(f"model config {self.name}: flow.video_shift must be > 0, got {self.flow.video_shift}")
        if self.mask not in MASKS:
            raise UserError(f"model config {self.name}: unknown mask {self.mask!r} (use {', '.join(MASKS)})")
        for key in ("video_sampler", "action_sampler"):
            if getattr(self.flow, key) not in SAMPLERS:
                raise UserError(f"model config {self.name}: flow.{key} must be one of {', '.join(SAMPLERS)}")
        depth = min(self.video.num_layers, self.vlm.num_layers)
        bad = [i for i in self.cab_layers if not 0 <= i < depth]
        if bad:
            raise UserError(f"model config {self.name}: cab_layers {bad} outside 0..{depth - 1}")
        hw = 2 * (self.video.head_dim // 6)
        if hw <= 0 or self.video.head_dim - 2 * hw <= 0 or self.video.head_dim % 2:
            raise UserError(f"model config {self.name}: video head_dim {self.video.head_dim} has no t/h/w RoPE split")
        if sum(self.vlm.mrope_section) * 2 != self.vlm.head_dim:
            raise UserError(f"model config {self.name}: vlm mrope_section must sum to head_dim/2")
        self.check_sample(self.data)

    def check_sample(self, data: SampleContract) -> None:
        """The sample's sizes fit these networks: a frame side is a whole number of DiT
        tokens (VAE stride x patch), an image side a whole number of merged Qwen3-VL
        patches, the text features the DiT's width, the latents the DiT's channels."""
        where = f"model config {self.name}"
        if data.text_dim != self.video.text_dim:
            raise UserError(f"{where}: data.text_dim {data.text_dim} is not the DiT's text_dim {self.video.text_dim}")
        if self.video.in_channels != LATENT_CHANNELS:
            raise UserError(f"{where}: video in_channels {self.video.in_channels}, the VAE gives {LATENT_CHANNELS}")
        token = (SPATIAL_FACTOR * self.video.patch_size[1], SPATIAL_FACTOR * self.video.patch_size[2])
        if data.frame_hw[0] % token[0] or data.frame_hw[1] % token[1]:
            raise UserError(
                f"{where}: frame size {data.frame_hw[0]}x{data.frame_hw[1]} is not a multiple of "
                f"{token[0]}x{token[1]} (VAE stride {SPATIAL_FACTOR} x DiT patch)"
            )
        merged = self.vlm.patch_size * self.vlm.spatial_merge_size
        if data.image_hw[0] % merged or data.image_hw[1] % merged:
            raise UserError(
                f"{where}: image size {data.image_hw[0]}x{data.image_hw[1]} is not a multiple of {merged} "
                f"(Qwen3-VL patch {self.vlm.patch_size} x {self.vlm.spatial_merge_size}x{self.vlm.spatial_merge_size} merge)"
            )

    @property
    def uses_video(self) -> bool:
        return self.variant != "vla-only"

    @property
    def uses_vlm(self) -> bool:
        return self.variant != "wam-only"

    @property
    def horizon(self) -> int:
        return self.data.waypoints


def with_variant(cfg: ModelConfig, variant: str) -> ModelConfig:
    """Apply one of the paper's rows: `cab-only` and `cif-only` are brainwam with a switch off."""
    if variant not in VARIANTS:
        raise UserError(f"model variant {variant!r} unknown (use {', '.join(VARIANTS)})")
    if variant == "cab-only":
        return dataclasses.replace(cfg, variant="brainwam", fusion="mean")
    if variant == "cif-only":
        return dataclasses.replace(cfg, variant="brainwam", cab_layers=())
    return dataclasses.replace(cfg, variant=variant)


def variant_name(cfg: ModelConfig) -> str:
    if cfg.variant != "brainwam":
        return cfg.variant
    if cfg.fusion == "mean" and cfg.cab_layers:
        return "cab-only"
    if not cfg.cab_layers and cfg.fusion != "mean":
        return "cif-only"
    return "brainwam"


# -- fields a spec sets (`model.FIELD` params of the training stages) ---------------------

# Fields no spec sets, and why: the stage's own params choose them, or they are the sample
# contract the latent cache was built with.
FIXED_FIELDS = {
    "name": "it names the config; choose the config with the stage's `model` param",
    "variant": "the stage's `variant` param chooses it",
    "ego_token": "the stage's `ego_token` param sets it",
    "data": "it is the sample contract the latent cache holds (base/sample.py); choose it with `model`",
}
# The values a str field takes (checked when the spec is read).
FIELD_CHOICES = {
    "fusion": FUSIONS,
    "mask": MASKS,
    "cif_time": CIF_TIMES,
    "ego_norm": EGO_NORMS,
    "action_norm": ACTION_NORMS,
    "action_origin": ACTION_ORIGINS,
    "flow.video_sampler": SAMPLERS,
    "flow.action_sampler": SAMPLERS,
}
SCALARS = (bool, int, float, str)


@dataclass(frozen=True)
class FieldKind:
    """A settable field: a scalar `type`, or a tuple of `item`s (`length` None: any length)."""

    type: type
    item: type | None = None
    length: int | None = None


class FieldError(errors.FieldError):
    """A value a ModelConfig field cannot take: `key` (dotted, below ModelConfig) and the `problem`."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__("model", key, problem)


def _kind(hint) -> FieldKind | None:
    if hint in SCALARS:
        return FieldKind(hint)
    args = typing.get_args(hint)
    if typing.get_origin(hint) is tuple and args and all(a in SCALARS for a in args if a is not Ellipsis):
        if len(args) == 2 and args[1] is Ellipsis:
            return FieldKind(tuple, args[0])
        if len(set(args)) == 1:
            return FieldKind(tuple, args[0], len(args))
    return None


def _fields_of(cls, prefix: str = "") -> dict[str, FieldKind]:
    out: dict[str, FieldKind] = {}
    for name, hint in typing.get_type_hints(cls).items():
        key = prefix + name
        if key in FIXED_FIELDS:
            continue
        if dataclasses.is_dataclass(hint):
            out.update(_fields_of(hint, key + "."))
        elif (kind := _kind(hint)) is not None:
            out[key] = kind
    return out


def settable_fields() -> dict[str, FieldKind]:
    """Every field of the ModelConfig tree a spec may set, by dotted path (`flow.lambda_pred`,
    `cab_layers`, `expert.width`): the scalars and tuples of scalars, less FIXED_FIELDS."""
    return _fields_of(ModelConfig)


def field_refusal(key: str) -> str | None:
    """Why the dotted `key` cannot be set (a FIXED_FIELDS entry or below one), else None."""
    head = key.partition(".")[0]
    return FIXED_FIELDS.get(key) or FIXED_FIELDS.get(head)


def _field_value(key: str, kind: FieldKind, value):
    """`value` as the field holds it (a list as a tuple), or a FieldError."""

    def one(v, want, at):
        if want is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if not isinstance(v, want) or (want in (int, float) and isinstance(v, bool)):
            raise FieldError(at, f"expected {want.__name__}, got {type(v).__name__} {v!r}")
        if want is int and v < 0:
            raise FieldError(at, f"must be >= 0, got {v}")
        return v

    if kind.item is None:
        value = one(value, kind.type, key)
        if key in FIELD_CHOICES and value not in FIELD_CHOICES[key]:
            raise FieldError(key, f"{value!r} is not one of {list(FIELD_CHOICES[key])}")
        return value
    if not isinstance(value, (list, tuple)):
        raise FieldError(key, f"expected a list of {kind.item.__name__}, got {type(value).__name__} {value!r}")
    if kind.length is not None and len(value) != kind.length:
        raise FieldError(key, f"expected {kind.length} values, got {len(value)}")
    return tuple(one(v, kind.item, f"{key}[{i}]") for i, v in enumerate(value))


def with_fields(cfg: ModelConfig, values: dict[str, object]) -> ModelConfig:
    """`cfg` with the dotted fields of `values` replaced (`{"flow.lambda_pred": 0.5}`):
    each checked against its field's type, then the whole config's own checks.  A
    FieldError names the key; a value the config refuses raises its UserError."""
    known = settable_fields()
    tree: dict = {}
    for key, value in values.items():
        if (why := field_refusal(key)) is not None:
            raise FieldError(key, f"cannot be set: {why}")
        if key not in known:
            raise FieldError(key, "no such field of the model config")
        *path, leaf = key.split(".")
        node = tree
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = _field_value(key, known[key], value)

    def apply(obj, changes: dict):
        return dataclasses.replace(
            obj, **{k: apply(getattr(obj, k), v) if isinstance(v, dict) else v for k, v in changes.items()}
        )

    return apply(cfg, tree) if tree else cfg


def _tiny() -> ModelConfig:
    data = sample_contract("tiny")
    video = VideoBackboneConfig(
        num_layers=2, num_heads=2, head_dim=16, ffn_dim=64, text_dim=data.text_dim, freq_dim=32, rope_max_seq_len=64
    )
    return ModelConfig(
        name="tiny",
        video=video,
        vlm=VLMBackboneConfig(
            hidden=32,
            num_layers=2,
            num_heads=4,
            num_kv_heads=2,
            head_dim=16,
            intermediate=64,
            vocab_size=320,
            rope_theta=10000.0,
            mrope_section=(4, 2, 2),
            max_positions=1024,
            vision_depth=2,
            vision_hidden=32,
            vision_intermediate=32,
            vision_heads=4,
            vision_positions=16,
            deepstack_indexes=(0, 1),
            bos_token_id=0,
            eos_token_id=1,
            pad_token_id=2,
            image_token_id=3,
            video_token_id=4,
            vision_start_token_id=5,
            vision_end_token_id=6,
        ),
        expert=ExpertConfig(width=32, ffn_dim=64, freq_dim=32),
        data=data,
        cab_layers=(0, 1),
        cab_heads=2,
        cab_head_dim=16,
        fusion_dim=32,
        fusion_layers=2,
        fusion_heads=2,
        fusion_ffn=64,
    )


def _small() -> ModelConfig:
    data = sample_contract("small")
    video = VideoBackboneConfig(
        num_layers=4, num_heads=4, head_dim=32, ffn_dim=256, text_dim=data.text_dim, freq_dim=64, rope_max_seq_len=128
    )
    return ModelConfig(
        name="small",
        video=video,
        vlm=VLMBackboneConfig(
            hidden=128,
            num_layers=4,
            num_heads=4,
            num_kv_heads=2,
            head_dim=32,
            intermediate=256,
            vocab_size=320,
            rope_theta=10000.0,
            mrope_section=(8, 4, 4),
            max_positions=4096,
            vision_depth=2,
            vision_hidden=64,
            vision_intermediate=128,
            vision_heads=4,
            vision_positions=64,
            deepstack_indexes=(0, 1),
            bos_token_id=0,
            eos_token_id=1,
            pad_token_id=2,
            image_token_id=3,
            video_token_id=4,
            vision_start_token_id=5,
            vision_end_token_id=6,
        ),
        expert=ExpertConfig(width=128, ffn_dim=256, freq_dim=64),
        data=data,
        cab_layers=(1, 2),
        cab_heads=4,
        cab_head_dim=32,
        fusion_dim=128,
        fusion_layers=2,
        fusion_heads=4,
        fusion_ffn=256,
    )


def _paper() -> ModelConfig:
    # Wan2.2-TI2V-5B and Qwen3-VL-4B at their own sizes; the sample's sizes and why: base/sample.py.
    return ModelConfig(
        name="paper",
        video=VideoBackboneConfig(),
        vlm=VLMBackboneConfig(),
        expert=ExpertConfig(),
        data=sample_contract("paper"),
    )


CONFIGS = {"tiny": _tiny, "small": _small, "paper": _paper}


def get_config(name: str) -> ModelConfig:
    if name not in CONFIGS:
        raise UserError(f"model config {name!r} unknown (use {', '.join(CONFIGS)})")
    return CONFIGS[name]()


# What a recorded `model_config` that predates a field was trained with: a model saved
# before `ego_token`, `cif_time` or `flow.video_shift` existed has E in both experts, the
# 2-layer-MLP CIF time embedding and an unshifted video schedule (and, before
# `action_norm`, global min-max actions; before `ego_norm`, raw ego inputs and no ego
# statistics among its tensors; before `action_origin`, offsets from constant velocity).
# Fill these in before building the config.
LEGACY_FIELDS = {
    "action_norm": "global",
    "ego_token": "both",
    "cif_time": "mlp",
    "ego_norm": "none",
    "action_origin": "velocity",
}
LEGACY_FLOW_FIELDS = {"video_shift": 1.0}
# `data` recorded before the sample contract (base/sample.py) was DataShape's: a view
# count, and NAVSIM's fixed sizes as fields, which the contract now holds as constants.
LEGACY_DATA_FIXED = {
    "instruction_len": INSTRUCTION_BYTES,
    "history": HISTORY_STEPS,
    "status_dim": EGO_STATUS_DIM,
    "waypoints": FUTURE_STEPS,
    "waypoint_interval_s": STEP_S,
    "pose_dim": POSE_DIM,
    "latent_channels": LATENT_CHANNELS,
}


def with_legacy_fields(data: dict) -> dict:
    """A recorded model_config dict with every field it lacks set as it was trained."""
    out = {**LEGACY_FIELDS, **data}
    flow = out.get("flow", {})
    if isinstance(flow, dict):
        out["flow"] = {**LEGACY_FLOW_FIELDS, **flow}
    shape = out.get("data")
    if isinstance(shape, dict) and "name" not in shape:
        out["data"] = _legacy_data(shape, out)
    return out


def _legacy_data(shape: dict, config: dict) -> dict:
    """A DataShape dict as the SampleContract it was."""
    new = dict(shape)
    for key, fixed in LEGACY_DATA_FIXED.items():
        if key in new and new.pop(key) != fixed:
            raise UserError(f"model_config.data.{key}: recorded {shape[key]!r}, the sample contract fixes {fixed!r}")
    if isinstance(new.get("views"), int):
        new["views"] = list(VIEW_ORDER[: new["views"]])
    new["name"] = config.get("name")
    video = config.get("video")
    if isinstance(video, dict) and "text_dim" in video:
        new.setdefault("text_dim", video["text_dim"])
    return new
