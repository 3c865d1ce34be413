"""One scene -> the arrays of one cached sample (everything but the latents), and its clip.

The clip is the front camera at t0 followed by the F future front frames (2 Hz), decoded
and resized for the VAE; `images` are the current views for the VLM.  Nothing here
touches the VAE, so decoding can be timed (and tested) on its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from base.errors import UserError
from base.sample import FUTURE_STEPS, HISTORY_STEPS, SampleContract
from drive.cache.frames import decode_resized
from drive.logs.scenes import Scene


@dataclass
class DecodedScene:
    """A scene's pixels and small arrays, ready for encoding and writing."""

    clip: np.ndarray  # [F+1, H, W, 3] uint8 RGB, front camera
    arrays: dict[str, np.ndarray]  # images, instruction, ego_history, ego_status, target


def _where(scene: Scene, source: str, camera: str, offset: str) -> str:
    return f"{source}: scene {scene.token} camera {camera} at log time {scene.timestamp_ns} ns{offset}"


def decode_scene(scene: Scene, layout: SampleContract, source: str) -> DecodedScene:
    """Decode and resize what the sample needs; UserError naming log, camera and time."""
    if "front" not in scene.images:
        raise UserError(f"{source}: scene {scene.token} at log time {scene.timestamp_ns} ns has no front camera")
    if len(scene.future_front) < layout.future_frames:
        raise UserError(
            f"{source}: scene {scene.token} at log time {scene.timestamp_ns} ns has "
            f"{len(scene.future_front)} future front frames, the layout needs {layout.future_frames}"
        )
    frames = [decode_resized(scene.images["front"], layout.frame_hw, _where(scene, source, "front", ""))]
    for k, jpeg in enumerate(scene.future_front[: layout.future_frames]):
        frames.append(
            decode_resized(jpeg, layout.frame_hw, _where(scene, source, "front", f" + {0.5 * (k + 1):.1f} s"))
        )
    views = []
    for view in layout.views:
        if view not in scene.images:
            raise UserError(
                f"{source}: scene {scene.token} at log time {scene.timestamp_ns} ns has no "
                f"{view} camera (the {layout.name} layout stores {list(layout.views)})"
            )
        img = decode_resized(scene.images[view], layout.image_hw, _where(scene, source, view, ""))
        views.append(img.transpose(2, 0, 1))
    arrays = {
        "images": np.ascontiguousarray(np.stack(views)),
        "instruction": np.asarray(scene.instruction_bytes(), dtype=np.uint8),
        "ego_history": _checked(scene.ego_history, (HISTORY_STEPS, 3), "ego_history", scene, source),
        "ego_status": _checked(scene.ego_status, (8,), "ego_status", scene, source),
        "target": _checked(scene.target, (FUTURE_STEPS, 3), "target", scene, source),
    }
    return DecodedScene(np.stack(frames), arrays)


def _checked(value, shape: tuple[int, ...], key: str, scene: Scene, source: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float32)
    if arr.shape != shape or not np.isfinite(arr).all():
        raise UserError(
            f"{source}: scene {scene.token} at log time {scene.timestamp_ns} ns: {key} "
            f"has shape {list(arr.shape)} (expected {list(shape)}) or non-finite values"
        )
    return arr
