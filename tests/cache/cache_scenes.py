"""In-memory scenes for the cache tests: seeded JPEG frames and a plausible ego motion.

A "log" here is a small file whose name picks the scenes; `FixtureReader` stands in for
the contract's log opener and scene cutter (`drive.logs.logset.cut_log`): it turns the file
into Scene objects the way `drive.logs.cutting.scenes_from_log` turns an MCAP log into them,
fills the same `stats`, and raises the same error (a LogError naming file and time) for
a log marked bad.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import cv2
import numpy as np

from drive.logs.reader import LogError
from drive.logs.scenes import (
    COMMANDS,
    AgentBoxes,
    MapElement,
    Scene,
    TrafficLights,
    command_one_hot,
    scene_token,
    to_global,
)
from drive.logs.vehicle import VehicleParams

SCENES_PER_LOG = 3
VIEWS = ("front", "left", "right")


def _seed(*parts) -> int:
    return int.from_bytes(hashlib.sha256(":".join(map(str, parts)).encode()).digest()[:8], "little")


def jpeg(rng: np.random.Generator, hw: tuple[int, int]) -> bytes:
    coarse = rng.integers(0, 256, (max(hw[0] // 8, 1), max(hw[1] // 8, 1), 3), dtype=np.uint8)
    img = cv2.resize(coarse, (hw[1], hw[0]), interpolation=cv2.INTER_LINEAR)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def _road(ego: np.ndarray) -> tuple[MapElement, ...]:
    c, s = np.cos(ego[2]), np.sin(ego[2])
    forward, left = np.array([c, s]), np.array([-s, c])
    base = ego[:2]
    lane = np.array(
        [
            base - 20 * forward - 2 * left,
            base + 80 * forward - 2 * left,
            base + 80 * forward + 2 * left,
            base - 20 * forward + 2 * left,
        ]
    )
    road = np.array(
        [
            base - 30 * forward - 6 * left,
            base + 100 * forward - 6 * left,
            base + 100 * forward + 6 * left,
            base - 30 * forward + 6 * left,
        ]
    )
    center = np.array([base - 20 * forward, base + 80 * forward])
    conn = np.array(
        [
            base + 80 * forward - 2 * left,
            base + 90 * forward - 2 * left,
            base + 90 * forward + 2 * left,
            base + 80 * forward + 2 * left,
        ]
    )
    inter = np.array(
        [
            base + 78 * forward - 6 * left,
            base + 92 * forward - 6 * left,
            base + 92 * forward + 6 * left,
            base + 78 * forward + 6 * left,
        ]
    )
    return (
        MapElement("lane-1", "lane", lane, centerline=center),
        MapElement(
            "conn-1",
            "lane_connector",
            conn,
            centerline=np.array([base + 80 * forward, base + 90 * forward]),
            incoming=("lane-1",),
            intersection_id="int-1",
            has_traffic_light=True,
        ),
        MapElement("int-1", "intersection", inter),
        MapElement("road-1", "drivable_area", road, type="roadblock"),
        MapElement("cross-1", "crosswalk", inter[:3]),
    )


def make_scene(
    log_id: str, k: int, views: tuple[str, ...] = ("front",), hw: tuple[int, int] = (64, 128), split: str = "train"
) -> Scene:
    rng = np.random.default_rng(_seed(log_id, k))
    ts = 1_000_000_000 * (10 + k)
    speed = float(rng.uniform(2.0, 12.0))
    ego = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-np.pi, np.pi)])
    future_local = np.stack([speed * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)], 1)
    past_local = np.stack([speed * np.array([-2.0, -1.5, -1.0, -0.5]), np.zeros(4), np.zeros(4)], 1)
    command = COMMANDS[int(rng.integers(0, 4))]
    status = np.concatenate([[speed, 0.0, float(rng.uniform(-1, 1)), 0.0], command_one_hot(command)])
    steps = np.arange(41) * 0.1
    agent_pose = to_global(np.array([[20.0 + 8.0 * t, 0.0, 0.0] for t in steps]), ego)
    boxes = np.zeros((41, 2, 8))
    boxes[:, 0, :3] = agent_pose
    boxes[:, 0, 3:6] = (4.5, 1.9, 1.6)
    boxes[:, 0, 6:8] = 8.0 * np.array([np.cos(ego[2]), np.sin(ego[2])])
    boxes[:, 1, :3] = to_global(np.array([[10.0, 5.0, 0.0]]), ego)
    boxes[:, 1, 3:6] = (0.5, 0.5, 1.0)
    valid = np.ones((41, 2), bool)
    valid[30:, 1] = False
    lights = np.zeros((41, 1), np.uint8)
    lights[20:, 0] = 2
    ego_states = np.zeros((41, 7))
    ego_states[:, 0] = steps
    ego_states[:, 1:4] = to_global(np.stack([speed * steps, 0 * steps, 0 * steps], 1), ego)
    ego_states[:, 4] = speed
    route = to_global(np.array([[x, 0.0, 0.0] for x in np.linspace(-20, 90, 12)]), ego)
    return Scene(
        log_id=log_id,
        token=scene_token(log_id, ts),
        timestamp_ns=ts,
        split=split,
        camera_names=views,
        images={v: jpeg(rng, hw) for v in views},
        future_front=tuple(jpeg(rng, hw) for _ in range(8)),
        calibrations={},
        ego_history=past_local.astype(np.float32),
        ego_status=status.astype(np.float32),
        command=command,
        instruction=f"{command} at the next junction, log {log_id} frame {k}",
        target=future_local.astype(np.float32),
        ego_pose=ego,
        ego_velocity=np.array([speed, 0.0]),
        ego_acceleration=np.array([status[2], 0.0]),
        vehicle=VehicleParams(),
        map_elements=_road(ego),
        route_lane_ids=("lane-1", "conn-1"),
        route_centerline=route,
        agents=AgentBoxes(steps, ("car-1", "cone-1"), ("vehicle", "traffic_cone"), boxes, valid),
        traffic_lights=TrafficLights(("conn-1",), lights),
        human_trajectory=to_global(future_local, ego),
        past_human_trajectory=to_global(np.vstack([past_local, [[0, 0, 0]]]), ego),
        ego_states_10hz=ego_states,
    )


def write_logs(folder: Path, names: list[str]) -> dict[str, Path]:
    """Placeholder log files (content = name) so sizes and paths are real."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name in names:
        path = folder / f"{name}.mcap"
        path.write_text(name)
        paths[path.name] = path
    return paths


class FixtureReader:
    """cut_log's stand-in: logs with "bad" in the name fail half-way, like a corrupt JPEG;
    logs with "empty" in the name have no usable anchor.

    `die_at` names a log at which the process is killed outright (os._exit), to model a
    run killed mid-shard.
    """

    def __init__(
        self,
        views: tuple[str, ...] = ("front",),
        hw: tuple[int, int] = (64, 128),
        die_at: str | None = None,
        scenes: int = SCENES_PER_LOG,
    ) -> None:
        self.views, self.hw, self.die_at, self.scenes = views, hw, die_at, scenes
        self.opened: list[str] = []

    def __call__(self, path: Path, *, log_split: str, tokens, stride: int, stats: dict):
        log_id = Path(path).stem
        self.opened.append(log_id)
        if log_id == self.die_at:
            os._exit(137)
        if "empty" in log_id:
            stats.update(anchors=self.scenes, scenes=0, **{"future past log end": self.scenes})
            return
        ks = [
            k for k in range(self.scenes) if tokens is None or scene_token(log_id, 1_000_000_000 * (10 + k)) in tokens
        ]
        kept = ks[::stride]
        stats.update(anchors=self.scenes, scenes=len(kept))
        if tokens is not None and len(ks) < self.scenes:
            stats["not in tokens"] = self.scenes - len(ks)
        if len(kept) < len(ks):
            stats["stride"] = len(ks) - len(kept)
        for k in kept:
            if "bad" in log_id and k == 1:
                raise LogError(
                    f"{path}: topic /cam_front/image_rect_compressed at log time "
                    f"{11_000_000_000} ns: JPEG does not decode"
                )
            yield make_scene(log_id, k, self.views, self.hw, log_split)
