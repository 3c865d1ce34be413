"""Cuts scenes out of an open log (drive.logs.LogReader); see drive/scenes.py."""

from __future__ import annotations

from typing import Iterator

import numpy as np

from drive import logs as L
from drive.scenes import (
    COMMANDS, FUTURE_S, HISTORY_S, HORIZON_STEPS, LIGHT_STATES, STEP_S, AgentBoxes, CameraCalibration,
    MapElement, Scene, TrafficLights, command_one_hot, scene_token, to_local,
)

MATCH_NS = 60_000_000      # a frame / message counts as "at" t within 60 ms


def _interp_poses(log: L.LogReader, t_ns: np.ndarray) -> np.ndarray:
    t = (log.pose_times - log.start_ns) / 1e9
    q = (np.asarray(t_ns) - log.start_ns) / 1e9
    h = np.unwrap(log.poses[:, 2])
    out = np.stack([np.interp(q, t, log.poses[:, 0]), np.interp(q, t, log.poses[:, 1]), np.interp(q, t, h)], 1)
    out[:, 2] = np.arctan2(np.sin(out[:, 2]), np.cos(out[:, 2]))
    return out


def _nearest(times: np.ndarray, t: int) -> int | None:
    i = int(np.searchsorted(times, t))
    best = None
    for j in (i - 1, i):
        if 0 <= j < len(times) and abs(int(times[j]) - t) <= MATCH_NS:
            if best is None or abs(int(times[j]) - t) < abs(int(times[best]) - t):
                best = j
    return best


def _latest(times: np.ndarray, t: int) -> int | None:
    i = int(np.searchsorted(times, t + MATCH_NS, side="right")) - 1
    return i if i >= 0 else None


class _LogIndex:
    """Per-log data computed once for all its scenes."""

    def __init__(self, log: L.LogReader) -> None:
        self.log = log
        m = log.map
        elems: list[MapElement] = []
        for lid, lane in m.lanes.items():
            elems.append(MapElement(lid, "lane", m.lane_polygon(lid), lane["centerline"]))
        for cid, c in m.lane_connectors.items():
            elems.append(MapElement(cid, "lane_connector", m.lane_polygon(cid), c["centerline"],
                                    incoming=(c["incoming_lane"],), outgoing=(c["outgoing_lane"],),
                                    intersection_id=c.get("intersection_id"),
                                    has_traffic_light=bool(c.get("has_traffic_light", False))))
        for kind, table in (("intersection", m.intersections), ("drivable_area", m.drivable_areas),
                            ("crosswalk", m.crosswalks)):
            for eid, poly in table.items():
                elems.append(MapElement(eid, kind, poly))
        self.elements = elems
        self.bbox = np.array([[e.polygon[:, 0].min(), e.polygon[:, 1].min(),
                               e.polygon[:, 0].max(), e.polygon[:, 1].max()] for e in elems])
        route = [m.centerline(lid) for lid in log.route_lane_ids]
        pts = [route[0]] + [r[1:] if np.allclose(r[0], prev[-1], atol=0.05) else r for prev, r in zip(route, route[1:])]
        xy = np.concatenate(pts)
        keep = np.r_[True, np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6]
        xy = xy[keep]
        # densify to <= 1 m so consumers can project onto it directly
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s = np.r_[0.0, np.cumsum(seg)]
        q = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1])) + 1))
        xy = np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])], 1)
        d = np.diff(xy, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        self.route_centerline = np.c_[xy, np.r_[h, h[-1:]]]
        ids = sorted({cid for states in log.lights for cid in states})
        self.light_ids = tuple(ids)
        code = {s: i for i, s in enumerate(LIGHT_STATES)}
        unknown = code["unknown"]
        self.light_codes = np.array([[code[s.get(c, "unknown")] if c in s else unknown for c in ids]
                                     for s in log.lights], dtype=np.uint8).reshape(len(log.lights), len(ids))
        self.calibrations = {}
        for name, cam in log.cameras.items():
            c = cam.calibration
            trans, quat = cam.extrinsic
            self.calibrations[name] = CameraCalibration(name, c["frame_id"] or L.camera_frame(name), c["width"],
                                                        c["height"], c["K"], c["D"], c["distortion_model"],
                                                        np.asarray(trans), np.asarray(quat))

    def near(self, xy: np.ndarray, radius: float) -> tuple[MapElement, ...]:
        b = self.bbox
        dx = np.maximum(np.maximum(b[:, 0] - xy[0], 0.0), xy[0] - b[:, 2])
        dy = np.maximum(np.maximum(b[:, 1] - xy[1], 0.0), xy[1] - b[:, 3])
        return tuple(e for e, ok in zip(self.elements, np.hypot(dx, dy) <= radius) if ok)

    def agents(self, t0: int) -> AgentBoxes:
        steps = t0 + np.round(np.arange(HORIZON_STEPS) * STEP_S * 1e9).astype(np.int64)
        ids, cats, cols, valid = [], [], [], []
        for tid in sorted(self.log.tracks):
            tr = self.log.tracks[tid]
            ok = (steps >= tr.times[0] - MATCH_NS) & (steps <= tr.times[-1] + MATCH_NS)
            if not ok.any():
                continue
            q = np.clip(steps, tr.times[0], tr.times[-1]).astype(np.float64)
            tt = tr.times.astype(np.float64)
            st = tr.states
            h = np.unwrap(st[:, 2])
            col = np.stack([np.interp(q, tt, st[:, 0]), np.interp(q, tt, st[:, 1]), np.interp(q, tt, h)]
                           + [np.interp(q, tt, st[:, k]) for k in range(3, 8)], 1)
            col[:, 2] = np.arctan2(np.sin(col[:, 2]), np.cos(col[:, 2]))
            col[~ok] = 0.0
            ids.append(tid)
            cats.append(tr.category)
            cols.append(col)
            valid.append(ok)
        boxes = np.stack(cols, 1) if cols else np.zeros((HORIZON_STEPS, 0, 8))
        return AgentBoxes(np.arange(HORIZON_STEPS) * STEP_S, tuple(ids), tuple(cats), boxes.astype(np.float64),
                          np.stack(valid, 1) if valid else np.zeros((HORIZON_STEPS, 0), bool))

    def lights(self, t0: int) -> TrafficLights:
        states = np.full((HORIZON_STEPS, len(self.light_ids)), LIGHT_STATES.index("unknown"), dtype=np.uint8)
        for k in range(HORIZON_STEPS):
            i = _latest(self.log.light_times, t0 + int(round(k * STEP_S * 1e9)))
            if i is not None and len(self.light_ids):
                states[k] = self.light_codes[i]
        return TrafficLights(self.light_ids, states)


def cut_scenes(log: L.LogReader, split: str, *, stride: int = 1, map_radius: float = 100.0) -> Iterator[Scene]:
    idx = _LogIndex(log)
    front = log.front_frames
    sec = 1_000_000_000
    first_pose, last_pose = int(log.pose_times[0]), int(log.pose_times[-1])
    last_agents = max((int(tr.times[-1]) for tr in log.tracks.values()), default=last_pose)
    anchors = []
    for i, t in enumerate(front):
        t = int(t)
        if t + int(HISTORY_S[0] * sec) < first_pose - MATCH_NS or t + 4 * sec > last_pose + MATCH_NS:
            continue
        if t + 4 * sec > max(last_agents, int(log.dyn_times[-1])) + MATCH_NS:
            continue
        fut = [_nearest(front, t + int(s * sec)) for s in FUTURE_S]
        if any(f is None for f in fut):
            continue
        anchors.append((i, t, fut))
    for i, t, fut in anchors[::stride]:
        origin = _interp_poses(log, np.array([t]))[0]
        hist_g = _interp_poses(log, t + (np.array(HISTORY_S) * sec).astype(np.int64))
        fut_g = _interp_poses(log, t + (np.array(FUTURE_S) * sec).astype(np.int64))
        images = {}
        for name in log.camera_names:
            cam = log.cameras[name]
            j = _nearest(cam.times, t)
            if j is None:
                raise log.error(L.image_topic(name), t, "no frame within 60 ms of the front camera frame")
            images[name] = cam.jpegs[j]
        d = _nearest(log.dyn_times, t)
        if d is None:
            raise log.error(L.DYNAMICS_TOPIC, t, "no ego dynamics within 60 ms of the frame")
        c = _latest(log.cmd_times, t)
        if c is None:
            raise log.error(L.COMMAND_TOPIC, t, "no driving command at or before the frame")
        command = log.commands[c]
        vel, acc = log.velocity[d], log.acceleration[d]
        status = np.concatenate([vel, acc, command_one_hot(command)]).astype(np.float32)
        steps = t + np.round(np.arange(HORIZON_STEPS) * STEP_S * sec).astype(np.int64)
        poses10 = _interp_poses(log, steps)
        q = (steps - log.start_ns) / 1e9
        dt = (log.dyn_times - log.start_ns) / 1e9
        v10 = np.interp(q, dt, np.hypot(log.velocity[:, 0], log.velocity[:, 1]))
        a10 = np.interp(q, dt, log.acceleration[:, 0])
        w10 = np.interp(q, dt, log.yaw_rate)
        yield Scene(
            log_id=log.log_id,
            token=scene_token(log.log_id, t),
            timestamp_ns=t,
            split=split,
            camera_names=log.camera_names,
            images=images,
            future_front=tuple(front_jpeg for front_jpeg in (log.cameras["front"].jpegs[f] for f in fut)),
            calibrations=idx.calibrations,
            ego_history=to_local(hist_g, origin).astype(np.float32),
            ego_status=status,
            command=command if command in COMMANDS else "unknown",
            instruction=log.instructions[c],
            target=to_local(fut_g, origin).astype(np.float32),
            ego_pose=origin,
            ego_velocity=np.asarray(vel, dtype=np.float64),
            ego_acceleration=np.asarray(acc, dtype=np.float64),
            vehicle=log.vehicle,
            map_elements=idx.near(origin[:2], map_radius),
            route_lane_ids=log.route_lane_ids,
            route_centerline=idx.route_centerline,
            agents=idx.agents(t),
            traffic_lights=idx.lights(t),
            human_trajectory=fut_g,
            past_human_trajectory=np.concatenate([hist_g, origin[None]], 0),
            ego_states_10hz=np.c_[(steps - t) / 1e9, poses10, v10, a10, w10],
        )
