"""Asynchronous rectified-flow sampling with feature caching, and the joint schedule.

Both action experts start from the same noise and follow the same action times
t_s = 1 - s / N. The video stream is denoised along the same times for its first k
steps and then stops at (x_v, t_k): at step k its per-layer keys/values are recorded,
and every later action step reads them instead of running a video layer. The VLM
prefix keys/values are recorded at step 0 and reused by every later step.

With the prefix mask the backbones never read the action tokens, so the cached result
equals recomputing everything each step. With the bidirectional mask the cache holds
features computed beside the actions of the recording step: an approximation.
`cache=False` recomputes every backbone at every step (the reference).
The joint schedule denoises video and actions together at every step (k = N).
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
    dev = enc.ego.device
    b = enc.size
    x_a = torch.randn(b, cfg.horizon, cfg.data.pose_dim, generator=g).to(dev)
    has_video = model.video is not None
    has_vlm = model.vlm is not None
    x_v, t_v = None, 1.0
    if has_video:
        x0 = enc.x0_video
        eps = torch.randn(x0.shape, generator=g).to(dev)
        x_v = torch.cat([x0[:, :, :1], eps[:, :, 1:]], dim=2)
    head = HEADS[cfg.variant]
    streams = STREAMS[cfg.variant]
    grid = time_grid(n)
    video_cache: VideoKV | None = None
    prefix_cache: PrefixKV | None = None
    with torch.no_grad():
        for s in range(n):
            t, t_next = grid[s], grid[s + 1]
            rec_v = VideoKV() if cache and has_video and s == k else None
            rec_p = PrefixKV() if cache and has_vlm and s == 0 else None
            out = model.forward_pass(
                enc, x_a, torch.full((b,), t, device=dev),
                x_v=x_v, t_v=torch.full((b,), t_v, device=dev),
                video_cache=video_cache if cache and s > k else None,
                prefix_cache=prefix_cache if cache and s > 0 else None,
                record_video=rec_v, record_prefix=rec_p, streams=streams,
                want_video=has_video and s < k,
            )
            video_cache = rec_v if rec_v is not None else video_cache
            prefix_cache = rec_p if rec_p is not None else prefix_cache
            x_a = euler_step(x_a, out[head], t, t_next)
            if has_video and s < k:
                stepped = euler_step(x_v, out["video_v"], t, t_next)
                x_v = torch.cat([x_v[:, :, :1], stepped[:, :, 1:]], dim=2)
                t_v = t_next
    return {"trajectory": model.denormalize_actions(x_a), "actions": x_a, "video_latents": x_v,
            "video_t": t_v, "video_steps": k, "action_steps": n}
