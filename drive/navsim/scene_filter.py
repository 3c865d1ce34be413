"""NAVSIM scene-filter YAML (navtrain / navtest style), read with yaml.safe_load.

Of its fields the import uses `log_names` (which logs) and `tokens` (which current
frames are scenes).  The window sizes are read and checked against ours: a filter's
tokens are the current frames of its windows, and the import is built for NAVSIM's
one-stage window (`num_history_frames` 4, `num_future_frames` 10: navtrain, navtest,
all_scenes; docs/navsim.md says what our scenes cut from it).  Another window is a
different benchmark split (the two-stage filters' 16 future frames), refused in one
line.  The Hydra keys (`_target_`, `_convert_`) are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from drive.navsim.source import NavsimError

# NAVSIM's one-stage window, the one our scenes are cut against (SceneFilter's defaults).
NUM_HISTORY_FRAMES = 4  # the current frame is the 4th: 1.5 s of history
NUM_FUTURE_FRAMES = 10  # 5 s at 0.5 s; our scenes use the first 4 s (8 poses)

_KNOWN = {
    "_target_",
    "_convert_",
    "num_history_frames",
    "num_future_frames",
    "frame_interval",
    "has_route",
    "max_scenes",
    "log_names",
    "tokens",
    "include_synthetic_scenes",
    "all_mapping",
    "synthetic_scene_tokens",
    "reactive_synthetic_initial_tokens",
    "non_reactive_synthetic_initial_tokens",
}


@dataclass(frozen=True)
class SceneFilter:
    path: Path
    log_names: frozenset[str] | None
    tokens: frozenset[str] | None
    num_history_frames: int
    num_future_frames: int


def read_scene_filter(path: Path) -> SceneFilter:
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text())
    except FileNotFoundError:
        raise NavsimError(f"{path}: scene filter missing") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise NavsimError(f"{path}: not YAML{at} ({getattr(exc, 'problem', None) or exc})") from None
    if not isinstance(data, dict):
        raise NavsimError(f"{path}: expected a mapping of SceneFilter fields, got {type(data).__name__}")
    unknown = sorted(set(data) - _KNOWN)
    if unknown:
        raise NavsimError(f"{path}: unknown scene-filter key {unknown[0]!r}")

    def names(key: str) -> frozenset[str] | None:
        value = data.get(key)
        if value is None:
            return None
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise NavsimError(f"{path}: {key}: expected a list of non-empty strings or null")
        return frozenset(value)

    def count(key: str, default: int) -> int:
        value = data.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise NavsimError(f"{path}: {key}: expected a non-negative int, got {value!r}")
        return value

    if data.get("include_synthetic_scenes"):
        raise NavsimError(f"{path}: include_synthetic_scenes: synthetic (two-stage) scenes are not imported")
    window = {}
    for key, ours in (("num_history_frames", NUM_HISTORY_FRAMES), ("num_future_frames", NUM_FUTURE_FRAMES)):
        window[key] = count(key, ours)
        if window[key] != ours:
            raise NavsimError(
                f"{path}: {key}: {window[key]}, but ours is {ours} (NAVSIM's one-stage window of "
                f"{NUM_HISTORY_FRAMES} history and {NUM_FUTURE_FRAMES} future frames, as in navtrain and navtest)"
            )
    return SceneFilter(
        Path(path), names("log_names"), names("tokens"), window["num_history_frames"], window["num_future_frames"]
    )
