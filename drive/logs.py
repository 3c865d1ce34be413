"""The MCAP driving-log contract and its reader (docs/logs.md is the prose version).

Foxglove schemas (`foxglove.CompressedImage`, `foxglove.CameraCalibration`,
`foxglove.FrameTransform`, `foxglove.SceneUpdate`) are accepted in protobuf or JSON
message encoding, whoever wrote the file; the project's own messages are JSON with a
jsonschema (drive/schemas.py).  `open_log` reads a file in one streaming pass, checks the
contract and raises `LogError` - one line naming file, topic and log time - on bad input.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drive.vehicle import EGO, VehicleParams
from pipeline.errors import UserError

# ------------------------------------------------------------------------ the contract
CAMERA_ORDER = ("front", "left", "right")
TF_TOPIC = "/tf"
DYNAMICS_TOPIC = "/ego/dynamics"
COMMAND_TOPIC = "/ego/command"
AGENTS_TOPIC = "/markers/agents"
LIGHTS_TOPIC = "/traffic_lights"
MAP_TOPIC = "/map"
ROUTE_TOPIC = "/route"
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
IMAGE_SCHEMA = "foxglove.CompressedImage"
CALIBRATION_SCHEMA = "foxglove.CameraCalibration"

# A stream whose consecutive messages are further apart than this many times its median
# period has a gap (one dropped 2 Hz frame is already a gap).
GAP_FACTOR = 1.5
PERIODIC_TOPICS = (TF_TOPIC, DYNAMICS_TOPIC, AGENTS_TOPIC)


class LogError(UserError):
    """A log that breaks the contract."""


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
    lanes: dict[str, dict]
    lane_connectors: dict[str, dict]
    intersections: dict[str, np.ndarray]
    drivable_areas: dict[str, np.ndarray]
    crosswalks: dict[str, np.ndarray]

    def lane_polygon(self, lane_id: str) -> np.ndarray:
        lane = self.lanes.get(lane_id) or self.lane_connectors[lane_id]
        return np.concatenate([lane["left_boundary"], lane["right_boundary"][::-1]], axis=0)

    def centerline(self, lane_id: str) -> np.ndarray:
        lane = self.lanes.get(lane_id) or self.lane_connectors[lane_id]
        return lane["centerline"]


@dataclass
class Track:
    category: str
    times: np.ndarray        # [n] int64 ns
    states: np.ndarray       # [n, 8] x, y, heading, length, width, height, vx, vy


@dataclass
class CameraStream:
    name: str
    times: np.ndarray        # [n] int64 ns
    jpegs: list[bytes]
    calibration: dict        # width, height, K, D, R, P, distortion_model
    extrinsic: tuple[np.ndarray, np.ndarray] | None = None   # translation, quaternion xyzw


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
    pose_times: np.ndarray            # [n]
    poses: np.ndarray                 # [n, 3] x, y, heading of base_link in map
    dyn_times: np.ndarray
    velocity: np.ndarray              # [n, 2]
    acceleration: np.ndarray          # [n, 2]
    yaw_rate: np.ndarray              # [n]
    cmd_times: np.ndarray
    commands: list[str]
    instructions: list[str]
    tracks: dict[str, Track]
    light_times: np.ndarray
    lights: list[dict[str, str]]
    map: MapData
    route_lane_ids: tuple[str, ...]
    schemas: dict[str, tuple[str, str]] = field(default_factory=dict)  # topic -> (schema, encoding)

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


def _json_stamp(d) -> int:
    if d is None:
        return 0
    if isinstance(d, (int, float)):
        return int(d)
    return int(d.get("sec", 0)) * 1_000_000_000 + int(d.get("nsec", 0))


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
        d = {"frame_id": m.frame_id, "width": m.width, "height": m.height,
             "distortion_model": m.distortion_model, "D": list(m.D), "K": list(m.K),
             "R": list(m.R), "P": list(m.P)}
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
        return (m.parent_frame_id, m.child_frame_id, np.array([t.x, t.y, t.z]),
                np.array([q.x, q.y, q.z, q.w]))
    d = json.loads(data)
    return (d.get("parent_frame_id", ""), d.get("child_frame_id", ""),
            _vec(d.get("translation"), "xyz"), _vec(d.get("rotation"), "xyzw"))


def _decode_scene_update(enc: str, data: bytes) -> list[tuple[str, dict, np.ndarray, np.ndarray, np.ndarray]]:
    """Entities with a cube: (id, metadata, position xyz, quaternion xyzw, size xyz)."""
    out = []
    if enc == "protobuf":
        m = _fox_classes()["foxglove.SceneUpdate"].FromString(data)
        for e in m.entities:
            if not e.cubes:
                continue
            c = e.cubes[0]
            p, q, s = c.pose.position, c.pose.orientation, c.size
            out.append((e.id, {kv.key: kv.value for kv in e.metadata},
                        np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]),
                        np.array([s.x, s.y, s.z])))
        return out
    d = json.loads(data)
    for e in d.get("entities", []):
        cubes = e.get("cubes") or []
        if not cubes:
            continue
        c = cubes[0]
        pose = c.get("pose") or {}
        meta = {kv["key"]: kv["value"] for kv in e.get("metadata", [])}
        out.append((str(e["id"]), meta, _vec(pose.get("position"), "xyz"),
                    _vec(pose.get("orientation"), "xyzw"), _vec(c.get("size"), "xyz")))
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
class _Raw:
    schema: str
    schema_encoding: str
    encoding: str
    messages: list[tuple[int, bytes]] = field(default_factory=list)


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
                        raise LogError(f"{path}: message on unknown channel id {rec.channel_id}")
                    raw = topics.get(ch.topic)
                    if raw is None:
                        sc = schemas.get(ch.schema_id)
                        raw = _Raw(sc.name if sc else "", sc.encoding if sc else "", ch.message_encoding)
                        topics[ch.topic] = raw
                    raw.messages.append((rec.log_time, rec.data))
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
                    raise LogError(f"{path}: not an MCAP file or truncated before any message "
                                   f"({type(exc).__name__})") from None
                raise LogError(f"{path}: truncated or corrupt MCAP before the first message "
                               f"({type(exc).__name__})") from None
            t_rel = (last_t - first_t) / 1e9
            raise LogError(f"{path}: truncated or corrupt MCAP after log time {t_rel:.3f} s "
                           f"({type(exc).__name__})") from None
    if not footer:
        raise LogError(f"{path}: truncated MCAP (no footer)")
    return topics, metadata


def _check_schema(path: Path, topic: str, raw: _Raw, expected: str, t0: int) -> None:
    t_rel = (raw.messages[0][0] - t0) / 1e9
    if raw.schema != expected:
        raise LogError(f"{_where(path, topic, t_rel)}: schema {raw.schema!r}, expected {expected!r}")
    if expected.startswith("foxglove."):
        if raw.encoding not in FOXGLOVE_ENCODINGS:
            raise LogError(f"{_where(path, topic, t_rel)}: message encoding {raw.encoding!r}, "
                           f"expected one of {list(FOXGLOVE_ENCODINGS)}")
    elif raw.encoding != "json":
        raise LogError(f"{_where(path, topic, t_rel)}: message encoding {raw.encoding!r}, expected 'json'")


def _check_gaps(path: Path, topic: str, times: np.ndarray, t0: int) -> None:
    if len(times) < 3:
        return
    d = np.diff(times)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0))
        raise LogError(f"{_where(path, topic, (times[i + 1] - t0) / 1e9)}: repeated timestamp")
    period = float(np.median(d))
    bad = np.nonzero(d > GAP_FACTOR * period)[0]
    if len(bad):
        i = int(bad[0])
        raise LogError(
            f"{_where(path, topic, (times[i] - t0) / 1e9)}: time gap of {d[i] / 1e9:.3f} s "
            f"(period {period / 1e9:.3f} s)"
        )


def _json_messages(path: Path, topic: str, raw: _Raw, t0: int) -> list[tuple[int, dict]]:
    from drive.schemas import validator

    v = validator(raw.schema)
    out = []
    for t, data in raw.messages:
        try:
            obj = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise LogError(f"{_where(path, topic, (t - t0) / 1e9)}: invalid JSON ({exc.msg if hasattr(exc, 'msg') else exc})") from None
        err = next(iter(v.iter_errors(obj)), None)
        if err is not None:
            loc = "/".join(str(p) for p in err.absolute_path) or "(root)"
            msg = err.message if len(err.message) < 120 else err.message[:117] + "..."
            raise LogError(f"{_where(path, topic, (t - t0) / 1e9)}: {raw.schema} at {loc}: {msg}")
        out.append((t, obj))
    return out


def _parse_map(path: Path, obj: dict, t_rel: float) -> MapData:
    def arr(points):
        return np.asarray(points, dtype=np.float64).reshape(-1, 2)

    lanes, conns = {}, {}
    for lane in obj["lanes"]:
        lanes[lane["id"]] = {**lane, **{k: arr(lane[k]) for k in ("centerline", "left_boundary", "right_boundary")}}
    for c in obj["lane_connectors"]:
        conns[c["id"]] = {**c, **{k: arr(c[k]) for k in ("centerline", "left_boundary", "right_boundary")}}
    for c in conns.values():
        for key in ("incoming_lane", "outgoing_lane"):
            if c[key] not in lanes:
                raise LogError(f"{_where(path, MAP_TOPIC, t_rel)}: lane connector {c['id']} names "
                               f"unknown {key} {c[key]!r}")
    return MapData(
        map_id=obj["map_id"],
        lanes=lanes,
        lane_connectors=conns,
        intersections={e["id"]: arr(e["polygon"]) for e in obj["intersections"]},
        drivable_areas={e["id"]: arr(e["polygon"]) for e in obj["drivable_areas"]},
        crosswalks={e["id"]: arr(e["polygon"]) for e in obj.get("crosswalks", [])},
    )


def open_log(path: str | Path, *, validate_images: bool = True) -> LogReader:
    """Read and check one log.  Raises LogError (one line: file, topic, log time)."""
    path = Path(path)
    topics, metadata = _read_raw(path)
    if not topics:
        raise LogError(f"{path}: log has no messages")
    t0 = min(raw.messages[0][0] for raw in topics.values())
    t_end = max(raw.messages[-1][0] for raw in topics.values())
    for raw in topics.values():
        raw.messages.sort(key=lambda m: m[0])

    def decode_error(topic: str, t: int, exc: Exception) -> LogError:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return LogError(f"{_where(path, topic, (t - t0) / 1e9)}: cannot decode "
                        f"{topics[topic].schema} ({topics[topic].encoding}): {text}")

    # --- required topics and their schemas
    camera_names = sorted(
        t[len("/cam_"): -len("/image_rect_compressed")]
        for t in topics if t.startswith("/cam_") and t.endswith("/image_rect_compressed")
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
    for topic, schema in required.items():
        _check_schema(path, topic, topics[topic], schema, t0)

    # --- ego pose and camera extrinsics from /tf
    raw = topics[TF_TOPIC]
    pose_t, poses, extrinsics = [], [], {}
    for t, data in raw.messages:
        try:
            parent, child, trans, quat = _decode_transforms(raw.encoding, data)
        except Exception as exc:  # protobuf DecodeError, JSON errors, missing keys
            raise decode_error(TF_TOPIC, t, exc) from None
        if parent == MAP_FRAME and child == EGO_FRAME:
            pose_t.append(t)
            poses.append((trans[0], trans[1], yaw_of(quat)))
        elif parent == EGO_FRAME:
            extrinsics[child] = (trans, quat)
    if len(pose_t) < 2:
        raise LogError(f"{_where(path, TF_TOPIC, None)}: no {MAP_FRAME}->{EGO_FRAME} transforms")
    pose_times = np.asarray(pose_t, dtype=np.int64)
    _check_gaps(path, TF_TOPIC + f" ({MAP_FRAME}->{EGO_FRAME})", pose_times, t0)

    # --- cameras
    cameras: dict[str, CameraStream] = {}
    for cam in camera_names:
        topic = image_topic(cam)
        raw = topics[topic]
        times, jpegs = [], []
        for t, data in raw.messages:
            try:
                frame_id, fmt, jpeg = _decode_image(IMAGE_SCHEMA, raw.encoding, data)
            except Exception as exc:
                raise decode_error(topic, t, exc) from None
            if fmt.lower() not in ("jpeg", "jpg"):
                raise LogError(f"{_where(path, topic, (t - t0) / 1e9)}: image format {fmt!r}, expected 'jpeg'")
            why = check_jpeg(jpeg, decode=validate_images)
            if why is not None:
                raise LogError(f"{_where(path, topic, (t - t0) / 1e9)}: {why}")
            times.append(t)
            jpegs.append(jpeg)
        times_a = np.asarray(times, dtype=np.int64)
        _check_gaps(path, topic, times_a, t0)
        ctopic = calibration_topic(cam)
        t_c, data = topics[ctopic].messages[-1]
        try:
            calib = _decode_calibration(topics[ctopic].encoding, data)
        except Exception as exc:
            raise decode_error(ctopic, t_c, exc) from None
        frame = calib["frame_id"] or camera_frame(cam)
        ext = extrinsics.get(frame)
        if ext is None:
            raise LogError(f"{_where(path, TF_TOPIC, None)}: no {EGO_FRAME}->{frame} transform for camera {cam}")
        cameras[cam] = CameraStream(cam, times_a, jpegs, calib, ext)

    # --- ego dynamics
    msgs = _json_messages(path, DYNAMICS_TOPIC, topics[DYNAMICS_TOPIC], t0)
    dyn_times = np.asarray([t for t, _ in msgs], dtype=np.int64)
    _check_gaps(path, DYNAMICS_TOPIC, dyn_times, t0)
    velocity = np.asarray([m["velocity"] for _, m in msgs], dtype=np.float64)
    acceleration = np.asarray([m["acceleration"] for _, m in msgs], dtype=np.float64)
    yaw_rate = np.asarray([m.get("yaw_rate", 0.0) for _, m in msgs], dtype=np.float64)

    # --- command + instruction
    msgs = _json_messages(path, COMMAND_TOPIC, topics[COMMAND_TOPIC], t0)
    cmd_times = np.asarray([t for t, _ in msgs], dtype=np.int64)
    commands = [m["command"] for _, m in msgs]
    instructions = [m["instruction"] for _, m in msgs]

    # --- agents
    raw = topics[AGENTS_TOPIC]
    per_track: dict[str, tuple[str, list[int], list[list[float]]]] = {}
    agent_times = []
    for t, data in raw.messages:
        agent_times.append(t)
        try:
            entities = _decode_scene_update(raw.encoding, data)
            for eid, meta, pos, quat, size in entities:
                vx, vy = float(meta.get("vx", 0.0)), float(meta.get("vy", 0.0))
                cat = meta.get("category", "generic_object")
                rec = per_track.setdefault(eid, (cat, [], []))
                rec[1].append(t)
                rec[2].append([pos[0], pos[1], yaw_of(quat), size[0], size[1], size[2], vx, vy])
        except Exception as exc:
            raise decode_error(AGENTS_TOPIC, t, exc) from None
    _check_gaps(path, AGENTS_TOPIC, np.asarray(agent_times, dtype=np.int64), t0)
    tracks = {
        k: Track(cat, np.asarray(ts, dtype=np.int64), np.asarray(st, dtype=np.float64))
        for k, (cat, ts, st) in per_track.items()
    }

    # --- traffic lights
    msgs = _json_messages(path, LIGHTS_TOPIC, topics[LIGHTS_TOPIC], t0)
    light_times = np.asarray([t for t, _ in msgs], dtype=np.int64)
    lights = [{s["lane_connector_id"]: s["state"] for s in m["states"]} for _, m in msgs]

    # --- map and route
    t_map, map_obj = _json_messages(path, MAP_TOPIC, topics[MAP_TOPIC], t0)[0]
    map_data = _parse_map(path, map_obj, (t_map - t0) / 1e9)
    t_route, route_obj = _json_messages(path, ROUTE_TOPIC, topics[ROUTE_TOPIC], t0)[-1]
    for lane_id in route_obj["lane_ids"]:
        if lane_id not in map_data.lanes and lane_id not in map_data.lane_connectors:
            raise LogError(f"{_where(path, ROUTE_TOPIC, (t_route - t0) / 1e9)}: route lane {lane_id!r} not in the map")
    for states in lights:
        for cid in states:
            if cid not in map_data.lane_connectors:
                raise LogError(f"{_where(path, LIGHTS_TOPIC, None)}: unknown lane connector {cid!r}")

    info = metadata.get(LOG_INFO_METADATA, {})
    vehicle = EGO
    if "vehicle" in info:
        try:
            vehicle = VehicleParams.from_json(json.loads(info["vehicle"]))
        except (ValueError, TypeError, KeyError) as exc:
            raise LogError(f"{path}: metadata {LOG_INFO_METADATA}.vehicle: {exc}") from None
    return LogReader(
        path=path,
        log_id=info.get("log_id") or path.stem,
        info=info,
        vehicle=vehicle,
        start_ns=int(t0),
        end_ns=int(t_end),
        cameras=cameras,
        pose_times=pose_times,
        poses=np.asarray(poses, dtype=np.float64),
        dyn_times=dyn_times,
        velocity=velocity,
        acceleration=acceleration,
        yaw_rate=yaw_rate,
        cmd_times=cmd_times,
        commands=commands,
        instructions=instructions,
        tracks=tracks,
        light_times=light_times,
        lights=lights,
        map=map_data,
        route_lane_ids=tuple(route_obj["lane_ids"]),
        schemas={t: (r.schema, r.encoding) for t, r in topics.items()},
    )
