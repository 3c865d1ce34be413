"""Traffic simulation at 10 Hz: signals, IDM vehicles, pedestrians, static objects, and
the expert ego.

Every vehicle follows a fixed path (lane -> connector -> lane).  Its longitudinal control
is IDM against the most restrictive obstacle on its path: the vehicle ahead (with its
speed along the path), anything crossing or standing in its corridor (now or predicted up
to 3 s ahead, as a stopped obstacle), and the stop line of a red light (or a yellow one it
can still stop for).  The desired speed follows a braking curve to the path's speed
limits, which come from the lane limit and curvature (lateral acceleration, yaw rate,
yaw acceleration).  The expert ego is the same controller with comfort margins, a jerk
limit and bounded acceleration, so its trajectories stay inside NAVSIM's comfort limits.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drive.logs.vehicle import EGO
from drive.world.layout import Crosswalk, WorldMap
from drive.world.paths import Path, concat, wrap
from drive.world.scenarios import Recipe

DT = 0.1
PREDICT_S = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
LOOKAHEAD = 80.0
ALIGNED = np.deg2rad(35.0)
PROBE_S = 40.0  # world time a staging probe runs: its event comes within ~30 s of its start


@dataclass(frozen=True)
class Driver:
    a_max: float
    b_comf: float
    headway: float
    s0: float
    a_lat: float  # lateral acceleration the speed profile allows
    yaw_rate: float
    yaw_acc: float
    b_curve: float  # deceleration of the braking curve towards lower limits
    b_stop: float  # deceleration it accepts to stop for a yellow light
    reaction: float
    a_min: float  # hard floor on acceleration
    jerk: float | None = None  # jerk limit (expert only)


EXPERT = Driver(
    a_max=1.5,
    b_comf=1.5,
    headway=1.5,
    s0=2.5,
    a_lat=2.0,
    yaw_rate=0.5,
    yaw_acc=0.5,
    b_curve=0.7,
    b_stop=1.8,
    reaction=0.8,
    a_min=-3.5,
    jerk=2.2,
)
TRAFFIC = Driver(
    a_max=1.5,
    b_comf=2.0,
    headway=1.3,
    s0=2.5,
    a_lat=3.0,
    yaw_rate=0.8,
    yaw_acc=1.5,
    b_curve=1.5,
    b_stop=3.0,
    reaction=0.3,
    a_min=-8.0,
)


@dataclass
class Route:
    """A path through consecutive lanes, with speed limits and signalised stop lines."""

    path: Path
    lanes: list[tuple[str, float, float]]  # lane id, s start, s end
    stops: list[tuple[float, int, str]]  # s of the stop line, signal group, connector id
    limit: np.ndarray  # [N] lane speed limit per path sample

    @classmethod
    def through(cls, world: WorldMap, lane_ids: list[str]) -> Route:
        paths, spans, stops, limits = [], [], [], []
        s = 0.0
        for lid in lane_ids:
            lane = world.lanes[lid]
            if lane.signal_group is not None:
                stops.append((s, lane.signal_group, lid))
            paths.append(lane.path)
            spans.append((lid, s, s + lane.path.length))
            lim = np.full(len(lane.path.s), lane.speed_limit)
            limits.append(lim if not limits else lim[1:])
            s += lane.path.length
        return cls(concat(paths), spans, stops, np.concatenate(limits))


def speed_profile(route: Route, d: Driver) -> np.ndarray:
    """Allowed speed per path sample: limits from curvature, then a backward braking curve."""
    p = route.path
    k = np.abs(p.kappa) + 1e-9
    dk = np.abs(np.gradient(p.kappa, p.s)) + 1e-9
    vlim = np.minimum.reduce([route.limit, np.sqrt(d.a_lat / k), d.yaw_rate / k, np.sqrt(d.yaw_acc / dk)])
    out = vlim.copy()
    ds = np.diff(p.s)
    for i in range(len(out) - 2, -1, -1):
        out[i] = min(out[i], np.sqrt(out[i + 1] ** 2 + 2 * d.b_curve * ds[i]))
    return out


@dataclass
class Vehicle:
    id: str
    route: Route
    s: float  # arc length of the reference point
    v: float
    length: float
    width: float
    height: float
    color: tuple[float, float, float]
    driver: Driver
    front: float  # reference point to front bumper
    rear: float  # reference point to rear bumper
    is_ego: bool = False
    category: str = "vehicle"
    a: float = 0.0
    alive: bool = True
    # forced braking intervals (t0, t1, decel, v_floor): a hard-braking or stop-and-go lead
    brakes: tuple[tuple[float, float, float, float], ...] = ()
    committed: set = field(default_factory=set)
    vprof: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.vprof = speed_profile(self.route, self.driver)

    @property
    def center_s(self) -> float:
        return self.s + (self.front - self.rear) / 2.0

    def pose(self) -> np.ndarray:
        return self.route.path.at(self.s)

    def center_pose(self) -> np.ndarray:
        return self.route.path.at(self.center_s)


@dataclass
class Pedestrian:
    id: str
    crosswalk: Crosswalk
    start: np.ndarray
    end: np.ndarray
    speed: float
    start_t: float
    pos: np.ndarray = None
    gap_accept: bool = True  # False: a staged crosser steps out at start_t, timed by the scenario
    walking: bool = False
    done: bool = False
    category: str = "pedestrian"
    length: float = 0.5
    width: float = 0.6
    height: float = 1.75
    color: tuple[float, float, float] = (0.85, 0.35, 0.2)

    def __post_init__(self) -> None:
        self.pos = self.start.astype(np.float64).copy()

    @property
    def heading(self) -> float:
        d = self.end - self.start
        return float(np.arctan2(d[1], d[0]))

    @property
    def velocity(self) -> np.ndarray:
        if not self.walking:
            return np.zeros(2)
        return self.speed * np.array([np.cos(self.heading), np.sin(self.heading)])


@dataclass
class Static:
    id: str
    category: str
    pos: np.ndarray
    heading: float
    length: float
    width: float
    height: float
    color: tuple[float, float, float]


@dataclass
class Signals:
    """Split phasing: each approach in turn gets green, yellow, then all-red."""

    n_groups: int
    green: float
    yellow: float = 2.5
    all_red: float = 1.5
    offset: float = 0.0
    forced: dict[int, str] = field(default_factory=dict)  # group -> state held (the probes)

    @property
    def slot(self) -> float:
        return self.green + self.yellow + self.all_red

    def green_at(self, group: int, t: float) -> None:
        """Shift the cycle so that `group`'s green starts at time t."""
        self.offset = (group * self.slot - t) % (self.slot * max(self.n_groups, 1))

    def state(self, group: int, t: float) -> str:
        if self.n_groups == 0:
            return "unknown"
        if group in self.forced:
            return self.forced[group]
        slot = self.green + self.yellow + self.all_red
        tt = (t + self.offset) % (slot * self.n_groups)
        if int(tt // slot) != group:
            return "red"
        r = tt - group * slot
        if r < self.green:
            return "green"
        if r < self.green + self.yellow:
            return "yellow"
        return "red"


@dataclass
class Obstacles:
    """A snapshot of everything a driver may have to stop for."""

    ids: list[str]
    xy: np.ndarray  # [M, 2] centres
    heading: np.ndarray  # [M]
    speed: np.ndarray  # [M] along heading
    length: np.ndarray
    width: np.ndarray
    pred_xy: np.ndarray  # [M, P, 2] predicted centres at PREDICT_S
    pred_h: np.ndarray  # [M, P]


class World:
    def __init__(
        self,
        world: WorldMap,
        signals: Signals,
        ego: Vehicle,
        vehicles: list[Vehicle],
        pedestrians: list[Pedestrian],
        statics: list[Static],
    ) -> None:
        self.map = world
        self.signals = signals
        self.ego = ego
        self.vehicles = vehicles  # other vehicles
        self.pedestrians = pedestrians
        self.statics = statics
        self.t = 0.0

    # -------------------------------------------------------------------- snapshot
    def _snapshot(self) -> Obstacles:
        ids, xy, hd, sp, ln, wd, pxy, ph = [], [], [], [], [], [], [], []
        for v in [self.ego, *self.vehicles]:
            if not v.alive:
                continue
            c = v.center_pose()
            ids.append(v.id)
            xy.append(c[:2])
            hd.append(c[2])
            sp.append(v.v)
            ln.append(v.length)
            wd.append(v.width)
            fut = v.route.path.at(v.center_s + v.v * np.asarray(PREDICT_S))
            pxy.append(fut[:, :2])
            ph.append(fut[:, 2])
        for p in self.pedestrians:
            ids.append(p.id)
            xy.append(p.pos.copy())
            hd.append(p.heading)
            sp.append(p.speed if p.walking else 0.0)
            ln.append(p.length)
            wd.append(p.width)
            pxy.append(p.pos[None] + np.asarray(PREDICT_S)[:, None] * p.velocity[None])
            ph.append(np.full(len(PREDICT_S), p.heading))
        for o in self.statics:
            ids.append(o.id)
            xy.append(o.pos)
            hd.append(o.heading)
            sp.append(0.0)
            ln.append(o.length)
            wd.append(o.width)
            pxy.append(np.repeat(o.pos[None], len(PREDICT_S), 0))
            ph.append(np.full(len(PREDICT_S), o.heading))
        return Obstacles(
            ids, np.array(xy), np.array(hd), np.array(sp), np.array(ln), np.array(wd), np.array(pxy), np.array(ph)
        )

    # ------------------------------------------------------------------- control
    def _accel(self, veh: Vehicle, obs: Obstacles) -> float:
        d = veh.driver
        path = veh.route.path
        front_s = veh.s + veh.front
        v = veh.v
        v0 = max(float(np.interp(veh.s, path.s, veh.vprof)), 0.5)
        worst = 0.0  # max over obstacles of (s*/gap)^2

        def interact(gap: float, v_lead: float) -> float:
            s_star = d.s0 + max(0.0, v * d.headway + v * (v - v_lead) / (2 * np.sqrt(d.a_max * d.b_comf)))
            return (s_star / max(gap, 0.1)) ** 2

        me = veh.center_pose()
        near = np.hypot(obs.xy[:, 0] - me[0], obs.xy[:, 1] - me[1]) < LOOKAHEAD + 10
        near &= np.array([i != veh.id for i in obs.ids])
        idx = np.nonzero(near)[0]
        if len(idx):
            P = len(PREDICT_S)
            mv = idx[obs.speed[idx] > 0.1]  # only moving things have a different future
            pts = np.concatenate([obs.xy[idx], obs.pred_xy[mv].reshape(-1, 2)])
            hs = np.concatenate([obs.heading[idx], obs.pred_h[mv].reshape(-1)])
            L = np.concatenate([obs.length[idx], np.repeat(obs.length[mv], P)])
            W = np.concatenate([obs.width[idx], np.repeat(obs.width[mv], P)])
            spd = np.concatenate([obs.speed[idx], np.zeros(len(mv) * P)])
            is_pred = np.r_[np.zeros(len(idx), bool), np.ones(len(mv) * P, bool)]
            # cheap box test against the path window before the exact projection
            s_lo, s_hi = veh.s - veh.rear - 5.0, front_s + LOOKAHEAD + 5.0
            i0, i1 = np.searchsorted(path.s, [s_lo, s_hi])
            win = path.xy[max(0, i0 - 1) : i1 + 1]
            lo, hi = win.min(0) - 6.0, win.max(0) + 6.0
            keep = np.all((pts >= lo) & (pts <= hi), axis=1)
            pts, hs, L, W, spd, is_pred = pts[keep], hs[keep], L[keep], W[keep], spd[keep], is_pred[keep]
            s_o, lat = path.project(pts, s_lo, s_hi)
            dh = wrap(hs - path.at(s_o)[:, 2])
            e_lat = np.abs(L / 2 * np.sin(dh)) + np.abs(W / 2 * np.cos(dh))
            e_lon = np.abs(L / 2 * np.cos(dh)) + np.abs(W / 2 * np.sin(dh))
            inside = (s_o > veh.s - veh.rear - 4.9) & (s_o < min(path.length, front_s + LOOKAHEAD + 4.9))
            corridor = np.abs(lat) < veh.width / 2 + e_lat + 0.4
            ahead = (s_o + e_lon > front_s) & (s_o - front_s < LOOKAHEAD)
            aligned = np.abs(dh) < ALIGNED
            # predictions only matter for crossers; aligned traffic is handled by its current state
            use = inside & corridor & ahead & ~(is_pred & aligned)
            for j in np.nonzero(use)[0]:
                gap = s_o[j] - e_lon[j] - front_s
                v_lead = spd[j] * np.cos(dh[j]) if (aligned[j] and not is_pred[j]) else 0.0
                worst = max(worst, interact(gap, max(v_lead, 0.0)))
        # signals
        for s_stop, group, cid in veh.route.stops:
            gap = s_stop - front_s
            if gap < -0.5 or gap > LOOKAHEAD:
                continue
            state = self.signals.state(group, self.t)
            if state == "green" or cid in veh.committed:
                continue
            if state == "yellow" and gap < v * d.reaction + v * v / (2 * d.b_stop) + 1.0:
                veh.committed.add(cid)  # too close to stop comfortably: go through
                continue
            worst = max(worst, interact(gap + d.s0 - 1.0, 0.0))
        a = d.a_max * (1.0 - (v / v0) ** 4 - worst)
        for t0, t1, decel, v_floor in veh.brakes:
            if t0 <= self.t < t1:
                a = min(a, -decel if v > v_floor else 0.0)
        return a

    def step(self) -> list[str]:
        """Advance DT; returns ids of vehicles that left the world this step."""
        obs = self._snapshot()
        accels = {v.id: self._accel(v, obs) for v in [self.ego, *self.vehicles] if v.alive}
        gone = []
        for veh in [self.ego, *self.vehicles]:
            if not veh.alive:
                continue
            d = veh.driver
            a = accels[veh.id]
            if veh.is_ego:
                # release the brake as speed runs out, at a jerk the limit allows, so
                # speed and deceleration reach zero together (no snap at standstill)
                a = max(a, -np.sqrt(2.0 * 0.8 * d.jerk * veh.v))
                a = float(np.clip(a, veh.a - d.jerk * DT, veh.a + d.jerk * DT))
            a = float(np.clip(a, d.a_min, d.a_max))
            v_new = veh.v + a * DT
            if v_new < 0.0:
                a, v_new = -veh.v / DT, 0.0
            if veh.is_ego and v_new < 0.005 and a <= 0:
                a, v_new = 0.0, 0.0
            veh.s += veh.v * DT + 0.5 * a * DT * DT
            veh.v = v_new
            veh.a = a
            if veh.s + veh.front >= veh.route.path.length and not veh.is_ego:
                veh.alive = False
                gone.append(veh.id)
        for p in self.pedestrians:
            self._walk(p)
        self.t = round(self.t + DT, 6)
        return gone

    # ------------------------------------------------------------------ pedestrians
    def _crossing_clear(self, cw: Crosswalk) -> bool:
        """Gap acceptance: no vehicle on a path through the crosswalk is too close to stop."""
        from shapely import contains_xy
        from shapely.geometry import Polygon

        poly = Polygon(cw.polygon).buffer(1.0)
        for veh in [self.ego, *self.vehicles]:
            if not veh.alive:
                continue
            path = veh.route.path
            lo = np.searchsorted(path.s, veh.s - veh.rear - 1.0)
            hi = np.searchsorted(path.s, veh.s + veh.front + 60.0)
            seg = path.xy[lo:hi]
            if len(seg) == 0:
                continue
            inside = contains_xy(poly, seg[:, 0], seg[:, 1])
            if not inside.any():
                continue
            s_in = path.s[lo + int(np.argmax(inside))]
            dist = s_in - (veh.s + veh.front)
            if dist < veh.v * veh.v / (2 * 1.2) + 2.0 * veh.v + 8.0:
                return False
        return True

    def _walk(self, p: Pedestrian) -> None:
        if p.done or self.t < p.start_t:
            return
        if not p.walking:
            if p.gap_accept and not self._crossing_clear(p.crosswalk):
                return
            p.walking = True
        direction = (p.end - p.start) / np.linalg.norm(p.end - p.start)
        nxt = p.pos + direction * 1.2
        for veh in [self.ego, *self.vehicles]:
            if not veh.alive:
                continue
            c = veh.center_pose()
            rel = nxt - c[:2]
            x = rel[0] * np.cos(c[2]) + rel[1] * np.sin(c[2])
            y = -rel[0] * np.sin(c[2]) + rel[1] * np.cos(c[2])
            if abs(x) < veh.length / 2 + 0.8 and abs(y) < veh.width / 2 + 0.8:
                p.walking = False  # wait for it to pass
                return
        p.pos = p.pos + direction * p.speed * DT
        if np.dot(p.end - p.pos, direction) <= 0:
            p.pos = p.end.copy()
            p.walking = False
            p.done = True


# ---------------------------------------------------------------------- populating
PALETTE = [
    (0.75, 0.1, 0.1),
    (0.1, 0.25, 0.7),
    (0.85, 0.85, 0.85),
    (0.15, 0.15, 0.15),
    (0.55, 0.55, 0.6),
    (0.1, 0.5, 0.25),
    (0.8, 0.6, 0.1),
    (0.35, 0.2, 0.5),
]


def _agent(vid: str, route: Route, s_center: float, v: float, rng: np.random.Generator) -> Vehicle:
    length = float(rng.uniform(4.2, 5.2))
    width = float(rng.uniform(1.8, 2.0))
    height = float(rng.uniform(1.4, 1.8))
    color = PALETTE[int(rng.integers(len(PALETTE)))]
    return Vehicle(vid, route, s_center, v, length, width, height, color, TRAFFIC, front=length / 2, rear=length / 2)


def _random_route(world: WorldMap, first: str, rng: np.random.Generator, banned: set[str]) -> list[str]:
    ids = [first]
    while world.lanes[ids[-1]].successors:
        options = [
            s
            for s in world.lanes[ids[-1]].successors
            if not (set(world.lanes[s].successors) & banned) and s not in banned
        ]
        if not options:
            break
        ids.append(options[int(rng.integers(len(options)))])
    return ids


def _stop_speed(gap: float, b: float = 2.0) -> float:
    return float(np.sqrt(max(2 * b * max(gap - 4.0, 0.0), 0.0)))


@dataclass
class Scenario:
    world: World
    recipe: Recipe
    ego_lanes: list[str]
    turn: str  # left | straight | right (at the junction) or the road's bend
    junction_s: float | None  # arc length on the ego route where the junction starts
    bend: str | None
    lead: str | None = None  # the staged lead's id (braking_lead, stop_and_go)
    crosser: str | None = None  # the staged pedestrian's id (pedestrian_crossing)


def _ego_vehicle(route: Route, s: float, v: float) -> Vehicle:
    ego = Vehicle(
        "ego",
        route,
        s,
        v,
        EGO.length,
        EGO.width,
        EGO.height,
        (0.9, 0.9, 0.9),
        EXPERT,
        front=EGO.rear_axle_to_front,
        rear=EGO.rear_axle_to_rear,
        is_ego=True,
    )
    ego.v = min(ego.v, float(np.interp(s, route.path.s, ego.vprof)))
    return ego


def _probe(world: WorldMap, route: Route, s: float, v: float, light: str, until: float) -> np.ndarray:
    """The ego alone on its route with its light held at `light`: rows (t, s, v, a) per step.

    With nothing else around, the same start state gives the same trajectory at any start
    time, so a staged event is timed by starting the ego at a row of this probe."""
    ego = _ego_vehicle(route, s, v)
    groups = {g for _s, g, _c in route.stops}
    w = World(world, Signals(world.n_groups, green=6.0, forced={g: light for g in groups}), ego, [], [], [])
    rows = [(0.0, ego.s, ego.v, ego.a)]
    while w.t < until:
        w.step()
        rows.append((w.t, ego.s, ego.v, ego.a))
    return np.array(rows)


def _start_from_probe(rows: np.ndarray, i_event: int, t_event: float) -> tuple[float, float, float, float]:
    """The probe row to start the ego from so that the probe's step `i_event` happens at
    world time t_event (or as close as the probe allows); returns (offset, s, v, a), where
    offset is the probe time that becomes world time 0."""
    i0 = max(0, i_event - int(round(t_event / DT)))
    t, s, v, a = rows[i0]
    return float(t), float(s), float(v), float(a)


def _junction_route(world: WorldMap, turn: str, rng: np.random.Generator) -> list[str]:
    """Incoming lane, connector, outgoing lane of a random approach that has `turn`."""
    options = []
    for arm in sorted({lane.arm for lane in world.lanes.values() if lane.direction == "in"}):
        for k in (0, 1):
            options += [c.id for c in world.connectors_from(f"in_{arm}_{k}") if c.turn == turn]
    if not options:
        raise ValueError(f"layout {world.layout!r} has no {turn} turn")
    conn = options[int(rng.integers(len(options)))]
    return [world.lanes[conn].predecessors[0], conn, world.lanes[conn].successors[0]]


def crossed_crosswalks(world: WorldMap, route: Route) -> list[tuple[str, float]]:
    """Crosswalks the route passes over, with the route's arc length where it enters each."""
    from shapely import contains_xy
    from shapely.geometry import Polygon

    out = []
    for cid, cw in world.crosswalks.items():
        inside = contains_xy(Polygon(cw.polygon), route.path.xy[:, 0], route.path.xy[:, 1])
        if inside.any():
            out.append((cid, float(route.path.s[int(np.argmax(inside))])))
    return sorted(out, key=lambda c: c[1])


def _stop_and_go(rng: np.random.Generator, t0: float, t_end: float, v: float) -> tuple:
    """Braking intervals of a lead in stop-and-go traffic: slow down to (nearly) a stop,
    hold, go for a couple of seconds, again, from t0 until t_end."""
    brakes = []
    t = t0
    while t < t_end:
        decel = float(rng.uniform(1.4, 1.9))  # gentler than a hard-braking lead (>= 2 m/s^2)
        floor = float(rng.uniform(0.0, 0.3))
        hold = float(rng.uniform(1.5, 2.2))
        go = float(rng.uniform(2.2, 3.0))
        t1 = t + max(v - floor, 0.0) / decel + hold
        brakes.append((t, t1, decel, floor))
        v = floor + TRAFFIC.a_max * go * 0.9  # what the go phase gives back (IDM, below a_max)
        t = t1 + go
    return tuple(brakes)


def populate(world: WorldMap, rng: np.random.Generator, seconds: float, warmup: float, recipe: Recipe) -> Scenario:
    """Place the ego, traffic, pedestrians and static objects and set the signal timing so
    that `recipe`'s event happens early in the log.  The log covers world time
    [warmup, warmup + seconds]."""
    signals = Signals(world.n_groups, green=float(rng.uniform(6.0, 9.0)))
    signals.offset = float(rng.uniform(0, signals.slot * max(world.n_groups, 1)))
    event = recipe.event
    # World time at which the event starts: 1.5 s into the log at the earliest, so the
    # first scene (2 s of history) already shows its start; later in longer logs.
    onset = warmup + float(rng.uniform(1.5, 1.5 + float(np.clip((seconds - 7.0) / 4.0, 0.0, 2.5))))
    end = warmup + seconds
    vehicles: list[Vehicle] = []
    statics: list[Static] = []
    occupied: dict[str, list[tuple[float, float]]] = {}  # lane -> (s_lo, s_hi) taken on that lane
    n = 0

    def free(lane: str, lo: float, hi: float) -> bool:
        return all(hi + 6.0 < a or lo - 6.0 > b for a, b in occupied.get(lane, []))

    def take(lane: str, lo: float, hi: float) -> None:
        occupied.setdefault(lane, []).append((lo, hi))

    # ---- the ego and its route
    junction = world.n_groups > 0
    if junction:
        ego_lanes = _junction_route(world, recipe.turn, rng)
    else:
        ego_lanes = [f"fwd_{int(rng.integers(2))}"]
    ego_route = Route.through(world, ego_lanes)
    front = EGO.rear_axle_to_front
    ego_a = 0.0
    crosser: Pedestrian | None = None
    if event == "red_light":
        # Probe the approach with the light held red, start the ego so that it stops 1.5-2.5 s
        # after `onset`, and turn the light green 1-3 s after it has stopped.
        s_stop, group, _cid = ego_route.stops[0]
        rows = _probe(
            world,
            ego_route,
            s_stop - front - float(rng.uniform(85.0, 110.0)),
            float(rng.uniform(7.0, 10.0)),
            "red",
            PROBE_S,
        )
        i_stop = int(np.argmax(rows[:, 2] <= 0.0)) if (rows[:, 2] <= 0.0).any() else len(rows) - 1
        t_off, s_ego, v_ego, ego_a = _start_from_probe(rows, i_stop, onset + float(rng.uniform(1.5, 2.5)))
        signals.green_at(group, rows[i_stop, 0] - t_off + float(rng.uniform(1.0, 3.0)))
    elif event == "pedestrian_crossing":
        # Probe with the light held green; start the ego so that it would reach the
        # crosswalk of its exit 1-2.5 s after the crosser steps into its path, at `onset`.
        s_stop, group, _cid = ego_route.stops[0]
        cw_id, s_cw = next(c for c in crossed_crosswalks(world, ego_route) if c[1] > s_stop + 6.0)
        rows = _probe(
            world,
            ego_route,
            s_stop - front - float(rng.uniform(60.0, 90.0)),
            float(rng.uniform(6.0, 9.0)),
            "green",
            PROBE_S,
        )
        reach = rows[:, 1] + front >= s_cw
        i_cw = int(np.argmax(reach)) if reach.any() else len(rows) - 1
        lag = float(rng.uniform(1.0, 2.5))
        t_off, s_ego, v_ego, ego_a = _start_from_probe(rows, i_cw, onset + lag)
        # green from before the log starts until well after the ego is over the stop line
        passed = rows[:, 1] + front >= s_stop
        t_line = (rows[int(np.argmax(passed)), 0] if passed.any() else rows[-1, 0]) - t_off
        signals.green = max(signals.green, t_line + 2.5)
        signals.green_at(group, float(rng.uniform(t_line + 1.5 - signals.green, min(0.0, t_line) - 0.5)))
        crosser = _crosser(world.crosswalks[cw_id], ego_route, s_cw, rows[i_cw, 0] - t_off - lag, rng)
    elif event == "curve":
        v_ego = float(rng.uniform(7.0, 10.0))
        bent = np.nonzero(np.abs(ego_route.path.kappa) > 1e-6)[0]
        s_ego = max(5.0, float(ego_route.path.s[bent[0]]) - v_ego * onset)
    elif event == "stop_and_go":
        v_ego = float(rng.uniform(2.0, 3.5))
        s_ego = float(rng.uniform(10.0, 25.0))
    else:  # braking_lead
        v_ego = float(rng.uniform(7.0, 10.0))
        s_ego = float(rng.uniform(10.0, 25.0))
    ego = _ego_vehicle(ego_route, s_ego, v_ego)
    ego.a = ego_a
    take(ego_lanes[0], s_ego - EGO.rear_axle_to_rear, s_ego + front)
    banned: set[str] = set()

    # ---- static objects on a lane the ego does not use, far from the junction
    if rng.random() < 0.6:
        cands = [
            lane
            for lane in world.lanes.values()
            if lane.kind == "lane" and lane.id not in ego_lanes and lane.direction in ("out", "fwd", "bwd")
        ]
        lane = cands[int(rng.integers(len(cands)))]
        s0 = float(rng.uniform(35.0, 60.0)) if lane.direction == "out" else float(rng.uniform(s_ego + 40, s_ego + 90))
        s0 = min(s0, lane.path.length - 10)
        cat = "traffic_cone" if rng.random() < 0.6 else "barrier"
        for j in range(3 if cat == "traffic_cone" else 1):
            pose = lane.path.at(s0 + 2.5 * j)
            if cat == "traffic_cone":
                statics.append(
                    Static(f"static_{j}", cat, pose[:2].copy(), float(pose[2]), 0.4, 0.4, 0.7, (1.0, 0.45, 0.0))
                )
            else:
                statics.append(
                    Static("static_0", cat, pose[:2].copy(), float(pose[2] + np.pi / 2), 0.5, 3.0, 1.0, (0.9, 0.9, 0.2))
                )
        banned.add(lane.id)

    # ---- the lead in the ego's lane: braking hard, in stop-and-go traffic, or (on the
    # curve, half the time) just driving; the staged junction events have none
    lead_id = None
    if event in ("braking_lead", "stop_and_go") or (event == "curve" and rng.random() < 0.5):
        r = Route.through(world, ego_lanes)
        lead = _agent(f"veh_{n}", r, 0.0, 0.0, rng)
        gap = float(rng.uniform(6.0, 9.0)) if event == "stop_and_go" else float(rng.uniform(12.0, 22.0))
        lead.s = s_ego + front + gap + lead.length / 2
        lead.v = ego.v = min(ego.v, max(0.0, (gap - EXPERT.s0) / EXPERT.headway))
        if event == "braking_lead":
            t0 = onset
            lead.brakes = (
                (t0, t0 + float(rng.uniform(3.0, 4.0)), float(rng.uniform(4.5, 6.0)), float(rng.uniform(0.0, 0.5))),
            )
        elif event == "stop_and_go":
            # already oscillating when the log starts
            lead.brakes = _stop_and_go(rng, float(rng.uniform(0.0, 1.5)), end, lead.v)
        vehicles.append(lead)
        take(ego_lanes[0], lead.s - lead.rear, lead.s + lead.front)
        lead_id = lead.id
        n += 1

    # ---- other traffic; nothing else ahead of the ego in its lane, where the staged
    # event's timing would depend on it
    lanes = [lane for lane in world.lanes.values() if lane.kind == "lane" and lane.id not in banned]
    for lane in lanes:
        if lane.id == ego_lanes[0] and event != "curve":
            continue
        if lane.direction == "out" or lane.id in ego_lanes[:1] and not junction:
            count = int(rng.integers(0, 2))
        else:
            count = int(rng.integers(0, 3))
        for _ in range(count):
            for _try in range(6):
                if lane.direction == "in":
                    s_c = lane.path.length - float(rng.uniform(6.0, 70.0))
                elif lane.direction == "out":
                    s_c = float(rng.uniform(10.0, 60.0))
                else:
                    s_c = float(rng.uniform(5.0, lane.path.length * 0.5))
                if s_c < 5.0:
                    continue
                if lane.id == ego_lanes[0] and s_c < s_ego + 12.0:
                    continue  # nothing spawned on top of, or just behind, the ego
                if free(lane.id, s_c - 3.0, s_c + 3.0):
                    break
            else:
                continue
            ids = _random_route(world, lane.id, rng, banned)
            r = Route.through(world, ids)
            agent = _agent(f"veh_{n}", r, s_c, float(rng.uniform(4.0, 10.0)), rng)
            if lane.direction == "in":
                agent.v = min(agent.v, _stop_speed(lane.path.length - s_c - agent.length / 2, 2.0))
            # never start faster than the gap to whatever is ahead allows
            ahead = [a for a, _b in occupied.get(lane.id, []) if a > s_c]
            if ahead:
                agent.v = min(agent.v, max(0.0, (min(ahead) - s_c - agent.length / 2 - 3.0) / 1.5))
            vehicles.append(agent)
            take(lane.id, s_c - agent.length / 2, s_c + agent.length / 2)
            n += 1

    # ---- pedestrians; with a staged crosser, the others keep off the ego's crosswalks
    peds: list[Pedestrian] = []
    cws = list(world.crosswalks.values())
    if crosser is not None:
        mine = {c for c, _s in crossed_crosswalks(world, ego_route)}
        cws = [cw for cw in cws if cw.id not in mine]
        peds.append(crosser)
    for _ in range(int(rng.integers(1, 4)) if cws else 0):
        cw = cws[int(rng.integers(len(cws)))]
        a, b = cw.walk
        if rng.random() < 0.5:
            a, b = b, a
        lateral = float(rng.uniform(-0.8, 0.8))
        along = (b - a) / np.linalg.norm(b - a)
        shift = np.array([-along[1], along[0]]) * lateral
        peds.append(
            Pedestrian(
                f"ped_{len(peds)}",
                cw,
                a + shift,
                b + shift,
                float(rng.uniform(1.1, 1.6)),
                warmup + float(rng.uniform(0.0, max(seconds - 4.0, 1.0))),
            )
        )
    junction_s = None
    bend = None
    if junction:
        junction_s = ego_route.lanes[1][1]
    else:
        k_tot = float(np.trapezoid(ego_route.path.kappa, ego_route.path.s))
        if abs(k_tot) > 0.3:
            bend = "left" if k_tot > 0 else "right"
    turn = world.lanes[ego_lanes[1]].turn if junction else (bend or "straight")
    return Scenario(
        World(world, signals, ego, vehicles, peds, statics),
        recipe,
        ego_lanes,
        turn,
        junction_s,
        bend,
        lead=lead_id,
        crosser=crosser.id if crosser is not None else None,
    )


def _crosser(cw: Crosswalk, route: Route, s_cw: float, t_enter: float, rng: np.random.Generator) -> Pedestrian:
    """A pedestrian on `cw` who steps into the ego's path (the route, entering the crosswalk
    at arc length s_cw) at world time t_enter, from either side."""
    a, b = cw.walk
    if rng.random() < 0.5:
        a, b = b, a
    along = (b - a) / np.linalg.norm(b - a)
    shift = np.array([-along[1], along[0]]) * float(rng.uniform(-0.6, 0.6))
    a, b = a + shift, b + shift
    speed = float(rng.uniform(1.1, 1.6))
    # where the route crosses the walking line, as a distance from the start side
    pts = route.path.at(np.linspace(s_cw, s_cw + 8.0, 33))[:, :2]
    d = (pts - a) @ along
    side = (pts - a) @ np.array([-along[1], along[0]])
    k = int(np.argmin(np.abs(side)))
    corridor = EGO.width / 2 + 0.6 + 0.3  # the ego's half width, a margin, the pedestrian's half width
    t_start = t_enter - max(float(d[k]) - corridor, 0.0) / speed
    if t_start < 0.0:  # already on its way when the world starts
        a = a + along * speed * -t_start
        t_start = 0.0
    return Pedestrian("ped_0", cw, a, b, speed, t_start, gap_accept=False)
