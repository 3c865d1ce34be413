"""NAVSIM scene-filter YAML (navtrain / navtest style), read with yaml.safe_load.

Of its fields the import uses `log_names` (which logs) and `tokens` (which current
frames are scenes); the window sizes are read and checked against what our scenes
need, the Hydra keys (`_target_`, `_convert_`) are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from drive.navsim.source import NavsimError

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
    return SceneFilter(
        Path(path), names("log_names"), names("tokens"), count("num_history_frames", 4), count("num_future_frames", 10)
    )
