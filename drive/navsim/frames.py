"""NAVSIM frame dicts checked and typed (the keys NAVSIM itself reads; docs/navsim.md).

`parse_log(obj, path)` turns the list of frame dicts of one log pickle into `Frame`s or
raises NavsimError naming the file, the frame (index and token) and the key.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drive.navsim.source import NavsimError

CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
# Our camera names (docs/logs.md): the three the model sees first, then the rest.
CAMERA_NAMES = {
    "CAM_F0": "front",
    "CAM_L0": "left",
    "CAM_R0": "right",
    "CAM_L1": "left_side",
    "CAM_L2": "left_rear",
    "CAM_R1": "right_side",
    "CAM_R2": "right_rear",
    "CAM_B0": "back",
}
# The one-hot `driving_command` order (left, forward, right, unknown) -> our commands.
COMMANDS = ("left", "straight", "right", "unknown")
# nuPlan box categories -> ours (the same names); `ego` (accepted by NAVSIM) is not an agent.
CATEGORIES = {
    name: name
    for name in ("vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object")
}
NOT_AN_AGENT = ("ego",)
MAP_LOCATIONS = ("sg-one-north", "us-ma-boston", "us-nv-las-vegas-strip", "us-pa-pittsburgh-hazelwood")


@dataclass(frozen=True)
class Camera:
    data_path: str
    rotation: np.ndarray  # [3, 3] camera -> ego
    translation: np.ndarray  # [3]
    intrinsic: np.ndarray  # [3, 3]
    distortion: np.ndarray  # [5] k1, k2, p1, p2, k3


@dataclass(frozen=True)
class Frame:
    index: int
    token: str
    timestamp_us: int
    log_name: str
    map_location: str
    translation: np.ndarray  # [3] rear axle in global UTM
    rotation_wxyz: np.ndarray  # [4]
    dynamic_state: np.ndarray  # [4] vx, vy, ax, ay in the ego frame
    command: str
    roadblock_ids: tuple[str, ...]
    traffic_lights: tuple[tuple[str, bool], ...]
    cameras: dict[str, Camera]
    boxes: np.ndarray  # [N, 7] x, y, z, l, w, h, heading in the ego frame (heading unwrapped)
    categories: tuple[str, ...]
    velocities: np.ndarray  # [N, 3] ego frame
    track_tokens: tuple[str, ...]
    has_annotations: bool
    yaw_rate: float | None  # from can_bus when present

    @property
    def timestamp_ns(self) -> int:
        return self.timestamp_us * 1000

    @property
    def yaw(self) -> float:
        w, x, y, z = (float(v) for v in self.rotation_wxyz)
        return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


# A camera's calibration arrays, in `Camera`'s field order after data_path.
CAMERA_ARRAYS = (
    ("sensor2lidar_rotation", (3, 3)),
    ("sensor2lidar_translation", (3,)),
    ("cam_intrinsic", (3, 3)),
    ("distortion", (None,)),
)


class _Check:
    """Key access with one-line errors: `path: frame I (token T): key K: ...`."""

    def __init__(self, path: Path, index: int, frame: dict) -> None:
        self.path, self.index, self.frame = path, index, frame
        token = frame.get("token") if isinstance(frame, dict) else None
        self.where = f"{path}: frame {index}" + (f" (token {token})" if isinstance(token, str) else "")

    def fail(self, key: str, what: str) -> NavsimError:
        return NavsimError(f"{self.where}: key {key!r}: {what}")

    def has(self, key: str, container: dict | None = None, name: str | None = None):
        d = self.frame if container is None else container
        if key not in d:
            raise self.fail(name or key, "missing")
        return d[key]

    def string(self, key: str, container: dict | None = None, name: str | None = None) -> str:
        value = self.has(key, container, name)
        if not isinstance(value, str) or not value:
            raise self.fail(name or key, f"expected a non-empty str, got {type(value).__name__}")
        return value

    def array(
        self, key: str, shape: tuple, container: dict | None = None, name: str | None = None, dtype=np.float64
    ) -> np.ndarray:
        return self.arrays([(key, shape, container, name)], dtype)[0]

    def arrays(self, items: list[tuple], dtype=np.float64) -> list[np.ndarray]:
        """`array` for each (key, shape, container, name), the finiteness of all of them
        checked in one pass (a frame holds dozens of tiny arrays); the first failing key,
        in order, is the one named."""
        out = [self._numeric(key, shape, container, name, dtype) for key, shape, container, name in items]
        if not np.isfinite(np.concatenate([a.ravel() for a in out])).all():
            for (key, _, _, name), a in zip(items, out):
                if not np.isfinite(a).all():
                    raise self.fail(name or key, "holds a non-finite value")
        return out

    def _numeric(self, key: str, shape: tuple, container: dict | None, name: str | None, dtype) -> np.ndarray:
        value = self.has(key, container, name)
        if isinstance(value, (list, tuple)):
            value = np.asarray(value)
        if not isinstance(value, np.ndarray) or value.dtype.kind not in "fiub":
            raise self.fail(
                name or key,
                f"expected a numeric array of shape {shape}, got {type(value).__name__}"
                + (f" of {value.dtype}" if isinstance(value, np.ndarray) else ""),
            )
        got = value.shape
        if len(got) != len(shape) or not all(s is None or s == v for s, v in zip(shape, got)):
            raise self.fail(name or key, f"expected shape {shape}, got {tuple(got)}")
        return np.asarray(value, dtype=dtype)


def _parse_frame(path: Path, index: int, frame) -> Frame:
    if not isinstance(frame, dict):
        raise NavsimError(f"{path}: frame {index}: expected a dict, got {type(frame).__name__}")
    c = _Check(path, index, frame)
    token = c.string("token")
    stamp = c.has("timestamp")
    if isinstance(stamp, (bool, np.bool_)) or not isinstance(stamp, (int, np.integer)):
        raise c.fail("timestamp", f"expected int microseconds, got {type(stamp).__name__}")
    location = c.string("map_location")
    if location not in MAP_LOCATIONS:
        raise c.fail("map_location", f"unknown map location {location!r}; expected one of {list(MAP_LOCATIONS)}")
    command_vec = c.array("driving_command", (4,))
    if not (set(np.unique(command_vec)) <= {0.0, 1.0}) or command_vec.sum() != 1:
        raise c.fail("driving_command", f"expected a one-hot of 4, got {command_vec.tolist()}")
    roadblocks = c.has("roadblock_ids")
    if not isinstance(roadblocks, (list, tuple)) or not all(isinstance(r, str) and r for r in roadblocks):
        raise c.fail("roadblock_ids", "expected a list of non-empty str")
    lights_raw = c.has("traffic_lights")
    if not isinstance(lights_raw, (list, tuple)):
        raise c.fail(
            "traffic_lights", f"expected a list of (lane_connector_id, is_red), got {type(lights_raw).__name__}"
        )
    lights = []
    for item in lights_raw:
        ok = (
            isinstance(item, (tuple, list))
            and len(item) == 2
            and isinstance(item[0], (int, np.integer))
            and not isinstance(item[0], (bool, np.bool_))
            and isinstance(item[1], (bool, np.bool_))
        )
        if not ok:
            raise c.fail("traffic_lights", f"expected (int lane_connector_id, bool is_red), got {item!r}")
        lights.append((str(int(item[0])), bool(item[1])))
    cams = c.has("cams")
    if not isinstance(cams, dict):
        raise c.fail("cams", f"expected a dict of 8 cameras, got {type(cams).__name__}")
    paths, items = {}, []
    for cam in CAMERAS:
        entry = c.has(cam, cams, f"cams.{cam}")
        if not isinstance(entry, dict):
            raise c.fail(f"cams.{cam}", f"expected a dict, got {type(entry).__name__}")
        paths[cam] = c.string("data_path", entry, f"cams.{cam}.data_path")
        items += [(key, shape, entry, f"cams.{cam}.{key}") for key, shape in CAMERA_ARRAYS]
    arrays = iter(c.arrays(items))
    cameras = {cam: Camera(paths[cam], *(next(arrays) for _ in CAMERA_ARRAYS)) for cam in CAMERAS}
    c.string("lidar_path")
    dyn = c.array("ego_dynamic_state", (4,))
    boxes, names, vel, tracks, has_anns = np.zeros((0, 7)), (), np.zeros((0, 3)), (), "anns" in frame
    if has_anns:
        anns = c.has("anns")
        if not isinstance(anns, dict):
            raise c.fail("anns", f"expected a dict, got {type(anns).__name__}")
        boxes = c.array("gt_boxes", (None, 7), anns, "anns.gt_boxes")
        n = len(boxes)
        vel = c.array("gt_velocity_3d", (n, 3), anns, "anns.gt_velocity_3d") if n else np.zeros((0, 3))
        raw_names = c.has("gt_names", anns, "anns.gt_names")
        raw_tracks = c.has("track_tokens", anns, "anns.track_tokens")
        instances = c.has("instance_tokens", anns, "anns.instance_tokens")
        names = tuple(str(x) for x in np.asarray(raw_names).reshape(-1)) if len(np.asarray(raw_names)) else ()
        tracks = tuple(raw_tracks)
        if len(names) != n or len(tracks) != n or len(instances) != n:
            raise c.fail(
                "anns",
                f"gt_boxes has {n} rows but gt_names {len(names)}, track_tokens {len(tracks)}, "
                f"instance_tokens {len(instances)}",
            )
        for name in names:
            if name not in CATEGORIES and name not in NOT_AN_AGENT:
                raise c.fail("anns.gt_names", f"unknown category {name!r}; expected one of {sorted(CATEGORIES)}")
        for t in tracks:
            if not isinstance(t, str) or not t:
                raise c.fail("anns.track_tokens", f"expected non-empty str tokens, got {t!r}")
    yaw_rate = None
    if "can_bus" in frame:
        yaw_rate = float(c.array("can_bus", (18,))[15])
    return Frame(
        index=index,
        token=token,
        timestamp_us=int(stamp),
        log_name=c.string("log_name"),
        map_location=location,
        translation=c.array("ego2global_translation", (3,)),
        rotation_wxyz=c.array("ego2global_rotation", (4,)),
        dynamic_state=dyn,
        command=COMMANDS[int(np.argmax(command_vec))],
        roadblock_ids=tuple(roadblocks),
        traffic_lights=tuple(lights),
        cameras=cameras,
        boxes=boxes,
        categories=names,
        velocities=vel,
        track_tokens=tracks,
        has_annotations=has_anns,
        yaw_rate=yaw_rate,
    )


def parse_log(obj, path: Path) -> list[Frame]:
    """The frames of one log pickle, in time order, checked (NavsimError otherwise)."""
    if not isinstance(obj, list) or not obj:
        raise NavsimError(
            f"{path}: expected a non-empty list of frame dicts, got {type(obj).__name__}"
            + (" (empty)" if isinstance(obj, list) else "")
        )
    frames = [_parse_frame(path, i, f) for i, f in enumerate(obj)]
    first = frames[0]
    for f in frames[1:]:
        if f.log_name != first.log_name or f.map_location != first.map_location:
            which = "log_name" if f.log_name != first.log_name else "map_location"
            raise NavsimError(
                f"{path}: frame {f.index} (token {f.token}): key {which!r}: "
                f"{getattr(f, which)!r} differs from frame 0's {getattr(first, which)!r}"
            )
    for a, b in zip(frames, frames[1:]):
        if b.timestamp_us <= a.timestamp_us:
            raise NavsimError(
                f"{path}: frame {b.index} (token {b.token}): key 'timestamp': "
                f"{b.timestamp_us} us is not after frame {a.index}'s {a.timestamp_us} us"
            )
    seen: dict[str, int] = {}
    for f in frames:
        if f.token in seen:
            raise NavsimError(f"{path}: frame {f.index}: key 'token': {f.token} repeats frame {seen[f.token]}")
        seen[f.token] = f.index
    if path.stem != first.log_name:
        raise NavsimError(f"{path}: frame 0: key 'log_name': {first.log_name!r} differs from the file name")
    return frames
