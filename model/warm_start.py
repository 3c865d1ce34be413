"""Warm starts: a frame's action denoising begun from the previous frame's plan.

Every frame's plan otherwise starts from fresh noise, so consecutive plans disagree more
than the driving does (NAVSIM v2's extended comfort, EC, scores exactly that).  A warm
start moves the plan of the frame one waypoint interval earlier into the current ego
frame, shifts it one waypoint on in time (the pose past its horizon continues its last
step), re-noises it to an intermediate flow time and runs only the remaining steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class WarmStart:
    """What the sampler needs: per row, the plan to start from (waypoints in the current
    rear-axle frame, or anything where `mask` is False) and how many of the action steps
    to run from it."""

    plan: torch.Tensor  # [B, H, 3] x, y, heading
    mask: torch.Tensor  # [B] bool: the row has a previous plan
    steps: int  # 1 .. action_steps - 1


def shift_plan(previous: torch.Tensor, previous_pose: torch.Tensor) -> torch.Tensor:
    """The previous frame's plan [B, H, 3] (its own rear-axle frame) seen from the current
    frame, one waypoint later: waypoint j is the previous plan's j + 1; the last extends
    the previous plan's last step.  `previous_pose` [B, 3] is the previous frame's ego
    pose (x, y, heading) in the current frame: the last row of the current `ego_history`."""
    x0, y0, h0 = previous_pose.unbind(-1)
    c, s = torch.cos(h0)[:, None], torch.sin(h0)[:, None]
    px, py, ph = previous.unbind(-1)
    moved = torch.stack([x0[:, None] + c * px - s * py, y0[:, None] + s * px + c * py, ph + h0[:, None]], dim=-1)
    tail = moved[:, -1:] + (moved[:, -1:] - moved[:, -2:-1])
    return torch.cat([moved[:, 1:], tail], dim=1)
