"""One NAVSIM log (its frames, sensor blobs and map) written as one MCAP log in the
contract of docs/logs.md.  JPEG bytes pass through untouched; LiDAR is not converted."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drive.logs import reader as L
from drive.logs.writer import LogWriter
from drive.navsim.frames import CAMERA_NAMES, NOT_AN_AGENT, Frame
from drive.navsim.maps import LocationMap
from drive.navsim.route import lane_path
from drive.navsim.source import NavsimError

FRAME_PERIOD_US = 500_000
# JPEGs are most of the bytes and do not compress: plain chunks (zstd cost ~20 %).
# 256 KiB chunks: the writer copies each message several times, and copies that stay in
# cache cost less than 1 MiB ones (ops/bench/bench_navsim_import.py).
CHUNK_BYTES = 256 * 1024
AGENT_LIFETIME_NS = 600_000_000  # a 2 Hz marker stays visible until the next frame replaces it
INSTRUCTIONS = {
    "left": "The route goes left ahead.",
    "straight": "The route goes straight ahead.",
    "right": "The route goes right ahead.",
    "unknown": "No route command.",
}
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header without decoding it; None if not a JPEG."""
    if len(data) < 4 or data[:2] != b"\xff\xd8" or data[-2:] != b"\xff\xd9":
        return None
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD9)):
            i += 2
            continue
        seg = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker in _SOF:
            h, w = int.from_bytes(data[i + 5 : i + 7], "big"), int.from_bytes(data[i + 7 : i + 9], "big")
            return (w, h) if w > 0 and h > 0 else None
        i += 2 + seg
    return None


def _quat_xyzw(rotation: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rotation).as_quat()


class _TimedFile:
    """Forwards writes to a file and times them (with fsync): the I/O no converter can
    skip.  No digest here: the store's commit hashes every file of the artifact, once."""

    def __init__(self, fh) -> None:
        self.fh, self.io_s = fh, 0.0

    def write(self, data) -> int:
        t = time.perf_counter()
        n = self.fh.write(data)
        self.io_s += time.perf_counter() - t
        return n

    def tell(self) -> int:
        return self.fh.tell()

    def sync(self) -> None:
        t = time.perf_counter()
        self.fh.flush()
        os.fsync(self.fh.fileno())
        self.io_s += time.perf_counter() - t


TIMES = ("parse_s", "map_s", "convert_s", "read_s", "serialise_s", "io_s")


@dataclass
class ConvertStats:
    frames: int = 0
    images: int = 0
    boxes: int = 0
    routes: int = 0
    dropped_source_frames: int = 0  # frames missing from the source (timestamp gaps)
    gaps: int = 0
    skipped_images: dict = field(default_factory=dict)  # reason -> count
    skipped_boxes: dict = field(default_factory=dict)  # reason -> count
    examples: list = field(default_factory=list)  # first few skipped blobs, one line each
    gap_examples: list = field(default_factory=list)  # first few time gaps, one line each
    frames_without_route: int = 0
    map_elements: dict = field(default_factory=dict)
    # seconds, by phase (TIMES); the location's map read is the importer's, once per process
    parse_s: float = 0.0  # log pickle loaded and checked
    map_s: float = 0.0  # map crop and route
    convert_s: float = 0.0  # frames -> message fields
    read_s: float = 0.0  # sensor blobs read from disk
    serialise_s: float = 0.0  # protobuf, JSON and MCAP records
    io_s: float = 0.0  # file writes and fsync

    def skip_image(self, reason: str, example: str) -> None:
        self.skipped_images[reason] = self.skipped_images.get(reason, 0) + 1
        if len(self.examples) < 5:
            self.examples.append(example)

    def to_json(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def _agents(frame: Frame, stats: ConvertStats, where: str) -> list[dict]:
    """Boxes in the global frame as NAVSIM builds them: rotate (x, y, heading) and the
    velocity by the ego yaw, add the ego position (docs/navsim.md)."""
    yaw = frame.yaw
    c, s = np.cos(yaw), np.sin(yaw)
    ex, ey, ez = (float(v) for v in frame.translation)
    out, seen = [], set()
    for box, cat, vel, tid in zip(frame.boxes, frame.categories, frame.velocities, frame.track_tokens):
        if cat in NOT_AN_AGENT:
            stats.skipped_boxes["box of the ego itself"] = stats.skipped_boxes.get("box of the ego itself", 0) + 1
            continue
        if tid in seen:
            raise NavsimError(
                f"{where}: frame {frame.index} (token {frame.token}): key 'anns.track_tokens': "
                f"track {tid} appears twice"
            )
        seen.add(tid)
        x, y, z, length, width, height, heading = (float(v) for v in box)
        if min(length, width, height) <= 0:
            raise NavsimError(
                f"{where}: frame {frame.index} (token {frame.token}): key 'anns.gt_boxes': "
                f"track {tid} has a non-positive size {length}x{width}x{height}"
            )
        h = float(np.arctan2(np.sin(heading + yaw), np.cos(heading + yaw)))
        out.append(
            {
                "id": tid,
                "category": cat,
                "x": ex + c * x - s * y,
                "y": ey + s * x + c * y,
                "z": ez + z,
                "heading": h,
                "length": length,
                "width": width,
                "height": height,
                "vx": float(c * vel[0] - s * vel[1]),
                "vy": float(s * vel[0] + c * vel[1]),
            }
        )
    return out


def _route_messages(frames: list[Frame], map_obj: dict, where: str, stats: ConvertStats) -> list[tuple[int, dict]]:
    """A /route message wherever the frames' roadblock list changes (a new nuPlan scene)."""
    out, current = [], None
    for f in frames:
        if not f.roadblock_ids:
            stats.frames_without_route += 1
            continue
        if f.roadblock_ids != current:
            current = f.roadblock_ids
            lanes = lane_path(
                map_obj, f.roadblock_ids, f.translation[:2], f.yaw, f"{where}: frame {f.index} (token {f.token})"
            )
            t = frames[0].timestamp_ns if not out else f.timestamp_ns
            out.append((t, {"timestamp_ns": t, "lane_ids": lanes, "roadblock_ids": list(dict.fromkeys(current))}))
    if not out:
        raise NavsimError(f"{where}: no frame has a route (roadblock_ids empty throughout)")
    return out


def convert_log(
    frames: list[Frame], location: LocationMap, sensor_root: Path, out_path: Path, *, map_radius: float, source: dict
) -> ConvertStats:
    """Write `out_path` (atomically: a temporary name, fsync, rename) and return what was done."""
    stats = ConvertStats(frames=len(frames))
    where = str(source.get("pickle", frames[0].log_name))
    t0 = time.perf_counter()
    path_xy = np.stack([f.translation[:2] for f in frames])
    roadblocks = {r for f in frames for r in f.roadblock_ids}
    lit = {cid for f in frames for cid, _ in f.traffic_lights}
    map_obj = location.crop(
        path_xy, map_radius, roadblocks=roadblocks, connectors=lit, map_id=f"{location.location}/{frames[0].log_name}"
    )
    routes = _route_messages(frames, map_obj, where, stats)
    stats.routes = len(routes)
    stats.map_elements = {k: len(v) for k, v in map_obj.items() if isinstance(v, list)}
    stats.map_s = time.perf_counter() - t0
    steps = np.diff([f.timestamp_us for f in frames])
    gaps = steps > 1.5 * FRAME_PERIOD_US
    stats.gaps = int(gaps.sum())
    stats.dropped_source_frames = int(sum(round(d / FRAME_PERIOD_US) - 1 for d in steps[gaps]))
    for i in np.nonzero(gaps)[0][:5]:
        a, b = frames[i], frames[i + 1]
        stats.gap_examples.append(
            f"{a.log_name}: {round(steps[i] / FRAME_PERIOD_US) - 1} frames missing between frame {a.index} "
            f"(token {a.token}) and frame {b.index}, {steps[i] / 1e6:.2f} s apart"
        )

    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.partial")
    first = frames[0]
    try:
        with open(tmp, "wb") as fh:
            out = _TimedFile(fh)
            w = LogWriter(chunk_size=CHUNK_BYTES, stream=out, compress=False)
            tw, write_s = time.perf_counter(), 0.0
            w.metadata(
                L.LOG_INFO_METADATA,
                {"log_id": first.log_name, "source": "navsim", "map_location": first.map_location, **source},
            )
            t_start = first.timestamp_ns
            w.json(L.MAP_TOPIC, "brainwam.Map", map_obj, t_start)
            for cam, info in first.cameras.items():
                w.transform(
                    L.EGO_FRAME, L.camera_frame(CAMERA_NAMES[cam]), info.translation, _quat_xyzw(info.rotation), t_start
                )
            write_s += time.perf_counter() - tw
            calibrated: dict[str, tuple] = {}
            route_iter = iter(routes)
            next_route = next(route_iter, None)
            previous: set[str] = set()
            for f in frames:
                tc = time.perf_counter()
                t = f.timestamp_ns
                agents = _agents(f, stats, where)
                stats.boxes += len(agents)
                ids = {a["id"] for a in agents}
                stats.convert_s += time.perf_counter() - tc
                blobs = {}
                tr = time.perf_counter()
                for cam, info in f.cameras.items():
                    blob = sensor_root / info.data_path
                    try:
                        data = blob.read_bytes()
                    except FileNotFoundError:
                        stats.skip_image("missing blob", f"frame {f.index} {cam}: missing {info.data_path}")
                        continue
                    except OSError as exc:
                        stats.skip_image("unreadable blob", f"frame {f.index} {cam}: {info.data_path}: {exc.strerror}")
                        continue
                    size = jpeg_size(data)
                    if size is None:
                        stats.skip_image("not a JPEG", f"frame {f.index} {cam}: {info.data_path} is not a JPEG")
                        continue
                    blobs[cam] = (data, size)
                stats.read_s += time.perf_counter() - tr
                tw = time.perf_counter()
                while next_route is not None and next_route[0] <= t:
                    w.json(L.ROUTE_TOPIC, "brainwam.Route", next_route[1], next_route[0])
                    next_route = next(route_iter, None)
                q = f.rotation_wxyz
                w.transform(L.MAP_FRAME, L.EGO_FRAME, f.translation, (q[1], q[2], q[3], q[0]), t)
                for cam, (data, (width, height)) in blobs.items():
                    name = CAMERA_NAMES[cam]
                    info = f.cameras[cam]
                    w.image(name, data, t)
                    calib = (width, height, info.intrinsic.tobytes(), info.distortion.tobytes())
                    if calibrated.get(name) != calib:  # camera_info again only when it changes
                        w.calibration(name, width, height, info.intrinsic, t, D=info.distortion)
                        calibrated[name] = calib
                    stats.images += 1
                dyn = {
                    "timestamp_ns": t,
                    "frame_id": L.EGO_FRAME,
                    "velocity": f.dynamic_state[:2].tolist(),
                    "acceleration": f.dynamic_state[2:].tolist(),
                }
                if f.yaw_rate is not None:
                    dyn["yaw_rate"] = f.yaw_rate
                w.json(L.DYNAMICS_TOPIC, "brainwam.EgoDynamics", dyn, t)
                w.json(
                    L.COMMAND_TOPIC,
                    "brainwam.DrivingCommand",
                    {"timestamp_ns": t, "command": f.command, "instruction": INSTRUCTIONS[f.command]},
                    t,
                )
                w.json(
                    L.LIGHTS_TOPIC,
                    "brainwam.TrafficLightStates",
                    {
                        "timestamp_ns": t,
                        "states": [
                            {"lane_connector_id": cid, "state": "red" if red else "unknown"}
                            for cid, red in f.traffic_lights
                        ],
                    },
                    t,
                )
                w.agents(agents, sorted(previous - ids), t, lifetime_ns=AGENT_LIFETIME_NS)
                w.json(L.FRAME_TOKEN_TOPIC, "brainwam.FrameToken", {"timestamp_ns": t, "token": f.token}, t)
                previous = ids
                write_s += time.perf_counter() - tw
            tw = time.perf_counter()
            w.finish()
            out.sync()
            write_s += time.perf_counter() - tw
            stats.io_s = out.io_s
            stats.serialise_s = write_s - out.io_s
    except BaseException:
        tmp.unlink(missing_ok=True)  # a log that fails half-way leaves nothing behind
        raise
    os.replace(tmp, out_path)
    return stats
