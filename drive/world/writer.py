"""Generate a folder of synthetic MCAP logs plus `log_set.json`, in parallel across logs.

Each log depends only on (seed, index): its recipe comes from the scenario cycle by its
index, its details from `SeedSequence([seed, index])`, so the same seed gives
byte-identical files regardless of the number of workers.  `simulate` runs a log's world
and records it (its event windows measured on that record); `generate_log` draws and
writes it.  Workers are started with `spawn` (safe beside torch, torchrl and opencv);
each returns its bytes and the parent writes them atomically, then deals the splits
within the strata.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from drive.logs import reader as L
from drive.logs.logset import SCENARIO_EVENTS, assign_stratified_splits, check_split_fractions
from drive.world.events import Frame, event_windows
from drive.world.scenarios import Recipe, recipe_for
from drive.world.sim import Scenario

LOG_SET_FILE = "log_set.json"
LOG_SET_FORMAT = "brainwam.log-set"
LOG_SET_VERSION = 1
BASE_TIME_NS = 1_700_000_000 * 1_000_000_000
STATE_HZ = 10
CAMERA_HZ = 2
GENERATOR = "brainwam-synthetic-world/2"  # 2: scenarios by design, stratified fixed splits
WARMUP_S = 3.0
SPLIT_FRACTIONS = (0.6, 0.2, 0.2)  # train, val, test


@dataclass(frozen=True)
class WorldConfig:
    seconds: float = 20.0
    width: int = 128  # camera frame width (px)
    height: int = 64
    views: int = 1  # 1: front; 3: front, left, right
    jpeg_quality: int = 90

    def check(self) -> None:
        from base.errors import UserError

        if not (6.5 <= self.seconds <= 600):
            raise UserError(f"world: seconds must be in [6.5, 600] (a scene needs 6 s), got {self.seconds}")
        if self.width < 16 or self.height < 16 or self.width % 16 or self.height % 16:
            raise UserError(f"world: camera size {self.width}x{self.height} must be multiples of 16, >= 16")
        if self.views not in (1, 3):
            raise UserError(f"world: views must be 1 or 3, got {self.views}")
        if not (10 <= self.jpeg_quality <= 100):
            raise UserError(f"world: jpeg_quality must be in [10, 100], got {self.jpeg_quality}")


def log_id_for(seed: int, index: int) -> str:
    return f"synth-s{seed}-{index:05d}"


_TEMPLATES = {
    "turn": (
        "Turn {d} at the intersection ahead.",
        "At the next intersection, turn {d}.",
        "Take the {d} turn at the junction.",
    ),
    "through": (
        "Go straight through the intersection.",
        "Continue straight at the junction.",
        "Cross the intersection and keep going straight.",
    ),
    "bend": (
        "Follow the road as it bends to the {d}.",
        "Stay in your lane through the {d} curve.",
        "Keep following the road around the {d} bend.",
    ),
    "lane": ("Keep driving in your lane.", "Follow the current lane.", "Continue along this road."),
}


def _command(scn, s_front: float, variant: int) -> tuple[str, str]:
    """The NAVSIM command from the route, and the instruction that says it in words."""
    if scn.junction_s is not None:
        conn_end = scn.world.ego.route.lanes[1][2]
        ahead = scn.junction_s - s_front
        if ahead < 60.0 and s_front < conn_end:
            if scn.turn == "straight":
                return "straight", _TEMPLATES["through"][variant]
            return scn.turn, _TEMPLATES["turn"][variant].format(d=scn.turn)
        return "straight", _TEMPLATES["lane"][variant]
    if scn.bend is not None:
        return "straight", _TEMPLATES["bend"][variant].format(d=scn.bend)
    return "straight", _TEMPLATES["lane"][variant]


def _bgr(color: tuple[float, float, float]) -> tuple[int, int, int]:
    r, g, b = color
    return (int(b * 255), int(g * 255), int(r * 255))


@dataclass
class Simulation:
    """One log's world, simulated and recorded (nothing drawn yet)."""

    seed: int
    index: int
    seconds: float
    recipe: Recipe
    scenario: Scenario
    variant: int  # which phrasing of the instructions
    frames: list[Frame]
    windows: list[tuple[str, int, int]]  # (event, first step, last step)

    @property
    def events(self) -> list[str]:
        """The events the log shows (each has a window): the staged one first, then the
        others in the contract's order."""
        found = {w[0] for w in self.windows}
        first = [self.recipe.event] if self.recipe.event in found else []
        return first + [e for e in SCENARIO_EVENTS if e in found and e != self.recipe.event]


def simulate(seed: int, index: int, seconds: float) -> Simulation:
    """Build log `index`'s scenario (its recipe from the cycle, its details from
    SeedSequence([seed, index])), run the warm-up, and record every 10 Hz step."""
    from drive.world.layout import make_layout
    from drive.world.sim import DT, populate

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))
    recipe = recipe_for(index)
    length = 12.0 * (seconds + 6.0) + 40.0
    world_map = make_layout(recipe.layout, rng, length, bend_to=recipe.turn if recipe.layout == "curve" else None)
    scn = populate(world_map, rng, seconds, WARMUP_S, recipe)
    variant = int(rng.integers(3))
    world = scn.world
    ego = world.ego
    # Run the traffic for a while before recording, so the log starts mid-motion rather
    # than on spawn transients (the first scene's history is then already smooth).
    for _ in range(int(round(WARMUP_S / DT))):
        world.step()
    n_steps = int(round(seconds * STATE_HZ))
    frames: list[Frame] = []
    gone: list[str] = []
    for step in range(n_steps + 1):
        pose = ego.pose()
        vehicles = []
        for v in world.vehicles:
            if v.alive:
                c = v.center_pose()
                vehicles.append((v.id, float(c[0]), float(c[1]), float(c[2]), float(v.v), float(v.a)))
        peds = []
        for p in world.pedestrians:
            vel = p.velocity
            peds.append((p.id, float(p.pos[0]), float(p.pos[1]), p.heading, float(vel[0]), float(vel[1])))
        frames.append(
            Frame(
                t=world.t,
                ego=(
                    float(pose[0]),
                    float(pose[1]),
                    float(pose[2]),
                    float(ego.s),
                    float(ego.v),
                    float(ego.a),
                    float(ego.route.path.kappa_at(ego.s)),
                ),
                lights=tuple(world.signals.state(g, world.t) for g in range(world_map.n_groups)),
                vehicles=tuple(vehicles),
                pedestrians=tuple(peds),
                gone=tuple(gone),
            )
        )
        if step < n_steps:
            gone = world.step()
            assert abs(world.t - WARMUP_S - (step + 1) * DT) < 1e-6
    return Simulation(int(seed), int(index), float(seconds), recipe, scn, variant, frames, event_windows(scn, frames))


def generate_log(seed: int, index: int, cfg: WorldConfig) -> tuple[bytes, dict]:
    """Simulate, render and write one log; returns its bytes and its manifest entry."""
    import cv2

    from drive.logs.vehicle import EGO
    from drive.logs.writer import LogWriter, quat_from_yaw
    from drive.world.render import Box, Renderer, StaticScene, camera_rig, signal_boxes

    cv2.setNumThreads(0)
    sim = simulate(seed, index, cfg.seconds)
    scn = sim.scenario
    world = scn.world
    world_map = world.map
    kind = world_map.layout
    log_id = log_id_for(seed, index)

    w = LogWriter()
    w.metadata(
        L.LOG_INFO_METADATA,
        {
            "log_id": log_id,
            "generator": GENERATOR,
            "seed": str(seed),
            "index": str(index),
            "layout": kind,
            "route_turn": scn.turn,
            "state_hz": str(STATE_HZ),
            "camera_hz": str(CAMERA_HZ),
            "vehicle": json.dumps(EGO.to_json(), sort_keys=True),
        },
    )
    t0 = BASE_TIME_NS
    w.json(L.MAP_TOPIC, "brainwam.Map", world_map.to_json(), t0)
    # the route as NAVSIM gives it too: the roadblocks of the ego's lanes, in order
    blocks = list(dict.fromkeys(world_map.lanes[k].roadblock for k in scn.ego_lanes))
    w.json(
        L.ROUTE_TOPIC,
        "brainwam.Route",
        {"timestamp_ns": t0, "lane_ids": scn.ego_lanes, "roadblock_ids": blocks},
        t0,
    )
    rig = camera_rig(cfg.views, cfg.width, cfg.height)
    renderers = [Renderer(spec) for spec in rig]
    for spec in rig:
        w.transform(L.EGO_FRAME, L.camera_frame(spec.name), (spec.x, 0.0, spec.z), spec.quaternion(), t0)
    static = StaticScene(world_map)
    signalised = [(lid, lane.signal_group) for lid, lane in world_map.lanes.items() if lane.signal_group is not None]
    vehicles = {v.id: v for v in world.vehicles}
    pedestrians = {p.id: p for p in world.pedestrians}

    frame_every = STATE_HZ // CAMERA_HZ
    for step, f in enumerate(sim.frames):
        t_ns = t0 + step * 100_000_000
        x, y, heading, s, v, a, kappa = f.ego
        pose = np.array([x, y, heading])
        w.transform(L.MAP_FRAME, L.EGO_FRAME, (x, y, 0.0), quat_from_yaw(heading), t_ns)
        w.json(
            L.DYNAMICS_TOPIC,
            "brainwam.EgoDynamics",
            {
                "timestamp_ns": t_ns,
                "frame_id": L.EGO_FRAME,
                "velocity": [round(v, 5), 0.0],
                "acceleration": [round(a, 5), round(v * v * kappa, 5)],
                "yaw_rate": round(v * kappa, 6),
            },
            t_ns,
        )
        command, instruction = _command(scn, s + world.ego.front, sim.variant)
        w.json(
            L.COMMAND_TOPIC,
            "brainwam.DrivingCommand",
            {"timestamp_ns": t_ns, "command": command, "instruction": instruction},
            t_ns,
        )
        w.json(
            L.LIGHTS_TOPIC,
            "brainwam.TrafficLightStates",
            {
                "timestamp_ns": t_ns,
                "states": [{"lane_connector_id": lid, "state": f.lights[g]} for lid, g in signalised],
            },
            t_ns,
        )
        entities, boxes = [], []
        for vid, cx, cy, ch, vv, va in f.vehicles:
            veh = vehicles[vid]
            entities.append(
                {
                    "id": vid,
                    "category": "vehicle",
                    "x": cx,
                    "y": cy,
                    "heading": ch,
                    "length": veh.length,
                    "width": veh.width,
                    "height": veh.height,
                    "vx": vv * np.cos(ch),
                    "vy": vv * np.sin(ch),
                    "color": veh.color,
                }
            )
            boxes.append(Box(cx, cy, ch, veh.length, veh.width, veh.height, _bgr(veh.color), brake=va < -0.5))
        for pid, px, py, ph, pvx, pvy in f.pedestrians:
            p = pedestrians[pid]
            entities.append(
                {
                    "id": pid,
                    "category": "pedestrian",
                    "x": px,
                    "y": py,
                    "heading": ph,
                    "length": p.length,
                    "width": p.width,
                    "height": p.height,
                    "vx": pvx,
                    "vy": pvy,
                    "color": p.color,
                }
            )
            boxes.append(Box(px, py, ph, p.length, p.width, p.height, _bgr(p.color)))
        for o in world.statics:
            entities.append(
                {
                    "id": o.id,
                    "category": o.category,
                    "x": float(o.pos[0]),
                    "y": float(o.pos[1]),
                    "heading": o.heading,
                    "length": o.length,
                    "width": o.width,
                    "height": o.height,
                    "vx": 0.0,
                    "vy": 0.0,
                    "color": o.color,
                }
            )
            boxes.append(Box(o.pos[0], o.pos[1], o.heading, o.length, o.width, o.height, _bgr(o.color)))
        w.agents(entities, list(f.gone), t_ns)
        if step % frame_every == 0:
            boxes += signal_boxes(static, f.lights.__getitem__)
            for spec, r in zip(rig, renderers):
                img = r.render(pose, static, boxes)
                ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
                if not ok:
                    raise RuntimeError("JPEG encoding failed")
                w.calibration(spec.name, spec.width, spec.height, spec.K, t_ns)
                w.image(spec.name, jpg.tobytes(), t_ns)
    data = w.finish()
    speeds = [f.ego[4] for f in sim.frames]
    accels = [f.ego[5] for f in sim.frames]
    entry = {
        "log_id": log_id,
        "file": f"{log_id}.mcap",
        "bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
        "layout": kind,
        "route_turn": scn.turn,
        "seconds": cfg.seconds,
        "agents": len(world.vehicles) + len(world.pedestrians) + len(world.statics),
        "ego_min_speed": round(min(speeds), 3),
        "ego_max_decel": round(max(-a for a in accels), 3),
        "scenario": {"layout": kind, "turn": scn.turn, "events": sim.events},
        "event_windows": [
            {"event": e, "start_ns": t0 + a * 100_000_000, "end_ns": t0 + b * 100_000_000} for e, a, b in sim.windows
        ],
        "stratum": sim.recipe.stratum,
    }
    return data, entry


def _job(args: tuple[int, int, WorldConfig]) -> tuple[bytes, dict]:
    return generate_log(*args)


def generate(
    out_dir: str | Path,
    logs: int,
    seconds: float,
    seed: int,
    workers: int = 1,
    *,
    width: int = 128,
    height: int = 64,
    views: int = 1,
    jpeg_quality: int = 90,
    split_fractions: tuple[float, float, float] | list[float] = SPLIT_FRACTIONS,
) -> dict:
    """Write `logs` logs of `seconds` each into `out_dir`, plus log_set.json; returns it.

    Each log's split (train / val / test) is fixed in log_set.json, dealt within its
    stratum (drive.logs.logset.assign_stratified_splits) by `split_fractions`."""
    from artifacts.atomic import write_bytes, write_json
    from base.errors import UserError

    if logs < 1:
        raise UserError(f"world: logs must be >= 1, got {logs}")
    if workers < 1:
        raise UserError(f"world: workers must be >= 1, got {workers}")
    fractions = check_split_fractions(split_fractions, "world")
    cfg = WorldConfig(float(seconds), int(width), int(height), int(views), int(jpeg_quality))
    cfg.check()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(int(seed), i, cfg) for i in range(logs)]
    entries = []
    if workers == 1 or logs == 1:
        results = map(_job, jobs)
        for data, entry in results:
            write_bytes(out / entry["file"], data)
            entries.append(entry)
    else:
        with mp.get_context("spawn").Pool(min(workers, logs)) as pool:
            for data, entry in pool.imap(_job, jobs):
                write_bytes(out / entry["file"], data)
                entries.append(entry)
    splits = assign_stratified_splits({e["log_id"]: e["stratum"] for e in entries}, int(seed), fractions)
    for e in entries:
        e["split"] = splits[e["log_id"]]
    manifest = {
        "format": LOG_SET_FORMAT,
        "version": LOG_SET_VERSION,
        "generator": GENERATOR,
        "seed": int(seed),
        "config": asdict(cfg),
        "split_fractions": list(fractions),
        "state_hz": STATE_HZ,
        "camera_hz": CAMERA_HZ,
        "logs": entries,
    }
    write_json(out / LOG_SET_FILE, manifest)
    return manifest
