"""What one scene's metric cache holds: everything the PDM scorer consumes.

Frames and units (SI throughout: metres, seconds, radians, m/s, m/s^2):

- **Global frame**: the map's planar frame. Every map polygon, centreline, agent pose and
  the ego's initial pose are global. Headings are counter-clockwise from +x.
- **Rear-axle frame**: the ego's frame at t0, origin at the rear-axle centre, x forward,
  y left. Planned trajectories (the agent's, the human's, PDM-Closed's) are (N, 3) arrays
  of (x, y, heading) in this frame at t = dt, 2 dt, ... N dt, without the t0 pose
  (0, 0, 0); NAVSIM's default is 8 poses at 0.5 s.
- **Ego-local vectors**: the ego's velocity and acceleration are in its own frame
  (x = longitudinal, y = lateral) at the rear axle, as nuPlan's `rear_axle_velocity_2d`.
- **Agent boxes** are given by their centre pose (global) and (length, width, height);
  agent velocities are global (vx, vy).
- **Time**: simulation and observation steps are 0.1 s apart starting at t0 (step 0).
  41 steps cover 0..4 s (NAVSIM v2); 51 steps (0..5 s) let v1.1's TTC look ahead past
  4 s exactly as NAVSIM v1.1 does. Past ego states carry times relative to t0 (<= 0).

State arrays (ego initial state, past states, simulated states) use the 11 fields of
`STATE_FIELDS`, in that order.

Storage: `SceneInputs.to_arrays()` returns (dict of numpy arrays, JSON-able header);
`from_arrays()` inverts it and checks every key and shape. `save()`/`load()` put both in
one safetensors file, the header as JSON in its metadata. Nothing is pickled.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from base.errors import UserError
from drive.logs.vehicle import VehicleParams

STATE_FIELDS: tuple[str, ...] = (
    "x",  # global rear-axle x [m]
    "y",  # global rear-axle y [m]
    "heading",  # [rad]
    "vx",  # rear-axle velocity, ego frame, longitudinal [m/s]
    "vy",  # lateral [m/s]
    "ax",  # rear-axle acceleration, ego frame [m/s^2]
    "ay",
    "steering_angle",  # front tyre angle [rad]
    "steering_rate",  # [rad/s]
    "yaw_rate",  # [rad/s]
    "yaw_acceleration",  # [rad/s^2]
)
N_STATE = len(STATE_FIELDS)

# Categories that are agents (a collision with one costs NC 0) and static objects (0.5).
AGENT_CATEGORIES: tuple[str, ...] = ("vehicle", "pedestrian", "bicycle")
STATIC_CATEGORIES: tuple[str, ...] = ("static", "traffic_cone", "barrier", "czone_sign", "generic_object")
CATEGORIES: tuple[str, ...] = AGENT_CATEGORIES + STATIC_CATEGORIES

# Drivable-area types (as drive/logs/schemas.py) and those NAVSIM's DAC counts as drivable
# (ROADBLOCK, CARPARK_AREA; with INTERSECTION polygons, which are given separately).
DRIVABLE_AREA_TYPES: tuple[str, ...] = ("roadblock", "car_park", "generic")
DAC_DRIVABLE_TYPES: tuple[str, ...] = ("roadblock", "car_park")

SIM_DT_S = 0.1
SIM_STEPS = 41
# 2: the simulated states of PDM-Closed's and the human's plans (`pdm_closed_states`,
# `human_states`), so that the scorer simulates neither again for every plan it scores.
# 3: NAVSIM's simulation (`simulation`; its zero initial steering and yaw rate).
# 4: NAVSIM's PDM-Closed (drive/pdm/closed.py): its plan, and the rollout of its reference
# per scoring version that EP is normalised with (`pdm_closed_reference_states`).
FORMAT_VERSION = 4
# drive/pdm/simulate.py: "navsim" (the default) or "nuplan_lqr".
SIMULATIONS: tuple[str, ...] = ("navsim", "nuplan_lqr")
# Scoring versions with a PDM-Closed reference of their own (drive/pdm/closed.py).
PDM_CLOSED_VERSIONS: tuple[str, ...] = ("v1", "v2")


class SceneInputError(UserError):
    """A scene's metric-cache contents are malformed."""


def _fail(where: str, what: str) -> SceneInputError:
    return SceneInputError(f"{where}: {what}" if where else what)


def _as_float(a: Any, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, arr.shape)):
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise SceneInputError(f"{name}: expected shape {want}, got {'x'.join(map(str, arr.shape)) or 'scalar'}")
    if not np.isfinite(arr).all():
        raise SceneInputError(f"{name}: contains NaN or infinite values")
    return arr


def _ids(ids: Any, name: str) -> tuple[str, ...]:
    out = tuple(str(i) for i in ids)
    if len(set(out)) != len(out):
        raise SceneInputError(f"{name}: duplicate ids")
    return out


@dataclass(frozen=True)
class EgoState:
    """The ego at t0: global rear-axle pose and ego-frame dynamics."""

    x: float
    y: float
    heading: float
    vx: float
    vy: float = 0.0
    ax: float = 0.0
    ay: float = 0.0
    steering_angle: float = 0.0
    steering_rate: float = 0.0
    yaw_rate: float = 0.0
    yaw_acceleration: float = 0.0

    def __post_init__(self) -> None:
        for name in STATE_FIELDS:
            if not math.isfinite(float(getattr(self, name))):
                raise SceneInputError(f"ego.{name}: not a finite number")

    def to_array(self) -> np.ndarray:
        return np.array([float(getattr(self, n)) for n in STATE_FIELDS], dtype=np.float64)

    @classmethod
    def from_array(cls, a: Any) -> EgoState:
        arr = _as_float(a, (N_STATE,), "ego.state")
        return cls(*map(float, arr))


@dataclass(frozen=True)
class EgoHistory:
    """Logged ego states before t0 (NAVSIM: 4 at 2 Hz, t = -1.5 ... 0 s)."""

    times_s: np.ndarray  # (P,) relative to t0, strictly increasing
    states: np.ndarray  # (P, 11), STATE_FIELDS

    def __post_init__(self) -> None:
        t = _as_float(self.times_s, (None,), "human_past.times_s")
        s = _as_float(self.states, (len(t), N_STATE), "human_past.states")
        if len(t) < 2 or not (np.diff(t) > 0).all():
            raise SceneInputError("human_past.times_s: needs >= 2 strictly increasing times")
        object.__setattr__(self, "times_s", t)
        object.__setattr__(self, "states", s)


@dataclass(frozen=True)
class Polygons:
    """Simple polygons (exterior ring only; a region with a hole is several polygons)."""

    ids: tuple[str, ...]
    rings: tuple[np.ndarray, ...]  # each (K, 2), K >= 3, global

    def __post_init__(self) -> None:
        ids = _ids(self.ids, "polygons.ids")
        if len(ids) != len(self.rings):
            raise SceneInputError(f"polygons: {len(ids)} ids for {len(self.rings)} rings")
        rings = tuple(_as_float(r, (None, 2), f"polygon {i}") for i, r in zip(ids, self.rings))
        for i, r in zip(ids, rings):
            if len(r) < 3:
                raise SceneInputError(f"polygon {i}: needs >= 3 vertices, got {len(r)}")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "rings", rings)

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class Lanes:
    """Lanes or lane connectors: polygon, centreline in driving direction, speed limit."""

    ids: tuple[str, ...]
    polygons: tuple[np.ndarray, ...]  # each (K, 2), global
    centerlines: tuple[np.ndarray, ...]  # each (M, 2), M >= 2, in the lane's direction
    speed_limits_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (L,), NaN = unknown

    def __post_init__(self) -> None:
        poly = Polygons(self.ids, self.polygons)
        if len(self.centerlines) != len(poly.ids):
            raise SceneInputError(f"lanes: {len(poly.ids)} ids for {len(self.centerlines)} centrelines")
        cls = tuple(_as_float(c, (None, 2), f"centerline {i}") for i, c in zip(poly.ids, self.centerlines))
        for i, c in zip(poly.ids, cls):
            if len(c) < 2:
                raise SceneInputError(f"centerline {i}: needs >= 2 points")
        sl = np.asarray(self.speed_limits_mps, dtype=np.float64)
        if sl.size == 0:
            sl = np.full(len(poly.ids), np.nan)
        if sl.shape != (len(poly.ids),):
            raise SceneInputError(f"lanes.speed_limits_mps: expected {len(poly.ids)} values, got {sl.shape}")
        object.__setattr__(self, "ids", poly.ids)
        object.__setattr__(self, "polygons", poly.rings)
        object.__setattr__(self, "centerlines", cls)
        object.__setattr__(self, "speed_limits_mps", sl)

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class MapData:
    """Drivable areas (roadblocks, car parks, generic), lanes, connectors, intersections.

    DAC's drivable set is NAVSIM's (`PDMDrivableMap`): roadblock and car-park areas plus
    intersections. A footprint corner counts as drivable if it lies strictly inside one
    of those polygons (the boundary is outside), so lanes must be covered by them.
    Generic drivable areas are carried but never drivable; roadblock connectors are not
    map data here at all. `drivable_area_types` gives each area's type (one of
    `DRIVABLE_AREA_TYPES`, aligned with `drivable_areas.ids`); None means the caller
    already chose NAVSIM's set and every area given counts.
    """

    drivable_areas: Polygons
    lanes: Lanes
    lane_connectors: Lanes
    intersections: Polygons
    drivable_area_types: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        clash = set(self.lanes.ids) & set(self.lane_connectors.ids)
        if clash:
            raise SceneInputError(f"map: id {sorted(clash)[0]!r} is both a lane and a lane connector")
        if self.drivable_area_types is not None:
            types = tuple(str(t) for t in self.drivable_area_types)
            if len(types) != len(self.drivable_areas):
                raise SceneInputError(
                    f"map.drivable_area_types: {len(types)} types for {len(self.drivable_areas)} drivable areas"
                )
            for i, t in zip(self.drivable_areas.ids, types):
                if t not in DRIVABLE_AREA_TYPES:
                    raise SceneInputError(
                        f"map.drivable_area_types: area {i!r} has unknown type {t!r}, "
                        f"expected one of {list(DRIVABLE_AREA_TYPES)}"
                    )
            object.__setattr__(self, "drivable_area_types", types)

    @property
    def dac_drivable_mask(self) -> np.ndarray:
        """(D,) bool: which drivable areas are in DAC's drivable set."""
        if self.drivable_area_types is None:
            return np.ones(len(self.drivable_areas), dtype=bool)
        return np.array([t in DAC_DRIVABLE_TYPES for t in self.drivable_area_types], dtype=bool)


@dataclass(frozen=True)
class Route:
    """On-route lane and connector ids and the route centreline (global, driving order)."""

    lane_ids: tuple[str, ...]
    centerline: np.ndarray  # (M, 2), M >= 2

    def __post_init__(self) -> None:
        object.__setattr__(self, "lane_ids", tuple(str(i) for i in self.lane_ids))
        c = _as_float(self.centerline, (None, 2), "route.centerline")
        if len(c) < 2 or float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()) <= 0:
            raise SceneInputError("route.centerline: needs >= 2 distinct points")
        object.__setattr__(self, "centerline", c)


@dataclass(frozen=True)
class Agents:
    """Other objects at the simulation steps (10 Hz from t0): box centre pose, velocity."""

    track_ids: tuple[str, ...]
    categories: tuple[str, ...]  # each one of CATEGORIES
    sizes: np.ndarray  # (A, 3) length, width, height
    poses: np.ndarray  # (A, T, 3) global centre x, y, heading
    velocities: np.ndarray  # (A, T, 2) global vx, vy
    valid: np.ndarray  # (A, T) bool: the object exists at that step

    def __post_init__(self) -> None:
        ids = _ids(self.track_ids, "agents.track_ids")
        n = len(ids)
        cats = tuple(str(c) for c in self.categories)
        if len(cats) != n:
            raise SceneInputError(f"agents.categories: {len(cats)} for {n} tracks")
        for i, c in zip(ids, cats):
            if c not in CATEGORIES:
                raise SceneInputError(f"agents.categories: track {i} has unknown category {c!r}")
        sizes = _as_float(self.sizes, (n, 3), "agents.sizes")
        if (sizes[:, :2] <= 0).any():
            raise SceneInputError("agents.sizes: length and width must be positive")
        valid = np.asarray(self.valid, dtype=bool)
        if valid.ndim != 2 or valid.shape[0] != n:
            raise SceneInputError(f"agents.valid: expected shape {n}xT, got {valid.shape}")
        t = valid.shape[1]
        if n and t < SIM_STEPS:
            raise SceneInputError(f"agents: {t} steps, need >= {SIM_STEPS} (0..4 s at 10 Hz)")
        poses = np.asarray(self.poses, dtype=np.float64)
        vel = np.asarray(self.velocities, dtype=np.float64)
        if poses.shape != (n, t, 3):
            raise SceneInputError(f"agents.poses: expected shape {n}x{t}x3, got {poses.shape}")
        if vel.shape != (n, t, 2):
            raise SceneInputError(f"agents.velocities: expected shape {n}x{t}x2, got {vel.shape}")
        if not (np.isfinite(poses[valid]).all() and np.isfinite(vel[valid]).all()):
            raise SceneInputError("agents: NaN or infinite pose/velocity at a valid step")
        object.__setattr__(self, "track_ids", ids)
        object.__setattr__(self, "categories", cats)
        object.__setattr__(self, "sizes", sizes)
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "velocities", vel)
        object.__setattr__(self, "valid", valid)

    @property
    def num_steps(self) -> int:
        return int(self.valid.shape[1])

    @classmethod
    def empty(cls, steps: int = SIM_STEPS) -> Agents:
        return cls(
            (), (), np.zeros((0, 3)), np.zeros((0, steps, 3)), np.zeros((0, steps, 2)), np.zeros((0, steps), bool)
        )


@dataclass(frozen=True)
class TrafficLights:
    """Ids of lane connectors whose light is red, per simulation step (10 Hz from t0)."""

    red_connector_ids: tuple[tuple[str, ...], ...]  # length >= 41, or empty: no lights

    def __post_init__(self) -> None:
        steps = tuple(tuple(str(i) for i in s) for s in self.red_connector_ids)
        if steps and len(steps) < SIM_STEPS:
            raise SceneInputError(f"traffic_lights: {len(steps)} steps, need >= {SIM_STEPS} or none")
        object.__setattr__(self, "red_connector_ids", steps)

    def red_at(self, step: int) -> tuple[str, ...]:
        if not self.red_connector_ids:
            return ()
        return self.red_connector_ids[min(step, len(self.red_connector_ids) - 1)]


def _plan(a: Any, name: str) -> np.ndarray:
    arr = _as_float(a, (None, 3), name)
    if len(arr) < 1:
        raise SceneInputError(f"{name}: needs >= 1 pose")
    return arr


@dataclass(frozen=True)
class SceneInputs:
    """One scene's metric cache: the scorer's only input besides the plan."""

    token: str
    timestamp_s: float  # log time of t0, orders frames of one log (EC pairs frames 0.5 s apart)
    ego: EgoState
    map: MapData
    route: Route
    agents: Agents
    traffic_lights: TrafficLights = field(default_factory=lambda: TrafficLights(()))
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    human_future: np.ndarray | None = None  # (8, 3) rear-axle frame, 0.5 s apart
    human_past: EgoHistory | None = None
    pdm_closed_trajectory: np.ndarray | None = None  # (N, 3) rear-axle frame, 0.5 s apart
    plan_interval_s: float = 0.5  # spacing of human_future and pdm_closed_trajectory
    # The simulated states (41, 11) of pdm_closed_trajectory and of human_future (as
    # drive.pdm.scorer.simulate_plan gives them), each only with its plan.
    pdm_closed_states: np.ndarray | None = None
    human_states: np.ndarray | None = None
    # What EP is normalised with, per version ("v1", "v2"): the (41, 11) simulated states
    # of NAVSIM's PDM-Closed reference (its 0.1 s trajectory, drive/pdm/closed.py) planned
    # with that version's rules. Without them, the states of pdm_closed_trajectory.
    pdm_closed_reference_states: dict[str, np.ndarray] | None = None
    # How plans are simulated (drive/pdm/simulate.py SIMULATIONS): the cached states above
    # were simulated so, and every plan scored against them is.
    simulation: str = "navsim"

    def __post_init__(self) -> None:
        if self.simulation not in SIMULATIONS:
            raise SceneInputError(f"simulation: {self.simulation!r} is not one of {', '.join(SIMULATIONS)}")
        if self.human_future is not None:
            object.__setattr__(self, "human_future", _plan(self.human_future, "human_future"))
        if self.pdm_closed_trajectory is not None:
            object.__setattr__(
                self, "pdm_closed_trajectory", _plan(self.pdm_closed_trajectory, "pdm_closed_trajectory")
            )
        for name, plan in (("pdm_closed_states", "pdm_closed_trajectory"), ("human_states", "human_future")):
            states = getattr(self, name)
            if states is None:
                continue
            if getattr(self, plan) is None:
                raise SceneInputError(f"{name}: given without {plan}")
            states = _as_float(states, (SIM_STEPS, N_STATE), name)
            if not np.array_equal(states[0], self.ego.to_array()):
                raise SceneInputError(f"{name}: the first state is not the ego state")
            object.__setattr__(self, name, states)
        if self.pdm_closed_reference_states is not None:
            refs = {}
            for version, states in dict(self.pdm_closed_reference_states).items():
                name = f"pdm_closed_reference_states.{version}"
                if version not in PDM_CLOSED_VERSIONS:
                    raise SceneInputError(f"{name}: not a scoring version ({', '.join(PDM_CLOSED_VERSIONS)})")
                states = _as_float(states, (SIM_STEPS, N_STATE), name)
                if not np.array_equal(states[0], self.ego.to_array()):
                    raise SceneInputError(f"{name}: the first state is not the ego state")
                refs[version] = states
            object.__setattr__(self, "pdm_closed_reference_states", refs)
        if not (math.isfinite(self.plan_interval_s) and self.plan_interval_s > 0):
            raise SceneInputError(f"plan_interval_s: must be positive, got {self.plan_interval_s}")
        known = set(self.map.lane_connectors.ids)
        for step, ids in enumerate(self.traffic_lights.red_connector_ids):
            for i in ids:
                if i not in known:
                    raise SceneInputError(f"traffic_lights: step {step} names unknown lane connector {i!r}")

    @property
    def time_us(self) -> int:
        """t0 as NAVSIM's microsecond time point (log timestamps are whole microseconds;
        a float of seconds holds them to well under half of one)."""
        return round(self.timestamp_s * 1e6)

    def with_pdm_closed(self, trajectory: np.ndarray, states: np.ndarray | None = None) -> SceneInputs:
        """A new PDM-Closed plan; its simulated states (if given) must be that plan's. The
        plan then normalises EP (NAVSIM's reference states are dropped)."""
        return replace(
            self,
            pdm_closed_trajectory=np.asarray(trajectory, dtype=np.float64),
            pdm_closed_states=states,
            pdm_closed_reference_states=None,
        )

    # ---- storage -------------------------------------------------------------------
    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        arrays: dict[str, np.ndarray] = {"ego.state": self.ego.to_array()}
        header: dict[str, Any] = {
            "format": FORMAT_VERSION,
            "token": self.token,
            "timestamp_s": float(self.timestamp_s),
            "plan_interval_s": float(self.plan_interval_s),
            "simulation": self.simulation,
            "vehicle": asdict(self.vehicle),
            "state_fields": list(STATE_FIELDS),
        }
        for key, polys in (
            ("map.drivable_areas", self.map.drivable_areas),
            ("map.intersections", self.map.intersections),
        ):
            _pack_rings(arrays, key, polys.rings)
            header[f"{key}.ids"] = list(polys.ids)
        if self.map.drivable_area_types is not None:
            header["map.drivable_areas.types"] = list(self.map.drivable_area_types)
        for key, lanes in (("map.lanes", self.map.lanes), ("map.lane_connectors", self.map.lane_connectors)):
            _pack_rings(arrays, f"{key}.polygons", lanes.polygons)
            _pack_rings(arrays, f"{key}.centerlines", lanes.centerlines)
            arrays[f"{key}.speed_limits_mps"] = lanes.speed_limits_mps.copy()
            header[f"{key}.ids"] = list(lanes.ids)
        header["route.lane_ids"] = list(self.route.lane_ids)
        arrays["route.centerline"] = self.route.centerline.copy()
        header["agents.track_ids"] = list(self.agents.track_ids)
        header["agents.categories"] = list(self.agents.categories)
        arrays["agents.sizes"] = self.agents.sizes.copy()
        arrays["agents.poses"] = self.agents.poses.copy()
        arrays["agents.velocities"] = self.agents.velocities.copy()
        arrays["agents.valid"] = self.agents.valid.astype(np.uint8)
        header["traffic_lights.red_connector_ids"] = [list(s) for s in self.traffic_lights.red_connector_ids]
        if self.human_future is not None:
            arrays["human_future"] = self.human_future.copy()
        if self.human_past is not None:
            arrays["human_past.times_s"] = self.human_past.times_s.copy()
            arrays["human_past.states"] = self.human_past.states.copy()
        if self.pdm_closed_trajectory is not None:
            arrays["pdm_closed_trajectory"] = self.pdm_closed_trajectory.copy()
        for name in ("pdm_closed_states", "human_states"):
            if getattr(self, name) is not None:
                arrays[name] = getattr(self, name).copy()
        for version, states in (self.pdm_closed_reference_states or {}).items():
            arrays[f"pdm_closed_reference_states.{version}"] = states.copy()
        return arrays, header

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], header: dict[str, Any], where: str = "") -> SceneInputs:
        """Rebuild from `to_arrays()` output; `where` (a file name) prefixes every error."""
        try:
            return cls._from_arrays(arrays, header)
        except SceneInputError as e:
            raise _fail(where, str(e)) from None
        except KeyError as e:
            raise _fail(where, f"missing key {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise _fail(where, f"malformed scene inputs ({str(e).splitlines()[0]})") from None

    @classmethod
    def _from_arrays(cls, arrays: dict[str, np.ndarray], header: dict[str, Any]) -> SceneInputs:
        if header.get("format") != FORMAT_VERSION:
            raise SceneInputError(
                f"header.format: scene inputs of format {header.get('format')!r}, this scorer reads "
                f"format {FORMAT_VERSION}: rebuild the metric cache"
            )
        if list(header.get("state_fields", [])) != list(STATE_FIELDS):
            raise SceneInputError("header.state_fields: does not match this scorer's state layout")
        polys = {}
        for key in ("map.drivable_areas", "map.intersections"):
            polys[key] = Polygons(tuple(header[f"{key}.ids"]), _unpack_rings(arrays, key))
        lanes = {}
        for key in ("map.lanes", "map.lane_connectors"):
            lanes[key] = Lanes(
                tuple(header[f"{key}.ids"]),
                _unpack_rings(arrays, f"{key}.polygons"),
                _unpack_rings(arrays, f"{key}.centerlines"),
                arrays[f"{key}.speed_limits_mps"],
            )
        past = None
        if "human_past.times_s" in arrays:
            past = EgoHistory(arrays["human_past.times_s"], arrays["human_past.states"])
        return cls(
            token=str(header["token"]),
            timestamp_s=float(header["timestamp_s"]),
            simulation=str(header["simulation"]),
            ego=EgoState.from_array(arrays["ego.state"]),
            vehicle=VehicleParams.from_json(dict(header["vehicle"])),
            map=MapData(
                polys["map.drivable_areas"],
                lanes["map.lanes"],
                lanes["map.lane_connectors"],
                polys["map.intersections"],
                drivable_area_types=_optional_strings(header.get("map.drivable_areas.types")),
            ),
            route=Route(tuple(header["route.lane_ids"]), arrays["route.centerline"]),
            agents=Agents(
                tuple(header["agents.track_ids"]),
                tuple(header["agents.categories"]),
                arrays["agents.sizes"],
                arrays["agents.poses"],
                arrays["agents.velocities"],
                np.asarray(arrays["agents.valid"]).astype(bool),
            ),
            traffic_lights=TrafficLights(tuple(tuple(s) for s in header["traffic_lights.red_connector_ids"])),
            human_future=arrays.get("human_future"),
            human_past=past,
            pdm_closed_trajectory=arrays.get("pdm_closed_trajectory"),
            plan_interval_s=float(header["plan_interval_s"]),
            pdm_closed_states=arrays.get("pdm_closed_states"),
            human_states=arrays.get("human_states"),
            pdm_closed_reference_states={
                v: arrays[f"pdm_closed_reference_states.{v}"]
                for v in PDM_CLOSED_VERSIONS
                if f"pdm_closed_reference_states.{v}" in arrays
            }
            or None,
        )

    def save(self, path: str | Path) -> None:
        """One safetensors file, header as JSON metadata; written atomically."""
        from safetensors.numpy import save as st_save

        from artifacts.atomic import write_bytes

        arrays, header = self.to_arrays()
        data = st_save(
            {k: np.ascontiguousarray(v) for k, v in arrays.items()}, metadata={"scene_inputs": json.dumps(header)}
        )
        write_bytes(Path(path), data)

    @classmethod
    def load(cls, path: str | Path) -> SceneInputs:
        from safetensors.numpy import load as st_load

        path = Path(path)
        try:
            raw = path.read_bytes()
        except OSError as e:
            raise SceneInputError(f"{path}: cannot read ({e.strerror})") from None
        try:
            arrays = st_load(raw)
            n = int.from_bytes(raw[:8], "little")
            meta = json.loads(raw[8 : 8 + n]).get("__metadata__", {})
            header = json.loads(meta["scene_inputs"])
        except Exception as e:  # safetensors raises its own error types for corrupt files
            raise SceneInputError(f"{path}: not a scene-inputs safetensors file ({type(e).__name__})") from None
        return cls.from_arrays(arrays, header, where=str(path))


def _optional_strings(values: Any) -> tuple[str, ...] | None:
    if values is None:
        return None
    if not isinstance(values, list):
        raise SceneInputError("map.drivable_areas.types: expected a list of strings")
    return tuple(str(v) for v in values)


def _pack_rings(arrays: dict[str, np.ndarray], key: str, rings: tuple[np.ndarray, ...]) -> None:
    # Variable-length rings as one vertex array plus offsets (CSR style).
    lengths = [len(r) for r in rings]
    arrays[f"{key}.vertices"] = np.concatenate(rings, axis=0) if rings else np.zeros((0, 2))
    arrays[f"{key}.offsets"] = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)


def _unpack_rings(arrays: dict[str, np.ndarray], key: str) -> tuple[np.ndarray, ...]:
    verts = np.asarray(arrays[f"{key}.vertices"], dtype=np.float64)
    offs = np.asarray(arrays[f"{key}.offsets"], dtype=np.int64)
    if offs.ndim != 1 or len(offs) < 1 or offs[0] != 0 or offs[-1] != len(verts) or (np.diff(offs) < 0).any():
        raise SceneInputError(f"{key}.offsets: inconsistent with {key}.vertices")
    return tuple(verts[a:b] for a, b in zip(offs[:-1], offs[1:]))
