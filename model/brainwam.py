"""The BrainWAM network: WAM branch, VLA branch, CAB, fusion and decoder, per variant.

Stage losses: `loss_wam` (stage 1: L_WAM = L_vid + lambda * L_pred), `loss_vla`
(stage 2: L_sem, the VLA action flow loss), `loss_fuse` (stage 3: L_fuse through CAB,
the fusion and D_fuse; for `tri-mot` it is that baseline's joint loss). `plan` samples
trajectories (see model/sampler.py).

The ego vector E reads (ego_history flattened, ego_status) is standardised feature by
feature (`cfg.ego_norm == "train"`): `ego_mean` / `ego_std` are persistent buffers, so the
statistics a training stage computed on its train split (`ego_statistics`, set with
`set_ego_stats`) travel with the weights and planning standardises as training did.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from base.errors import UserError

from .batch import validate_batch
from .cab import CAB
from .configs import ModelConfig, variant_name
from .counters import LayerCounter
from .expert import ActionExpert, ExpertGeometry
from .flow import flow_sampler, interpolate, velocity_target
from .fusion import FuseDecoder, build_fusion
from .qwen_branch import PrefixInputs, PrefixKV, QwenBranch, QwenRun
from .standardise import feature_statistics
from .trimot import TriRun
from .wan_branch import VideoKV, WanBranch, WanRun

# ego_status ends with the navigation command one-hot (model/batch.py): those features
# are left as they are; every other ego feature is standardised.
EGO_COMMANDS = 4


def ego_vector(ego_history: torch.Tensor, ego_status: torch.Tensor) -> torch.Tensor:
    """[B, ego_dim]: the raw ego features, history poses then status."""
    return torch.cat([ego_history.flatten(1), ego_status], dim=1)


def ego_statistics(ego_history: torch.Tensor, ego_status: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-feature (mean, std) of the ego vectors of N samples, float32 [ego_dim] each, by
    the rule of `model.standardise` (the command one-hot: mean 0, std 1)."""
    ego = ego_vector(ego_history, ego_status)
    return feature_statistics(ego, slice(ego.shape[1] - EGO_COMMANDS, None), "ego statistics")


def waypoint_times(cfg: ModelConfig) -> torch.Tensor:
    """[L]: each waypoint's time ahead of the current frame, in seconds."""
    return torch.arange(1, cfg.horizon + 1, dtype=torch.float32) * cfg.data.waypoint_interval_s


# Below this speed the yaw rate is not read off the lateral acceleration (it would divide
# by nearly nothing); the turn rollout then keeps the heading.
TURN_MIN_SPEED = 1.0  # m/s


def ego_rollout(origin: str, ego_status: torch.Tensor, times: torch.Tensor, pose_dim: int) -> torch.Tensor:
    """[B, L, pose_dim]: where the ego would be at `times` if it kept its current speed
    (`origin = "velocity"`: straight ahead) or its speed and yaw rate (`"turn"`: the yaw
    rate is ay / vx, exact for a car that does not slip), in its own frame."""
    v = ego_status[:, :1]
    out = torch.zeros(ego_status.shape[0], times.shape[0], pose_dim, dtype=ego_status.dtype, device=ego_status.device)
    if origin == "velocity":
        out[..., 0] = v * times
        return out
    moving = v > TURN_MIN_SPEED
    w = torch.where(moving, ego_status[:, 3:4] / torch.where(moving, v, torch.ones_like(v)), torch.zeros_like(v))
    heading = w * times
    # x = v sin(wt) / w, y = v (1 - cos(wt)) / w, with their limits as w -> 0
    small = heading.abs() < 1e-4
    safe_w = torch.where(small, torch.ones_like(heading), w.expand_as(heading))
    out[..., 0] = torch.where(small, v * times, v * torch.sin(heading) / safe_w)
    out[..., 1] = torch.where(small, v * heading * times / 2, v * (1 - torch.cos(heading)) / safe_w)
    if pose_dim > 2:
        out[..., 2] = heading
    return out


def action_statistics(cfg: ModelConfig, target: torch.Tensor, ego_status: torch.Tensor) -> torch.Tensor:
    """[L, 3] float32: per waypoint and coordinate, the population std over N samples of
    the offset from the rollout of `cfg.action_origin` (`action_norm = "train"`), by the
    rule of `model.standardise` (exactly rounded sums; a std below its floor becomes 1)."""
    times = waypoint_times(cfg).to(torch.float64)
    rollout = ego_rollout(cfg.action_origin, ego_status.to(torch.float64), times, cfg.data.pose_dim)
    offset = target.detach().to(torch.float64) - rollout
    _, std = feature_statistics(offset.flatten(1), slice(0, 0), "action statistics")
    return std.view(cfg.horizon, cfg.data.pose_dim)


@dataclass
class Encoded:
    batch: dict
    ego: torch.Tensor  # [B, ego_dim]
    x0_video: torch.Tensor | None  # [B, 48, T, h, w]
    text: torch.Tensor | None  # [B, Lt, text_dim] Wan text context: the cached umT5 features
    target: torch.Tensor | None  # [B, L, 3] normalised (cfg.action_norm)

    @property
    def size(self) -> int:
        return self.ego.shape[0]


def wam_geometry(cfg: ModelConfig, ego_token: bool | None = None) -> ExpertGeometry:
    """The WAM expert's geometry; it has the ego token E only with `cfg.ego_token == "both"`
    (the paper puts E in the VLA branch alone) unless `ego_token` says otherwise."""
    v, e, d = cfg.video, cfg.expert, cfg.data
    ego = cfg.ego_token == "both" if ego_token is None else ego_token
    return ExpertGeometry(
        width=e.width,
        depth=v.num_layers,
        ffn_dim=e.ffn_dim,
        q_heads=v.num_heads,
        kv_heads=v.num_heads,
        head_dim=v.head_dim,
        qk_norm="across",
        bias=True,
        horizon=d.waypoints,
        pose_dim=d.pose_dim,
        ego_dim=d.ego_dim,
        freq_dim=e.freq_dim,
        eps=v.eps,
        ego_token=ego,
    )


def vla_geometry(cfg: ModelConfig) -> ExpertGeometry:
    q, e, d = cfg.vlm, cfg.expert, cfg.data
    return ExpertGeometry(
        width=e.width,
        depth=q.num_layers,
        ffn_dim=e.ffn_dim,
        q_heads=q.num_heads,
        kv_heads=q.num_kv_heads,
        head_dim=q.head_dim,
        qk_norm="per_head",
        bias=False,
        horizon=d.waypoints,
        pose_dim=d.pose_dim,
        ego_dim=d.ego_dim,
        freq_dim=e.freq_dim,
        eps=q.rms_eps,
        ego_token=True,
    )


class BrainWAM(nn.Module):
    # Stage 3 with frozen branches keeps out of the autograd graph what no trainable
    # parameter feeds (`forward_pass(frozen=True)`); False runs the plain graph (tests
    # compare the two).
    skip_frozen_graph: bool = True

    def __init__(
        self, cfg: ModelConfig, dit: nn.Module | None, vlm: nn.Module | None, tokenizer, seed: int = 0
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.variant = variant_name(cfg)
        self.seed = seed
        self.counter = LayerCounter()
        tri = cfg.variant == "tri-mot"
        self.video = None
        self.vlm = None
        if cfg.uses_video:
            self.video = WanBranch(dit, None if tri else wam_geometry(cfg), cfg.video.text_dim, self.counter)
        if cfg.uses_vlm:
            self.vlm = QwenBranch(
                vlm, None if tri else vla_geometry(cfg), tokenizer, cfg.vlm.image_mean, cfg.vlm.image_std, self.counter
            )
        self.trimot_expert = None
        if tri:
            if cfg.video.head_dim != cfg.vlm.head_dim:
                raise UserError(f"model config {cfg.name}: tri-mot needs equal video/VLM head_dim")
            if cfg.mask != "prefix":
                raise UserError(f"model config {cfg.name}: tri-mot supports mask='prefix' only")
            # The one Tri-MoT expert is the VLA's action expert too, so it keeps E.
            self.trimot_expert = ActionExpert(wam_geometry(cfg, ego_token=True))
        self.cab = None
        self.fusion = None
        self.decoder = None
        if cfg.variant == "brainwam":
            w = cfg.expert.width
            self.cab = nn.ModuleDict({str(i): CAB(w, w, cfg.cab_heads, cfg.cab_head_dim) for i in cfg.cab_layers})
            self.fusion, zdim = build_fusion(
                cfg.fusion,
                w,
                w,
                cfg.fusion_dim,
                cfg.fusion_layers,
                cfg.fusion_heads,
                cfg.fusion_ffn,
                cfg.expert.freq_dim,
                cfg.cif_time,
            )
            self.decoder = FuseDecoder(zdim, cfg.data.pose_dim, cfg.expert.freq_dim)
        if cfg.ego_norm == "train":
            # Identity until a training stage sets the train split's statistics.
            self.register_buffer("ego_mean", torch.zeros(cfg.data.ego_dim))
            self.register_buffer("ego_std", torch.ones(cfg.data.ego_dim))
        self.register_buffer("action_offset", torch.zeros(cfg.horizon, cfg.data.pose_dim), persistent=False)
        # Saved with the weights only where it is data (train-split statistics); the other
        # norms recompute it from the config.
        self.register_buffer(
            "action_scale", torch.ones(cfg.horizon, cfg.data.pose_dim), persistent=cfg.action_norm == "train"
        )
        self.register_buffer("action_times", torch.zeros(cfg.horizon), persistent=False)
        self._init_action_norm()
        self._frozen = False
        self._gen = torch.Generator().manual_seed(seed)

    # ----- stages --------------------------------------------------------------------
    @property
    def stages(self) -> tuple[str, ...]:
        return {"brainwam": ("wam", "vla", "fuse"), "wam-only": ("wam",), "vla-only": ("vla",), "tri-mot": ("fuse",)}[
            self.cfg.variant
        ]

    def _need(self, stage: str) -> None:
        if stage not in self.stages:
            raise UserError(f"model variant {self.variant} has no stage {stage!r} (stages: {', '.join(self.stages)})")

    # ----- data ----------------------------------------------------------------------
    def _init_action_norm(self) -> None:
        cfg = self.cfg
        if cfg.action_norm == "global":
            lo, hi = torch.tensor(cfg.action_low), torch.tensor(cfg.action_high)
            self.action_offset.copy_(((lo + hi) / 2).expand_as(self.action_offset))
            self.action_scale.copy_(((hi - lo) / 2).expand_as(self.action_scale))
            return
        self.action_times.copy_(waypoint_times(cfg))
        if cfg.action_norm == "train":
            return  # unit scale until a training stage sets the train split's statistics
        frac = torch.arange(1, cfg.horizon + 1, dtype=torch.float32) / cfg.horizon
        power = torch.tensor([2.0, 2.0, 1.0])[: cfg.data.pose_dim]
        self.action_scale.copy_(torch.tensor(cfg.action_reach)[: cfg.data.pose_dim] * frac[:, None] ** power)

    def _action_origin(self, ego_status: torch.Tensor) -> torch.Tensor:
        """[B, L, 3]: where the actions are measured from (the rollout of `action_origin`)."""
        if self.cfg.action_norm in ("train", "residual"):
            return ego_rollout(self.cfg.action_origin, ego_status, self.action_times, self.cfg.data.pose_dim)
        return self.action_offset.expand(ego_status.shape[0], -1, -1).clone()

    def set_action_stats(self, std: torch.Tensor) -> None:
        """Set the action standardisation (from `action_statistics` of the train split)."""
        if self.cfg.action_norm != "train":
            raise UserError(
                f"model config {self.cfg.name}: action_norm is {self.cfg.action_norm!r}, it keeps no action statistics"
            )
        shape = tuple(self.action_scale.shape)
        if tuple(std.shape) != shape or not torch.isfinite(std).all() or not (std > 0).all():
            raise UserError(f"action statistics: std must be {shape} finite values > 0, got {tuple(std.shape)}")
        self.action_scale.copy_(std)

    def action_stats(self) -> torch.Tensor | None:
        """The action standardisation's std [L, 3], None for a config-derived scale."""
        if self.cfg.action_norm != "train":
            return None
        return self.action_scale.detach().cpu().clone()

    def normalize_actions(self, poses: torch.Tensor, ego_status: torch.Tensor) -> torch.Tensor:
        return (poses - self._action_origin(ego_status)) / self.action_scale

    def denormalize_actions(self, x: torch.Tensor, ego_status: torch.Tensor) -> torch.Tensor:
        return x * self.action_scale + self._action_origin(ego_status)

    def set_ego_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Set the ego standardisation (from `ego_statistics` of the train split)."""
        if self.cfg.ego_norm != "train":
            raise UserError(
                f"model config {self.cfg.name}: ego_norm is {self.cfg.ego_norm!r}, it keeps no ego statistics"
            )
        dim = self.cfg.data.ego_dim
        for name, value in (("mean", mean), ("std", std)):
            if tuple(value.shape) != (dim,) or not torch.isfinite(value).all():
                raise UserError(f"ego statistics: {name} must be {dim} finite values, got {tuple(value.shape)}")
        if not (std > 0).all():
            raise UserError("ego statistics: std must be > 0")
        self.ego_mean.copy_(mean)
        self.ego_std.copy_(std)

    def ego_stats(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(mean, std) of the ego standardisation, None for a model with raw ego inputs."""
        if self.cfg.ego_norm != "train":
            return None
        return self.ego_mean.detach().cpu().clone(), self.ego_std.detach().cpu().clone()

    def encode(self, batch: dict, need_target: bool = True) -> Encoded:
        validate_batch(batch, self.cfg, need_target=need_target)
        dev = self.action_scale.device
        b = {k: v.to(dev) for k, v in batch.items()}
        ego = ego_vector(b["ego_history"], b["ego_status"])
        if self.cfg.ego_norm == "train":
            ego = (ego - self.ego_mean) / self.ego_std
        x0 = b["video_latents"] if self.video is not None else None
        text = self.video.text_context(b["text_features"]) if self.video is not None else None
        target = self.normalize_actions(b["target"], b["ego_status"]) if "target" in b else None
        return Encoded(b, ego, x0, text, target)

    def prefix_inputs(self, enc: Encoded) -> PrefixInputs:
        return self.vlm.prefix_inputs(enc.batch["images"], enc.batch["instruction"])

    def token_times(self, t_v: torch.Tensor, shape) -> torch.Tensor:
        """Per-token Wan timesteps (0..1000): the clean first latent frame gets 0."""
        p_t, p_h, p_w = self.cfg.video.patch_size
        b, _, f, h, w = shape
        per_frame = (h // p_h) * (w // p_w)
        t = (t_v.float() * 1000.0)[:, None].expand(b, f // p_t).clone()
        t[:, 0] = 0.0
        return t.repeat_interleave(per_frame, dim=1)

    def _gen_or_default(self, generator):
        return generator if generator is not None else self._gen

    # ----- one forward pass ----------------------------------------------------------
    def forward_pass(
        self,
        enc: Encoded,
        x_a: torch.Tensor,
        t_a: torch.Tensor,
        *,
        x_v=None,
        t_v=None,
        video_cache: VideoKV | None = None,
        prefix_cache: PrefixKV | None = None,
        record_video: VideoKV | None = None,
        record_prefix: PrefixKV | None = None,
        streams: tuple[str, ...] = ("wam", "vla"),
        couple: bool = True,
        want_video: bool = False,
        keep_weights: bool = False,
        readouts: bool = True,
        frozen: bool = False,
    ) -> dict:
        """Runs the requested streams layer by layer. Backbones run unless a cache is given.

        Outputs nothing reads are not computed: without `want_video` the video's last layer
        stops at its keys/values, and so does the VLM prefix's (its final states are never
        read); neither changes a value that is returned.  `readouts=False` skips the two
        experts' own velocities (`wam_v`, `vla_v`: stage 3 reads only `fuse_v`).

        `frozen` (stage 3 with both branches frozen, see `_branches_frozen`): what no
        trainable parameter feeds runs without autograd — the backbones' inputs, the
        experts' embeddings and every layer up to the first CAB (with the prefix mask the
        backbones never read the action tokens, so `loss_fuse` runs them apart, under
        inference mode).  The later layers stay in the graph: they carry CAB's output to
        the fusion (their weights get no gradient, being frozen).  Values are unchanged."""
        if self.cfg.variant == "tri-mot":
            return self._trimot_pass(
                enc,
                x_a,
                t_a,
                x_v,
                t_v,
                video_cache,
                prefix_cache,
                record_video,
                record_prefix,
                want_video,
                keep_weights,
            )
        runs: dict[str, object] = {}
        with torch.no_grad() if frozen else contextlib.nullcontext():
            if "wam" in streams:
                vt = None
                if video_cache is None:
                    vt = self.video.video_tokens(x_v, self.token_times(t_v, x_v.shape), enc.text)
                a, temb, mods = self.video.expert.embed(x_a, enc.ego, t_a)
                runs["wam"] = WanRun(
                    self.video,
                    vt,
                    video_cache,
                    (a, temb, mods),
                    self.cfg.mask,
                    record_video,
                    kv_only_last=not want_video,
                )
            if "vla" in streams:
                prefix = None if prefix_cache is not None else self.prefix_inputs(enc)
                a, temb, mods = self.vlm.expert.embed(x_a, enc.ego, t_a)
                runs["vla"] = QwenRun(
                    self.vlm, prefix, prefix_cache, (a, temb, mods), self.cfg.mask, record_prefix, kv_only_last=True
                )
        coupled = couple and self.cab is not None and len(runs) == 2
        # With frozen branches, the layers up to the first CAB read no trainable parameter.
        first_cab = min((int(k) for k in self.cab), default=None) if coupled else None
        depth = max(r.depth for r in runs.values())
        for i in range(depth):
            before_cab = frozen and (first_cab is None or i <= first_cab)
            with torch.no_grad() if before_cab else contextlib.nullcontext():
                for r in runs.values():
                    if i < r.depth:
                        r.layer(i)
            if coupled and str(i) in self.cab:
                rw, rv = runs["wam"].expert, runs["vla"].expert
                lw, lv = self.video.expert.lead, self.vlm.expert.lead  # CAB reads the action tokens only
                aw, av = self.cab[str(i)](rw.a[:, lw:], rv.a[:, lv:])
                rw.a = torch.cat([rw.a[:, :lw], aw], 1)
                rv.a = torch.cat([rv.a[:, :lv], av], 1)
        out: dict = {}
        if "wam" in runs:
            if readouts:
                out["wam_v"] = runs["wam"].action_velocity()
            if want_video:
                out["video_v"] = runs["wam"].video_velocity()
        if "vla" in runs and readouts:
            out["vla_v"] = runs["vla"].action_velocity()
        if couple and self.fusion is not None and len(runs) == 2:
            aw = self.video.expert.norm_out(runs["wam"].expert.a[:, self.video.expert.lead :])
            av = self.vlm.expert.norm_out(runs["vla"].expert.a[:, self.vlm.expert.lead :])
            out["fuse_v"] = self.decoder(self.fusion(aw, av, t_a), t_a)
        return out

    def video_pass(
        self,
        enc: Encoded,
        x_v: torch.Tensor,
        t_v: torch.Tensor,
        *,
        record: VideoKV | None = None,
        want_video: bool = True,
    ) -> torch.Tensor | None:
        """The WAM backbone alone, without action tokens: the video velocity at (x_v, t_v).

        With the prefix mask the video never reads the action tokens, so this equals the
        video velocity of `forward_pass(..., want_video=True)` exactly; with the
        bidirectional mask it does not (the video reads the expert's keys)."""
        vt = self.video.video_tokens(x_v, self.token_times(t_v, x_v.shape), enc.text)
        run = WanRun(self.video, vt, None, None, self.cfg.mask, record, kv_only_last=not want_video)
        for i in range(run.depth):
            run.layer(i)
        return run.video_velocity() if want_video else None

    def video_step(
        self, enc: Encoded, x_a: torch.Tensor, t_a: torch.Tensor, x_v: torch.Tensor, t_v: torch.Tensor
    ) -> torch.Tensor:
        """The video velocity of a video-only denoising step (the actions wait at x_a, t_a and
        their velocity is discarded): the backbone alone where the mask keeps the video blind
        to the action tokens (prefix; Tri-MoT always), else the backbone beside the WAM
        expert's keys, with the expert's last update and readout skipped."""
        if self.cfg.mask == "prefix" or self.cfg.variant == "tri-mot":
            return self.video_pass(enc, x_v, t_v)
        vt = self.video.video_tokens(x_v, self.token_times(t_v, x_v.shape), enc.text)
        a, temb, mods = self.video.expert.embed(x_a, enc.ego, t_a)
        run = WanRun(self.video, vt, None, (a, temb, mods), self.cfg.mask, expert_keys_only=True)
        for i in range(run.depth):
            run.layer(i)
        return run.video_velocity()

    def prefix_pass(self, enc: Encoded, record: PrefixKV | None = None) -> PrefixKV:
        """The VLM prefix alone (vision tower, semantic tokens): records its keys/values."""
        record = PrefixKV() if record is None else record
        run = QwenRun(self.vlm, self.prefix_inputs(enc), None, None, self.cfg.mask, record, kv_only_last=True)
        for i in range(run.depth):
            run.layer(i)
        return record

    def _trimot_pass(
        self, enc, x_a, t_a, x_v, t_v, video_cache, prefix_cache, record_video, record_prefix, want_video, keep_weights
    ) -> dict:
        vt = (
            None
            if video_cache is not None
            else self.video.video_tokens(x_v, self.token_times(t_v, x_v.shape), enc.text)
        )
        prefix = None if prefix_cache is not None else self.prefix_inputs(enc)
        a, temb, mods = self.trimot_expert.embed(x_a, enc.ego, t_a)
        run = TriRun(
            self.video,
            self.vlm,
            self.trimot_expert,
            vt,
            video_cache,
            prefix,
            prefix_cache,
            (a, temb, mods),
            record_video,
            record_prefix,
            keep_weights,
        )
        for i in range(run.depth):
            run.layer(i)
        out = {"tri_v": run.action_velocity(), "run": run}
        if want_video:
            out["video_v"] = run.video_velocity()
        return out

    # ----- training losses -------------------------------------------------------------
    def _noisy(self, enc: Encoded, g: torch.Generator):
        b = enc.size
        t_a = flow_sampler(self.cfg.flow, "action")(b, g).to(enc.ego.device)
        eps_a = torch.randn(enc.target.shape, generator=g).to(enc.ego.device)
        x_a = interpolate(enc.target, eps_a, t_a)
        return x_a, t_a, velocity_target(enc.target, eps_a)

    def _noisy_video(self, enc: Encoded, g: torch.Generator):
        x0 = enc.x0_video
        t_v = flow_sampler(self.cfg.flow, "video")(enc.size, g).to(x0.device)
        eps = torch.randn(x0.shape, generator=g).to(x0.device)
        x_t = interpolate(x0, eps, t_v)
        x_t = torch.cat([x0[:, :, :1], x_t[:, :, 1:]], dim=2)  # the current frame stays clean
        return x_t, t_v, velocity_target(x0, eps)

    def loss_wam(self, batch: dict, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Stage 1: L_WAM = L_vid + lambda * L_pred (independent t_v and t_a)."""
        self._need("wam")
        g = self._gen_or_default(generator)
        enc = self.encode(batch)
        x_v, t_v, u_v = self._noisy_video(enc, g)
        x_a, t_a, u_a = self._noisy(enc, g)
        out = self.forward_pass(enc, x_a, t_a, x_v=x_v, t_v=t_v, streams=("wam",), couple=False, want_video=True)
        l_vid = F.mse_loss(out["video_v"][:, :, 1:], u_v[:, :, 1:])
        l_pred = F.mse_loss(out["wam_v"], u_a)
        return {"loss": l_vid + self.cfg.flow.lambda_pred * l_pred, "vid": l_vid, "pred": l_pred}

    def loss_vla(self, batch: dict, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Stage 2: L_sem, the VLA expert's flow loss."""
        self._need("vla")
        g = self._gen_or_default(generator)
        enc = self.encode(batch)
        x_a, t_a, u_a = self._noisy(enc, g)
        out = self.forward_pass(enc, x_a, t_a, streams=("vla",), couple=False)
        l_sem = F.mse_loss(out["vla_v"], u_a)
        return {"loss": l_sem, "sem": l_sem}

    def loss_fuse(self, batch: dict, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Stage 3: L_fuse (both experts see the same noisy actions and t_a); tri-mot: its joint loss."""
        self._need("fuse")
        g = self._gen_or_default(generator)
        enc = self.encode(batch)
        x_v, t_v, u_v = self._noisy_video(enc, g)
        x_a, t_a, u_a = self._noisy(enc, g)
        if self.cfg.variant == "tri-mot":
            out = self.forward_pass(enc, x_a, t_a, x_v=x_v, t_v=t_v, want_video=True)
            l_vid = F.mse_loss(out["video_v"][:, :, 1:], u_v[:, :, 1:])
            l_pred = F.mse_loss(out["tri_v"], u_a)
            return {"loss": l_vid + self.cfg.flow.lambda_pred * l_pred, "vid": l_vid, "pred": l_pred}
        frozen = self._branches_frozen()
        if frozen and self.cfg.mask == "prefix":
            # The backbones never read the action tokens: their keys/values, computed
            # apart (as a cached plan does), are the ones the joint pass would compute.
            # Inference mode, unless FSDP2 shards them (it gathers and frees a parameter in
            # place, which an inference tensor refuses).
            video = VideoKV()
            with torch.no_grad() if frozen == "sharded" else torch.inference_mode():
                self.video_pass(enc, x_v, t_v, record=video, want_video=False)
                prefix = self.prefix_pass(enc)
            out = self.forward_pass(enc, x_a, t_a, video_cache=video, prefix_cache=prefix, readouts=False, frozen=True)
        else:
            out = self.forward_pass(enc, x_a, t_a, x_v=x_v, t_v=t_v, readouts=False, frozen=bool(frozen))
        l_fuse = F.mse_loss(out["fuse_v"], u_a)
        return {"loss": l_fuse, "fuse": l_fuse}

    def _branches_frozen(self) -> str | None:
        """Stage 3's frozen mode in effect — autograd on, `skip_frozen_graph` set, and not one
        parameter of either branch (backbone or expert) requires grad: "sharded" where a
        branch parameter is a DTensor (FSDP2), else "plain"; None when not in effect.

        Read from the modules' own parameter slots on every call (a parameter may be
        replaced, as FSDP2 does, or unfrozen); the list of modules is collected once."""
        if not (self.skip_frozen_graph and torch.is_grad_enabled()) or self.video is None or self.vlm is None:
            return None
        mods = getattr(self, "_branch_mods", None)
        if mods is None:
            mods = self._branch_mods = [m for branch in (self.video, self.vlm) for m in branch.modules()]
        sharded = False
        for m in mods:
            for p in m._parameters.values():
                if p is not None:
                    if p.requires_grad:
                        return None
                    sharded = sharded or hasattr(p, "placements")
        return "sharded" if sharded else "plain"

    def loss(self, stage: str, batch: dict, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        fns = {"wam": self.loss_wam, "vla": self.loss_vla, "fuse": self.loss_fuse}
        if stage not in fns:
            raise UserError(f"model stage {stage!r} unknown (use wam, vla, fuse)")
        return fns[stage](batch, generator)

    # ----- inference -------------------------------------------------------------------
    def plan(
        self,
        batch: dict,
        video_steps: int | None = None,
        action_steps: int | None = None,
        cache: bool = True,
        generator: torch.Generator | None = None,
        schedule: str = "async",
        warm_start=None,
        zero_noise: bool = False,
    ) -> dict:
        """`warm_start`: a `model.warm_start.WarmStart` (the previous frame's plans);
        `zero_noise`: start from the prior's mean, not a draw (`model.sampler.sample`)."""
        from .sampler import sample

        return sample(
            self,
            batch,
            video_steps=video_steps,
            action_steps=action_steps,
            cache=cache,
            generator=generator,
            schedule=schedule,
            warm_start=warm_start,
            zero_noise=zero_noise,
        )

    def joint(self, batch: dict, steps: int = 10, cache: bool = True, generator: torch.Generator | None = None) -> dict:
        """Joint schedule: video and actions denoised together at every step."""
        return self.plan(batch, action_steps=steps, cache=cache, generator=generator, schedule="joint")

    # ----- stage-3 freezing keeps frozen parts in eval mode -------------------------------
    def train(self, mode: bool = True):
        super().train(mode)
        if self._frozen:
            from .freeze import branch_modules

            for m in branch_modules(self):
                m.eval()
        return self
