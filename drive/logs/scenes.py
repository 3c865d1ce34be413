"""NAVSIM-style scenes cut from any log that follows the contract in docs/logs.md.

A scene is anchored at one front-camera frame t0 (2 Hz grid): 4 history poses at
t0 - 2.0 ... t0 - 0.5 s, the current frame, 8 future poses at t0 + 0.5 ... t0 + 4.0 s in
the current rear-axle frame (x forward, y left, heading CCW), plus everything the metric
cache needs (global ego pose, map elements near the ego, agent boxes at 10 Hz over the
horizon, traffic-light states per lane connector per step, the route, the human
trajectory and its past).  Nothing here knows whether a log was recorded or synthesised.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from base.sample import FUTURE_STEPS, HISTORY_STEPS, INSTRUCTION_BYTES
from base.sample import STEP_S as SAMPLE_STEP_S
from drive.logs.vehicle import VehicleParams

COMMANDS = ("left", "straight", "right", "unknown")  # NAVSIM's one-hot order
SPLITS = ("train", "val", "test")
SPLIT_FRACTIONS = (0.8, 0.1, 0.1)

# The sample contract's poses (base/sample.py): 4 past at -2.0 ... -0.5 s, 8 future at 0.5 ... 4.0 s.
HISTORY_S = tuple(-SAMPLE_STEP_S * k for k in range(HISTORY_STEPS, 0, -1))
FUTURE_S = tuple(SAMPLE_STEP_S * (k + 1) for k in range(FUTURE_STEPS))
HORIZON_STEPS = 41  # 0.0 ... 4.0 s at 10 Hz
STEP_S = 0.1

LIGHT_STATES = ("green", "yellow", "red", "unknown")  # codes 0..3 in TrafficLights.states


@dataclass(frozen=True)
class CameraCalibration:
    """One camera: intrinsics from foxglove.CameraCalibration, extrinsics base_link->camera
    from /tf (translation metres, rotation quaternion x, y, z, w; camera frame is the usual
    optical frame: x right, y down, z forward)."""

    name: str  # "front", "left", "right"
    frame_id: str  # "cam_front"
    width: int
    height: int
    K: np.ndarray  # [3, 3]
    D: np.ndarray  # [n]
    distortion_model: str
    translation: np.ndarray  # [3]
    rotation: np.ndarray  # [4] x, y, z, w


@dataclass(frozen=True)
class MapElement:
    """A map polygon in the global (map) frame."""

    id: str
    # lane | lane_connector | intersection | drivable_area | crosswalk, and (carried, not
    # scored) roadblock_connector | walkway | stop_line
    kind: str
    polygon: np.ndarray  # [K, 2] exterior ring, not closed
    centerline: np.ndarray | None = None  # [M, 2] for lanes and lane connectors
    incoming: tuple[str, ...] = ()  # predecessor lane ids (connectors)
    outgoing: tuple[str, ...] = ()  # successor lane ids (connectors)
    intersection_id: str | None = None
    has_traffic_light: bool = False
    roadblock_id: str | None = None  # lanes: roadblock; connectors: roadblock connector
    stop_line_ids: tuple[str, ...] = ()  # connectors
    type: str | None = None  # drivable areas and stop lines: their type


@dataclass(frozen=True)
class AgentBoxes:
    """Other agents at 10 Hz over the horizon, global frame.  An agent exists only between
    its first and last sighting in the log (no extrapolation)."""

    times_s: np.ndarray  # [S] seconds from t0: 0.0, 0.1, ..., 4.0
    track_ids: tuple[str, ...]  # [N]
    categories: tuple[str, ...]  # [N] vehicle | pedestrian | bicycle | traffic_cone | barrier | generic_object
    boxes: np.ndarray  # [S, N, 8] x, y, heading, length, width, height, vx, vy
    valid: np.ndarray  # [S, N] bool


@dataclass(frozen=True)
class TrafficLights:
    """Light state of every lane connector that has one, per 10 Hz step (held from the
    latest message at or before the step)."""

    lane_connector_ids: tuple[str, ...]  # [L]
    states: np.ndarray  # [S, L] uint8 codes into LIGHT_STATES

    def red_at(self, step: int) -> list[str]:
        red = LIGHT_STATES.index("red")
        return [c for c, s in zip(self.lane_connector_ids, self.states[step]) if s == red]


@dataclass(frozen=True)
class Scene:
    log_id: str
    token: str  # the source's frame token at t0, else a hash of log id and t0
    timestamp_ns: int  # log time of t0
    split: str  # train | val | test, by log
    # --- sensors ---
    camera_names: tuple[str, ...]  # view order: front, left, right, then the rest sorted (those present)
    images: dict[str, bytes]  # current JPEG per camera
    future_front: tuple[bytes, ...]  # 8 front JPEGs at t0 + 0.5 ... 4.0 s
    calibrations: dict[str, CameraCalibration]
    # --- the training-sample contract ---
    ego_history: np.ndarray  # [4, 3] float32, local frame
    ego_status: np.ndarray  # [8] float32 vx, vy, ax, ay, one-hot command
    command: str  # one of COMMANDS
    instruction: str
    target: np.ndarray  # [8, 3] float32, local frame
    # --- what the metric cache needs (global frame) ---
    ego_pose: np.ndarray  # [3] x, y, heading of the rear axle at t0
    ego_velocity: np.ndarray  # [2] rear-axle frame
    ego_acceleration: np.ndarray  # [2] rear-axle frame
    vehicle: VehicleParams
    map_elements: tuple[MapElement, ...]  # within map_radius of the ego
    # On-route lanes and connectors and the route centreline, by NAVSIM's rule for a route
    # of roadblocks (drive/logs/route.py `navsim_route`: the corrected roadblocks' lanes
    # block by block; the Dijkstra lanes' vertices, each with its lane's heading), else (or
    # with route_rule="lanes") the route's lane ids first and their centreline resampled
    route_lane_ids: tuple[str, ...]
    route_centerline: np.ndarray  # [M, 3] x, y, heading
    agents: AgentBoxes
    traffic_lights: TrafficLights
    human_trajectory: np.ndarray  # [8, 3] global poses at t0 + 0.5 ... 4.0 s
    past_human_trajectory: np.ndarray  # [5, 3] global poses at t0 - 2.0 ... 0.0 s
    ego_states_10hz: np.ndarray = field(default=None)  # [41, 7] t, x, y, heading, v, a_lon, yaw_rate (0 ... 4 s)

    def instruction_bytes(self) -> np.ndarray:
        return instruction_bytes(self.instruction)


# ----------------------------------------------------------------------------- helpers


def instruction_bytes(text: str) -> np.ndarray:
    """UTF-8 bytes zero-padded / truncated to 64 (cut on a character boundary)."""
    raw = text.encode("utf-8")
    if len(raw) > INSTRUCTION_BYTES:
        # decoding with "ignore" drops only a character cut in half at the end
        raw = raw[:INSTRUCTION_BYTES].decode("utf-8", errors="ignore").encode("utf-8")
    out = np.zeros(INSTRUCTION_BYTES, dtype=np.uint8)
    out[: len(raw)] = np.frombuffer(raw, dtype=np.uint8)
    return out


def command_one_hot(command: str) -> np.ndarray:
    out = np.zeros(4, dtype=np.float32)
    out[COMMANDS.index(command)] = 1.0
    return out


def to_local(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Global poses [N, 3] into the frame of `origin` (x, y, heading)."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = poses[:, 0] - origin[0], poses[:, 1] - origin[1]
    heading = np.arctan2(np.sin(poses[:, 2] - origin[2]), np.cos(poses[:, 2] - origin[2]))
    return np.stack([c * dx + s * dy, -s * dx + c * dy, heading], axis=1)


def to_global(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Inverse of `to_local`."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    x = origin[0] + c * poses[:, 0] - s * poses[:, 1]
    y = origin[1] + s * poses[:, 0] + c * poses[:, 1]
    heading = np.arctan2(np.sin(poses[:, 2] + origin[2]), np.cos(poses[:, 2] + origin[2]))
    return np.stack([x, y, heading], axis=1)


def split_of(log_id: str, seed: int, fractions: tuple[float, float, float] = SPLIT_FRACTIONS) -> str:
    """Deterministic split of a whole log (never of a frame): a hash of (seed, log id)
    mapped to [0, 1) and cut at the fractions."""
    digest = hashlib.sha256(f"{int(seed)}:{log_id}".encode()).digest()
    u = int.from_bytes(digest[:8], "big") / 2.0**64
    if u < fractions[0]:
        return "train"
    if u < fractions[0] + fractions[1]:
        return "val"
    return "test"


def scene_token(log_id: str, timestamp_ns: int) -> str:
    return hashlib.sha256(f"{log_id}:{int(timestamp_ns)}".encode()).hexdigest()[:16]
