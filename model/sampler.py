"""Asynchronous rectified-flow sampling with feature caching, and the joint schedule.

Async: the video stream runs its k denoising steps first, along t_s = 1 - s / N, and
stops at (x_v, t_k). Then both action experts, from the same noise, take their N steps
along the same times: the first action step runs the video once at its frozen state and
records its per-layer keys/values, and every later action step reads them instead of
running a video layer. The VLM prefix keys/values are recorded by the first pass that
runs the VLM and reused by every later one. So each video step costs one WAM backbone
pass (k + 1 in all, the last one recording) and each action step after the first costs
only the action experts.

With the prefix mask the backbones never read the action tokens, so the cached result
equals recomputing everything each step. With the bidirectional mask the cache holds
features computed beside the actions of the recording step: an approximation.
`cache=False` recomputes every backbone at every action step (the reference).

Joint: video and actions are denoised together at every one of the N steps; only the
VLM prefix is cached.
"""

from __future__ import annotations

import torch

from pipeline.errors import UserError

from .flow import euler_step, time_grid
from .qwen_branch import PrefixKV
from .wan_branch import VideoKV

HEADS = {"brainwam": "fuse_v", "wam-only": "wam_v", "vla-only": "vla_v", "tri-mot": "tri_v"}
STREAMS = {"brainwam": ("wam", "vla"), "wam-only": ("wam",), "vla-only": ("vla",), "tri-mot": ()}


def sample(model, batch: dict, *, video_steps: int | None = None, action_steps: int | None = None,
           cache: bool = True, generator: torch.Generator | None = None, schedule: str = "async") -> dict:
    cfg = model.cfg
    n = cfg.action_steps if action_steps is None else int(action_steps)
    if n < 1:
        raise UserError(f"plan: action_steps must be >= 1, got {n}")
    if schedule == "joint":
        k = n
    elif schedule == "async":
        k = cfg.video_steps if video_steps is None else int(video_steps)
        if not 0 <= k <= n:
            raise UserError(f"plan: video_steps must be in 0..{n} (action_steps), got {k}")
    else:
        raise UserError(f"plan: schedule {schedule!r} unknown (use async, joint)")
    g = generator if generator is not None else torch.Generator().manual_seed(model.seed)
    enc = model.encode(batch, need_target=False)
    state = _State(model, enc, n, cache, g)
    with torch.no_grad():
        if schedule == "joint":
            state.joint()
        else:
            state.lead_video(k)
            state.actions()
    return {"trajectory": model.denormalize_actions(state.x_a, enc.batch["ego_status"]), "actions": state.x_a,
            "video_latents": state.x_v, "video_t": state.t_v, "video_steps": k, "action_steps": n}


class _State:
    """The noisy actions and video of one sampling call, and its feature caches."""

    def __init__(self, model, enc, n: int, cache: bool, g: torch.Generator) -> None:
        cfg = model.cfg
        self.model, self.enc, self.cache = model, enc, cache
        self.dev, self.b = enc.ego.device, enc.size
        self.grid = time_grid(n)
        self.head, self.streams = HEADS[cfg.variant], STREAMS[cfg.variant]
        self.x_a = torch.randn(self.b, cfg.horizon, cfg.data.pose_dim, generator=g).to(self.dev)
        self.has_video, self.has_vlm = model.video is not None, model.vlm is not None
        self.x_v, self.t_v = None, 1.0
        if self.has_video:
            x0 = enc.x0_video
            eps = torch.randn(x0.shape, generator=g).to(self.dev)
            self.x_v = torch.cat([x0[:, :, :1], eps[:, :, 1:]], dim=2)  # the current frame stays clean
        self.video_kv: VideoKV | None = None
        self.prefix_kv: PrefixKV | None = None

    def _times(self, t: float) -> torch.Tensor:
        return torch.full((self.b,), t, device=self.dev)

    def _pass(self, t_a: float, *, streams, couple: bool = True, want_video: bool = False,
              record_video: bool = False, read_video: bool = False) -> dict:
        runs_vlm = self.has_vlm and ("vla" in streams or self.model.cfg.variant == "tri-mot")
        rec_p = PrefixKV() if self.cache and runs_vlm and self.prefix_kv is None else None
        rec_v = VideoKV() if self.cache and record_video else None
        out = self.model.forward_pass(
            self.enc, self.x_a, self._times(t_a), x_v=self.x_v, t_v=self._times(self.t_v),
            video_cache=self.video_kv if read_video else None,
            prefix_cache=self.prefix_kv if self.cache else None,
            record_video=rec_v, record_prefix=rec_p, streams=streams, couple=couple, want_video=want_video)
        self.prefix_kv = rec_p if rec_p is not None else self.prefix_kv
        self.video_kv = rec_v if rec_v is not None else self.video_kv
        return out

    def _step_video(self, velocity: torch.Tensor, s: int) -> None:
        stepped = euler_step(self.x_v, velocity, self.grid[s], self.grid[s + 1])
        self.x_v = torch.cat([self.x_v[:, :, :1], stepped[:, :, 1:]], dim=2)
        self.t_v = self.grid[s + 1]

    def lead_video(self, k: int) -> None:
        """The video's k denoising passes; the actions wait at their noise (t = 1)."""
        if not self.has_video:
            return
        streams = self.streams if self.model.cfg.variant == "tri-mot" else ("wam",)
        for s in range(k):
            out = self._pass(1.0, streams=streams, couple=False, want_video=True)
            self._step_video(out["video_v"], s)

    def actions(self) -> None:
        """N action steps against the frozen video: the first records its keys/values."""
        for s in range(len(self.grid) - 1):
            t, t_next = self.grid[s], self.grid[s + 1]
            out = self._pass(t, streams=self.streams, record_video=self.has_video and s == 0,
                             read_video=self.cache and s > 0)
            self.x_a = euler_step(self.x_a, out[self.head], t, t_next)

    def joint(self) -> None:
        """Video and actions together at every step."""
        for s in range(len(self.grid) - 1):
            t, t_next = self.grid[s], self.grid[s + 1]
            out = self._pass(t, streams=self.streams, want_video=self.has_video)
            self.x_a = euler_step(self.x_a, out[self.head], t, t_next)
            if self.has_video:
                self._step_video(out["video_v"], s)
