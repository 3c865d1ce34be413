"""The MCAP driving-log contract and its reader (docs/logs.md is the prose version).

Foxglove schemas (`foxglove.CompressedImage`, `foxglove.CameraCalibration`,
`foxglove.FrameTransform`, `foxglove.SceneUpdate`) are accepted in protobuf or JSON
message encoding, whoever wrote the file; the project's own messages are JSON with a
jsonschema (drive/logs/schemas.py).  `open_log` reads a file in one streaming pass, checks the
contract and raises `LogError` - one line naming file, topic and log time - on bad input.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import NamedTuple

import numpy as np

from base.errors import UserError
from drive.logs.vehicle import EGO, VehicleParams

# ------------------------------------------------------------------------ the contract
CAMERA_ORDER = ("front", "left", "right")
TF_TOPIC = "/tf"
DYNAMICS_TOPIC = "/ego/dynamics"
COMMAND_TOPIC = "/ego/command"
AGENTS_TOPIC = "/markers/agents"
LIGHTS_TOPIC = "/traffic_lights"
MAP_TOPIC = "/map"
ROUTE_TOPIC = "/route"
FRAME_TOKEN_TOPIC = "/frame_token"
MAP_FRAME = "map"
EGO_FRAME = "base_link"
LOG_INFO_METADATA = "log-info"
FOXGLOVE_ENCODINGS = ("protobuf", "json")


def image_topic(camera: str) -> str:
    return f"/cam_{camera}/image_rect_compressed"


def calibration_topic(camera: str) -> str:
    return f"/cam_{camera}/camera_info"


def camera_frame(camera: str) -> str:
    return f"cam_{camera}"


# topic -> schema name, for the fixed topics.  Camera topics are added per camera.
FIXED_TOPICS: dict[str, str] = {
    TF_TOPIC: "foxglove.FrameTransform",
    AGENTS_TOPIC: "foxglove.SceneUpdate",
    DYNAMICS_TOPIC: "brainwam.EgoDynamics",
    COMMAND_TOPIC: "brainwam.DrivingCommand",
    LIGHTS_TOPIC: "brainwam.TrafficLightStates",
    MAP_TOPIC: "brainwam.Map",
    ROUTE_TOPIC: "brainwam.Route",
}
# Topics a log may leave out.
OPTIONAL_TOPICS: dict[str, str] = {
    FRAME_TOKEN_TOPIC: "brainwam.FrameToken",
}
IMAGE_SCHEMA = "foxglove.CompressedImage"
CALIBRATION_SCHEMA = "foxglove.CameraCalibration"

# The `category` of an agent entity.  The scorer has the same list
# (drive.pdm.inputs.CATEGORIES; a test keeps the two equal).  The first three move.
CATEGORIES = ("vehicle", "pedestrian", "bicycle", "static", "traffic_cone", "barrier", "czone_sign", "generic_object")
# Frames an agent entity's pose may be given in: `base_link` is the ego rear axle at the
# message's log time.
ENTITY_FRAMES = (MAP_FRAME, EGO_FRAME)
# Keys of the `log-info` metadata's `vehicle` JSON; `length` is derived and, when given,
# must equal rear_axle_to_front + rear_axle_to_rear.
VEHICLE_KEYS = tuple(f.name for f in fields(VehicleParams)) + ("length",)
LENGTH_TOLERANCE_M = 1e-3

# A stream whose consecutive messages are further apart than this many times its median
# period has a gap (one dropped 2 Hz frame is already a gap).
GAP_FACTOR = 1.5
# A message counts as "at" a time within this (a frame, an agents update, a token).
MATCH_NS = 60_000_000


class LogError(UserError):
    """A log that breaks the contract."""


class Gap(NamedTuple):
    """Two consecutive messages of a periodic stream further apart than GAP_FACTOR x its
    median period: the stream says nothing between start_ns and end_ns (log time)."""

    topic: str  # /tf (the map->base_link poses), an image topic, /ego/dynamics, /markers/agents
    start_ns: int  # the message before the gap
    end_ns: int  # the message after it


def _where(path: Path, topic: str | None, t_rel: float | None) -> str:
    parts = [str(path)]
    if topic is not None:
        parts.append(f"topic {topic}")
    if t_rel is not None:
        parts.append(f"log time {t_rel:.3f} s")
    return ": ".join(parts)


# ------------------------------------------------------------------ decoded containers
@dataclass
class MapData:
    map_id: str
    lanes: dict[str, dict]  # id -> the JSON item, geometry as [n, 2] arrays
    lane_connectors: dict[str, dict]
    intersections: dict[str, np.ndarray]
    drivable_areas: dict[str, np.ndarray]
    crosswalks: dict[str, np.ndarray]
    drivable_area_types: dict[str, str] = field(default_factory=dict)  # id -> DRIVABLE_AREA_TYPES
    roadblock_connectors: dict[str, np.ndarray] = field(default_factory=dict)
    walkways: dict[str, np.ndarray] = field(default_factory=dict)
    stop_lines: dict[str, dict] = field(default_factory=dict)  # id -> {polygon, type}

    def lane_polygon(self, lane_id: str) -> np.ndarray:
        lane = self.lanes.get(lane_id) or self.lane_connectors[lane_id]
        if "polygon" in lane:
            return lane["polygon"]
        return np.concatenate([lane["left_boundary"], lane["right_boundary"][::-1]], axis=0)

    @property
    def roadblocks(self) -> tuple[str, ...]:
        """Drivable areas of type `roadblock`."""
        return tuple(k for k, t in self.drivable_area_types.items() if t == "roadblock")

    def centerline(self, lane_id: str) -> np.ndarray:
        lane = self.lanes.get(lane_id) or self.lane_connectors[lane_id]
        return lane["centerline"]


@dataclass(frozen=True)
class RouteData:
    lane_ids: tuple[str, ...]  # lanes and lane connectors in driving order
    roadblock_ids: tuple[str, ...] = ()  # roadblocks and roadblock connectors; () when not given


@dataclass
class Track:
    category: str
    times: np.ndarray  # [n] int64 ns
    states: np.ndarray  # [n, 8] x, y, heading, length, width, height, vx, vy


@dataclass
class CameraStream:
    name: str
    times: np.ndarray  # [n] int64 ns
    jpegs: list[bytes]
    calibration: dict  # width, height, K, D, R, P, distortion_model
    extrinsic: tuple[np.ndarray, np.ndarray] | None = None  # translation, quaternion xyzw


@dataclass
class LogReader:
    """Everything in one log, decoded and checked.  Times are int64 ns of log time."""

    path: Path
    log_id: str
    info: dict
    vehicle: VehicleParams
    start_ns: int
    end_ns: int
    cameras: dict[str, CameraStream]
    pose_times: np.ndarray  # [n]
    poses: np.ndarray  # [n, 3] x, y, heading of base_link in map
    dyn_times: np.ndarray
    velocity: np.ndarray  # [n, 2]
    acceleration: np.ndarray  # [n, 2]
    yaw_rate: np.ndarray  # [n]
    cmd_times: np.ndarray
    commands: list[str]
    instructions: list[str]
    agent_times: np.ndarray  # log times of the /markers/agents messages
    tracks: dict[str, Track]
    light_times: np.ndarray
    lights: list[dict[str, str]]
    map: MapData
    routes: list[tuple[int, RouteData]]  # (log time, route), in time order; each holds until the next
    frame_tokens: dict[int, str]  # log time -> the source's frame token (/frame_token)
    gaps: list[Gap]  # time gaps of the periodic streams, in topic then time order
    schemas: dict[str, tuple[str, str]] = field(default_factory=dict)  # topic -> (schema, encodings)

    @property
    def route_lane_ids(self) -> tuple[str, ...]:
        """The first route's lane ids (the only route of most logs)."""
        return self.routes[0][1].lane_ids

    @property
    def camera_names(self) -> tuple[str, ...]:
        known = [c for c in CAMERA_ORDER if c in self.cameras]
        return tuple(known + sorted(c for c in self.cameras if c not in CAMERA_ORDER))

    @property
    def front_frames(self) -> np.ndarray:
        return self.cameras["front"].times

    def rel(self, t_ns: int) -> float:
        return (int(t_ns) - self.start_ns) / 1e9

    def error(self, topic: str | None, t_ns: int | None, what: str) -> LogError:
        return LogError(f"{_where(self.path, topic, None if t_ns is None else self.rel(t_ns))}: {what}")


# ---------------------------------------------------------------- foxglove decoding
def _fox_classes():
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    return {
        "foxglove.CompressedImage": CompressedImage,
        "foxglove.CameraCalibration": CameraCalibration,
        "foxglove.FrameTransform": FrameTransform,
        "foxglove.SceneUpdate": SceneUpdate,
    }


def _vec(d, keys) -> np.ndarray:
    d = d or {}
    return np.array([float(d.get(k, 0.0)) for k in keys], dtype=np.float64)


def _decode_image(schema: str, enc: str, data: bytes) -> tuple[str, str, bytes]:
    if enc == "protobuf":
        m = _fox_classes()[schema].FromString(data)
        return m.frame_id, m.format, bytes(m.data)
    d = json.loads(data)
    return d.get("frame_id", ""), d.get("format", ""), base64.b64decode(d.get("data", ""), validate=True)


def _decode_calibration(enc: str, data: bytes) -> dict:
    if enc == "protobuf":
        m = _fox_classes()["foxglove.CameraCalibration"].FromString(data)
        d = {
            "frame_id": m.frame_id,
            "width": m.width,
            "height": m.height,
            "distortion_model": m.distortion_model,
            "D": list(m.D),
            "K": list(m.K),
            "R": list(m.R),
            "P": list(m.P),
        }
    else:
        d = json.loads(data)
    out = {
        "frame_id": str(d.get("frame_id", "")),
        "width": int(d["width"]),
        "height": int(d["height"]),
        "distortion_model": str(d.get("distortion_model", "")),
        "D": np.asarray(d.get("D", []), dtype=np.float64),
        "K": np.asarray(d["K"], dtype=np.float64).reshape(3, 3),
        "R": np.asarray(d.get("R") or np.eye(3).ravel(), dtype=np.float64).reshape(3, 3),
        "P": np.asarray(d.get("P") or np.zeros(12), dtype=np.float64).reshape(3, 4),
    }
    if out["width"] <= 0 or out["height"] <= 0:
        raise ValueError(f"width/height must be positive, got {out['width']}x{out['height']}")
    return out


def _decode_transforms(enc: str, data: bytes) -> tuple[str, str, np.ndarray, np.ndarray]:
    if enc == "protobuf":
        m = _fox_classes()["foxglove.FrameTransform"].FromString(data)
        t, q = m.translation, m.rotation
        return (m.parent_frame_id, m.child_frame_id, np.array([t.x, t.y, t.z]), np.array([q.x, q.y, q.z, q.w]))
    d = json.loads(data)
    return (
        d.get("parent_frame_id", ""),
        d.get("child_frame_id", ""),
        _vec(d.get("translation"), "xyz"),
        _vec(d.get("rotation"), "xyzw"),
    )


def _decode_scene_update(enc: str, data: bytes) -> list[tuple[str, str, dict, np.ndarray, np.ndarray, np.ndarray]]:
    """Entities with a cube: (id, frame_id, metadata, position xyz, quaternion xyzw, size xyz)."""
    out = []
    if enc == "protobuf":
        m = _fox_classes()["foxglove.SceneUpdate"].FromString(data)
        for e in m.entities:
            if not e.cubes:
                continue
            c = e.cubes[0]
            p, q, s = c.pose.position, c.pose.orientation, c.size
            out.append(
                (
                    e.id,
                    e.frame_id,
                    {kv.key: kv.value for kv in e.metadata},
                    np.array([p.x, p.y, p.z]),
                    np.array([q.x, q.y, q.z, q.w]),
                    np.array([s.x, s.y, s.z]),
                )
            )
        return out
    d = json.loads(data)
    for e in d.get("entities", []):
        cubes = e.get("cubes") or []
        if not cubes:
            continue
        c = cubes[0]
        pose = c.get("pose") or {}
        meta = {kv["key"]: kv["value"] for kv in e.get("metadata", [])}
        out.append(
            (
                str(e["id"]),
                str(e.get("frame_id", "")),
                meta,
                _vec(pose.get("position"), "xyz"),
                _vec(pose.get("orientation"), "xyzw"),
                _vec(c.get("size"), "xyz"),
            )
        )
    return out


def yaw_of(q: np.ndarray) -> float:
    x, y, z, w = q
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def check_jpeg(data: bytes, decode: bool = True) -> str | None:
    """None if `data` is a decodable JPEG, else why not."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return "not a JPEG (no SOI marker)"
    if data[-2:] != b"\xff\xd9":
        return "truncated JPEG (no EOI marker)"
    if decode:
        import cv2

        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8)
        if img is None:
            return "undecodable JPEG"
    return None


# -------------------------------------------------------------------------- reading
@dataclass
class _Channel:
    schema: str
    schema_encoding: str
    encoding: str
    first_t: int


@dataclass
class _Raw:
    """One topic: its channels (several when a writer split it, e.g. by encoding) and its
    messages (log time, data, message encoding), in time order once read."""

    channels: dict[int, _Channel] = field(default_factory=dict)
    messages: list[tuple[int, bytes, str]] = field(default_factory=list)

    @property
    def schema(self) -> str:
        return next(iter(self.channels.values())).schema

    @property
    def encoding(self) -> str:
        return "+".join(sorted({c.encoding for c in self.channels.values()}))


def _read_raw(path: Path) -> tuple[dict[str, _Raw], dict[str, dict]]:
    """One streaming pass over the file: messages per topic, metadata by name."""
    from mcap import records as R
    from mcap.exceptions import InvalidMagic, McapError
    from mcap.stream_reader import StreamReader

    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise LogError(f"{path}: cannot open log: {exc.strerror or exc}") from None
    schemas: dict[int, R.Schema] = {}
    channels: dict[int, R.Channel] = {}
    topics: dict[str, _Raw] = {}
    metadata: dict[str, dict] = {}
    first_t: int | None = None
    last_t: int | None = None
    footer = False
    with fh:
        try:
            for rec in StreamReader(fh, validate_crcs=True).records:
                if isinstance(rec, R.Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, R.Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, R.Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        at = "" if first_t is None else f": log time {(rec.log_time - first_t) / 1e9:.3f} s"
                        raise LogError(f"{path}{at}: message on unknown channel id {rec.channel_id}")
                    raw = topics.setdefault(ch.topic, _Raw())
                    if ch.id not in raw.channels:
                        sc = schemas.get(ch.schema_id)
                        raw.channels[ch.id] = _Channel(
                            sc.name if sc else "", sc.encoding if sc else "", ch.message_encoding, rec.log_time
                        )
                    raw.messages.append((rec.log_time, rec.data, ch.message_encoding))
                    first_t = rec.log_time if first_t is None else min(first_t, rec.log_time)
                    last_t = rec.log_time if last_t is None else max(last_t, rec.log_time)
                elif isinstance(rec, R.Metadata):
                    metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, R.Footer):
                    footer = True
        except InvalidMagic:
            raise LogError(f"{path}: not an MCAP file (bad magic bytes)") from None
        except (McapError, EOFError, ValueError, OSError, Exception) as exc:
            if isinstance(exc, LogError):
                raise
            if first_t is None:
                if not schemas and not channels:
                    raise LogError(
                        f"{path}: not an MCAP file or truncated before any message ({type(exc).__name__})"
                    ) from None
                raise LogError(
                    f"{path}: truncated or corrupt MCAP before the first message ({type(exc).__name__})"
                ) from None
            t_rel = (last_t - first_t) / 1e9
            raise LogError(
                f"{path}: truncated or corrupt MCAP after log time {t_rel:.3f} s ({type(exc).__name__})"
            ) from None
    if not footer:
        raise LogError(f"{path}: truncated MCAP (no footer)")
    for raw in topics.values():
        # Stable: messages at one log time keep their order in the file.
        raw.messages.sort(key=lambda m: m[0])
    return topics, metadata


def _check_schema(path: Path, topic: str, raw: _Raw, expected: str, t0: int) -> None:
    """Every channel of the topic has the expected schema and an encoding it allows."""
    chans = sorted(raw.channels.values(), key=lambda c: c.first_t)
    names = {c.schema for c in chans}
    if len(names) > 1:
        second = next(c for c in chans if c.schema != chans[0].schema)
        raise LogError(
            f"{_where(path, topic, (second.first_t - t0) / 1e9)}: channels with different schemas {sorted(names)}"
        )
    for ch in chans:
        at = _where(path, topic, (ch.first_t - t0) / 1e9)
        if ch.schema != expected:
            raise LogError(f"{at}: schema {ch.schema!r}, expected {expected!r}")
        if expected.startswith("foxglove."):
            if ch.encoding not in FOXGLOVE_ENCODINGS:
                raise LogError(f"{at}: message encoding {ch.encoding!r}, expected one of {list(FOXGLOVE_ENCODINGS)}")
        elif ch.encoding != "json":
            raise LogError(f"{at}: message encoding {ch.encoding!r}, expected 'json'")


def _increasing(path: Path, topic: str, times: np.ndarray, t0: int) -> None:
    d = np.diff(times)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0))
        raise LogError(f"{_where(path, topic, (times[i + 1] - t0) / 1e9)}: repeated timestamp")


def _find_gaps(path: Path, topic: str, times: np.ndarray, t0: int, label: str | None = None) -> list[Gap]:
    """Gaps of a periodic stream; repeated timestamps are an error (`label` names the stream there)."""
    _increasing(path, label or topic, times, t0)
    if len(times) < 3:
        return []
    d = np.diff(times)
    period = float(np.median(d))
    return [Gap(topic, int(times[i]), int(times[i + 1])) for i in np.nonzero(d > GAP_FACTOR * period)[0]]


def _json_messages(path: Path, topic: str, raw: _Raw, t0: int) -> list[tuple[int, dict]]:
    from drive.logs.schemas import validator

    v = validator(raw.schema)
    out = []
    for t, data, _ in raw.messages:
        try:
            obj = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            why = exc.msg if hasattr(exc, "msg") else exc
            raise LogError(f"{_where(path, topic, (t - t0) / 1e9)}: invalid JSON ({why})") from None
        err = next(iter(v.iter_errors(obj)), None)
        if err is not None:
            loc = "/".join(str(p) for p in err.absolute_path) or "(root)"
            msg = err.message if len(err.message) < 120 else err.message[:117] + "..."
            raise LogError(f"{_where(path, topic, (t - t0) / 1e9)}: {raw.schema} at {loc}: {msg}")
        out.append((t, obj))
    return out


def _parse_map(path: Path, obj: dict, t_rel: float) -> MapData:
    at = _where(path, MAP_TOPIC, t_rel)

    def arr(points):
        return np.asarray(points, dtype=np.float64).reshape(-1, 2)

    def by_id(key: str) -> dict[str, dict]:
        out: dict[str, dict] = {}
        for item in obj.get(key, []):
            if item["id"] in out:
                raise LogError(f"{at}: {key} id {item['id']!r} appears twice")
            out[item["id"]] = item
        return out

    geometry = ("centerline", "left_boundary", "right_boundary", "polygon")
    lanes = {k: {**v, **{g: arr(v[g]) for g in geometry if g in v}} for k, v in by_id("lanes").items()}
    conns = {k: {**v, **{g: arr(v[g]) for g in geometry if g in v}} for k, v in by_id("lane_connectors").items()}
    both = sorted(set(lanes) & set(conns))
    if both:
        # a route names lanes and connectors in one list, so their ids must not collide
        raise LogError(f"{at}: id {both[0]!r} is both a lane and a lane connector")
    for c in conns.values():
        for key in ("incoming_lane", "outgoing_lane"):
            if c[key] not in lanes:
                raise LogError(f"{at}: lane connector {c['id']} names unknown {key} {c[key]!r}")
    areas = by_id("drivable_areas")
    return MapData(
        map_id=obj["map_id"],
        lanes=lanes,
        lane_connectors=conns,
        intersections={k: arr(e["polygon"]) for k, e in by_id("intersections").items()},
        drivable_areas={k: arr(e["polygon"]) for k, e in areas.items()},
        crosswalks={k: arr(e["polygon"]) for k, e in by_id("crosswalks").items()},
        drivable_area_types={k: e.get("type", "generic") for k, e in areas.items()},
        roadblock_connectors={k: arr(e["polygon"]) for k, e in by_id("roadblock_connectors").items()},
        walkways={k: arr(e["polygon"]) for k, e in by_id("walkways").items()},
        stop_lines={k: {"polygon": arr(e["polygon"]), "type": e["type"]} for k, e in by_id("stop_lines").items()},
    )


def _parse_routes(path: Path, msgs: list[tuple[int, dict]], map_data: MapData, t0: int) -> list[tuple[int, RouteData]]:
    _increasing(path, ROUTE_TOPIC, np.asarray([t for t, _ in msgs], dtype=np.int64), t0)
    blocks = set(map_data.roadblocks) | set(map_data.roadblock_connectors)
    routes = []
    for t, obj in msgs:
        at = _where(path, ROUTE_TOPIC, (t - t0) / 1e9)
        for lane_id in obj["lane_ids"]:
            if lane_id not in map_data.lanes and lane_id not in map_data.lane_connectors:
                raise LogError(f"{at}: route lane {lane_id!r} not in the map")
        for block in obj.get("roadblock_ids", []):
            if block not in blocks:
                raise LogError(
                    f"{at}: route roadblock {block!r} is neither a drivable area of type "
                    f"roadblock nor a roadblock connector of the map"
                )
        routes.append((int(t), RouteData(tuple(obj["lane_ids"]), tuple(obj.get("roadblock_ids", ())))))
    return routes


def _parse_frame_tokens(path: Path, msgs: list[tuple[int, dict]], t0: int) -> dict[int, str]:
    _increasing(path, FRAME_TOKEN_TOPIC, np.asarray([t for t, _ in msgs], dtype=np.int64), t0)
    seen: dict[str, int] = {}
    for t, obj in msgs:
        token = obj["token"]
        if token in seen:
            raise LogError(
                f"{_where(path, FRAME_TOKEN_TOPIC, (t - t0) / 1e9)}: token {token!r} repeats the "
                f"token at log time {(seen[token] - t0) / 1e9:.3f} s"
            )
        seen[token] = int(t)
    return {t: token for token, t in seen.items()}


def _parse_vehicle(path: Path, text: str) -> VehicleParams:
    at = f"{path}: metadata {LOG_INFO_METADATA}.vehicle"
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise LogError(f"{at}: invalid JSON ({exc.msg})") from None
    if not isinstance(obj, dict):
        raise LogError(f"{at}: must be a JSON object, got {type(obj).__name__}")
    unknown = sorted(set(obj) - set(VEHICLE_KEYS))
    if unknown:
        raise LogError(f"{at}: unknown key {unknown[0]!r}; the keys are {list(VEHICLE_KEYS)}")
    for key, value in obj.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise LogError(f"{at}: {key} must be a number, got {value!r}")
    try:
        vehicle = VehicleParams.from_json(obj)
    except UserError as exc:
        raise LogError(f"{at}: {exc}") from None
    if "length" in obj and abs(float(obj["length"]) - vehicle.length) > LENGTH_TOLERANCE_M:
        raise LogError(
            f"{at}: length {obj['length']} is not rear_axle_to_front + rear_axle_to_rear = {vehicle.length:.3f}"
        )
    return vehicle


class _EgoPoses:
    """The ego pose at any log time within the pose stream, for entities in base_link."""

    def __init__(self, times: np.ndarray, poses: np.ndarray) -> None:
        self.times, self.poses = times, poses
        self.rel = (times - times[0]).astype(np.float64)  # ns from the first pose: exact in float64
        self.heading = np.unwrap(poses[:, 2])

    def at(self, t: int) -> np.ndarray | None:
        if not (self.times[0] - MATCH_NS <= t <= self.times[-1] + MATCH_NS):
            return None
        q = float(t - self.times[0])
        return np.array(
            [
                np.interp(q, self.rel, self.poses[:, 0]),
                np.interp(q, self.rel, self.poses[:, 1]),
                np.interp(q, self.rel, self.heading),
            ]
        )


def _agent_row(where: str, eid: str, frame_id: str, meta: dict, pos, quat, size, ego: np.ndarray | None) -> list[float]:
    """x, y, heading, length, width, height, vx, vy in the map frame."""
    if frame_id not in ENTITY_FRAMES:
        raise LogError(f"{where}: agent {eid!r} has frame_id {frame_id!r}, expected one of {list(ENTITY_FRAMES)}")
    try:
        vx, vy = float(meta.get("vx", 0.0)), float(meta.get("vy", 0.0))
    except ValueError:
        vx = vy = float("nan")
    if not (np.isfinite(vx) and np.isfinite(vy)):
        raise LogError(
            f"{where}: agent {eid!r} has vx, vy {meta.get('vx')!r}, {meta.get('vy')!r}, expected finite numbers"
        )
    x, y, heading = float(pos[0]), float(pos[1]), yaw_of(quat)
    if frame_id == EGO_FRAME:
        if ego is None:
            raise LogError(
                f"{where}: agent {eid!r} is in {EGO_FRAME} but no ego pose is within "
                f"{MATCH_NS / 1e6:.0f} ms of the message"
            )
        c, s = np.cos(ego[2]), np.sin(ego[2])
        x, y = ego[0] + c * x - s * y, ego[1] + s * x + c * y
        heading = float(np.arctan2(np.sin(heading + ego[2]), np.cos(heading + ego[2])))
        vx, vy = c * vx - s * vy, s * vx + c * vy
    return [x, y, heading, size[0], size[1], size[2], vx, vy]


def open_log(path: str | Path, *, validate_images: bool = True) -> LogReader:
    """Read and check one log.  Raises LogError (one line: file, topic, log time)."""
    path = Path(path)
    topics, metadata = _read_raw(path)
    if not topics:
        raise LogError(f"{path}: log has no messages")
    t0 = min(raw.messages[0][0] for raw in topics.values())
    t_end = max(raw.messages[-1][0] for raw in topics.values())

    def rel(t: int) -> float:
        return (t - t0) / 1e9

    def decode_error(topic: str, t: int, enc: str, exc: Exception) -> LogError:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return LogError(f"{_where(path, topic, rel(t))}: cannot decode {topics[topic].schema} ({enc}): {text}")

    # --- required topics and their schemas
    camera_names = sorted(
        t[len("/cam_") : -len("/image_rect_compressed")]
        for t in topics
        if t.startswith("/cam_") and t.endswith("/image_rect_compressed")
    )
    if "front" not in camera_names:
        raise LogError(f"{_where(path, image_topic('front'), None)}: required topic missing")
    required = dict(FIXED_TOPICS)
    for cam in camera_names:
        required[image_topic(cam)] = IMAGE_SCHEMA
        required[calibration_topic(cam)] = CALIBRATION_SCHEMA
    for topic in required:
        if topic not in topics:
            raise LogError(f"{_where(path, topic, None)}: required topic missing")
    expected = {**required, **{t: s for t, s in OPTIONAL_TOPICS.items() if t in topics}}
    for topic, schema in expected.items():
        _check_schema(path, topic, topics[topic], schema, t0)
    gaps: list[Gap] = []

    # --- ego pose and camera extrinsics from /tf
    pose_t, poses, extrinsics = [], [], {}
    for t, data, enc in topics[TF_TOPIC].messages:
        try:
            parent, child, trans, quat = _decode_transforms(enc, data)
        except Exception as exc:  # protobuf DecodeError, JSON errors, missing keys
            raise decode_error(TF_TOPIC, t, enc, exc) from None
        if parent == MAP_FRAME and child == EGO_FRAME:
            pose_t.append(t)
            poses.append((trans[0], trans[1], yaw_of(quat)))
        elif parent == EGO_FRAME:
            extrinsics[child] = (trans, quat)
    if len(pose_t) < 2:
        raise LogError(f"{_where(path, TF_TOPIC, None)}: no {MAP_FRAME}->{EGO_FRAME} transforms")
    pose_times = np.asarray(pose_t, dtype=np.int64)
    poses_a = np.asarray(poses, dtype=np.float64)
    gaps += _find_gaps(path, TF_TOPIC, pose_times, t0, label=f"{TF_TOPIC} ({MAP_FRAME}->{EGO_FRAME})")

    # --- cameras
    cameras: dict[str, CameraStream] = {}
    for cam in camera_names:
        topic = image_topic(cam)
        times, jpegs = [], []
        for t, data, enc in topics[topic].messages:
            try:
                frame_id, fmt, jpeg = _decode_image(IMAGE_SCHEMA, enc, data)
            except Exception as exc:
                raise decode_error(topic, t, enc, exc) from None
            if fmt.lower() not in ("jpeg", "jpg"):
                raise LogError(f"{_where(path, topic, rel(t))}: image format {fmt!r}, expected 'jpeg'")
            why = check_jpeg(jpeg, decode=validate_images)
            if why is not None:
                raise LogError(f"{_where(path, topic, rel(t))}: {why}")
            times.append(t)
            jpegs.append(jpeg)
        times_a = np.asarray(times, dtype=np.int64)
        gaps += _find_gaps(path, topic, times_a, t0)
        ctopic = calibration_topic(cam)
        t_c, data, enc = topics[ctopic].messages[-1]
        try:
            calib = _decode_calibration(enc, data)
        except Exception as exc:
            raise decode_error(ctopic, t_c, enc, exc) from None
        frame = calib["frame_id"] or camera_frame(cam)
        ext = extrinsics.get(frame)
        if ext is None:
            raise LogError(
                f"{_where(path, ctopic, rel(t_c))}: camera {cam} is in frame {frame!r}, but {TF_TOPIC} "
                f"has no {EGO_FRAME}->{frame} transform"
            )
        cameras[cam] = CameraStream(cam, times_a, jpegs, calib, ext)

    # --- ego dynamics
    msgs = _json_messages(path, DYNAMICS_TOPIC, topics[DYNAMICS_TOPIC], t0)
    dyn_times = np.asarray([t for t, _ in msgs], dtype=np.int64)
    gaps += _find_gaps(path, DYNAMICS_TOPIC, dyn_times, t0)
    velocity = np.asarray([m["velocity"] for _, m in msgs], dtype=np.float64)
    acceleration = np.asarray([m["acceleration"] for _, m in msgs], dtype=np.float64)
    yaw_rate = np.asarray([m.get("yaw_rate", 0.0) for _, m in msgs], dtype=np.float64)

    # --- command + instruction
    msgs = _json_messages(path, COMMAND_TOPIC, topics[COMMAND_TOPIC], t0)
    cmd_times = np.asarray([t for t, _ in msgs], dtype=np.int64)
    commands = [m["command"] for _, m in msgs]
    instructions = [m["instruction"] for _, m in msgs]

    # --- agents
    ego = _EgoPoses(pose_times, poses_a)
    per_track: dict[str, tuple[str, list[int], list[list[float]]]] = {}
    agent_times = []
    for t, data, enc in topics[AGENTS_TOPIC].messages:
        agent_times.append(t)
        try:
            entities = _decode_scene_update(enc, data)
        except Exception as exc:
            raise decode_error(AGENTS_TOPIC, t, enc, exc) from None
        where = _where(path, AGENTS_TOPIC, rel(t))
        ego_t = ego.at(t) if any(e[1] == EGO_FRAME for e in entities) else None
        for eid, frame_id, meta, pos, quat, size in entities:
            cat = meta.get("category")
            if cat is None:
                raise LogError(f"{where}: agent {eid!r} has no category metadata")
            if cat not in CATEGORIES:
                raise LogError(f"{where}: agent {eid!r} has category {cat!r}, expected one of {list(CATEGORIES)}")
            rec = per_track.setdefault(eid, (cat, [], []))
            if rec[0] != cat:
                raise LogError(f"{where}: agent {eid!r} changes category from {rec[0]!r} to {cat!r}")
            rec[1].append(t)
            rec[2].append(_agent_row(where, eid, frame_id, meta, pos, quat, size, ego_t))
    # Several SceneUpdates at one log time are one update (e.g. one per channel or per class);
    # an agent seen twice at one time is still an error below.
    agent_times_a = np.unique(np.asarray(agent_times, dtype=np.int64))
    gaps += _find_gaps(path, AGENTS_TOPIC, agent_times_a, t0)
    tracks = {
        k: Track(cat, np.asarray(ts, dtype=np.int64), np.asarray(st, dtype=np.float64))
        for k, (cat, ts, st) in per_track.items()
    }
    for k, tr in tracks.items():
        if len(tr.times) > 1 and np.any(np.diff(tr.times) <= 0):
            i = int(np.argmax(np.diff(tr.times) <= 0)) + 1
            raise LogError(f"{_where(path, AGENTS_TOPIC, rel(tr.times[i]))}: agent {k!r} appears twice at one time")

    # --- map, routes, traffic lights, frame tokens
    t_map, map_obj = _json_messages(path, MAP_TOPIC, topics[MAP_TOPIC], t0)[0]
    map_data = _parse_map(path, map_obj, rel(t_map))
    routes = _parse_routes(path, _json_messages(path, ROUTE_TOPIC, topics[ROUTE_TOPIC], t0), map_data, t0)
    msgs = _json_messages(path, LIGHTS_TOPIC, topics[LIGHTS_TOPIC], t0)
    light_times = np.asarray([t for t, _ in msgs], dtype=np.int64)
    lights = []
    for t, m in msgs:
        for s in m["states"]:
            if s["lane_connector_id"] not in map_data.lane_connectors:
                raise LogError(
                    f"{_where(path, LIGHTS_TOPIC, rel(t))}: unknown lane connector {s['lane_connector_id']!r}"
                )
        lights.append({s["lane_connector_id"]: s["state"] for s in m["states"]})
    frame_tokens = {}
    if FRAME_TOKEN_TOPIC in topics:
        frame_tokens = _parse_frame_tokens(
            path, _json_messages(path, FRAME_TOKEN_TOPIC, topics[FRAME_TOKEN_TOPIC], t0), t0
        )

    info = metadata.get(LOG_INFO_METADATA, {})
    vehicle = _parse_vehicle(path, info["vehicle"]) if "vehicle" in info else EGO
    return LogReader(
        path=path,
        log_id=info.get("log_id") or path.stem,
        info=info,
        vehicle=vehicle,
        start_ns=int(t0),
        end_ns=int(t_end),
        cameras=cameras,
        pose_times=pose_times,
        poses=poses_a,
        dyn_times=dyn_times,
        velocity=velocity,
        acceleration=acceleration,
        yaw_rate=yaw_rate,
        cmd_times=cmd_times,
        commands=commands,
        instructions=instructions,
        agent_times=agent_times_a,
        tracks=tracks,
        light_times=light_times,
        lights=lights,
        map=map_data,
        routes=routes,
        frame_tokens=frame_tokens,
        gaps=gaps,
        schemas={t: (r.schema, r.encoding) for t, r in topics.items()},
    )
