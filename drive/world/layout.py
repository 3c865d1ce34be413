"""Procedural road layouts: straight roads, curves, 4-way intersections, T-junctions.

Right-hand traffic, two lanes of 3.5 m per direction.  Junctions have lane connectors
(left from the inner lane, right from the outer lane, straight from both), one signal
group per approach (split phasing), and a crosswalk across every arm just inside the
junction box, behind the stop line.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drive.world.paths import Path, build, turn_between, wrap

LANE_W = 3.5
HALF_ROAD = 2 * LANE_W  # centre line to road edge (the white edge line)
SHOULDER = 1.0  # paved strip beyond the edge line: drivable, not a lane
JUNCTION_HALF = 13.0  # half size of the square junction box
LANE_SPEED = 12.0  # m/s
CONNECTOR_SPEED = 9.0
LAYOUTS = ("straight", "curve", "intersection", "t_junction")


@dataclass
class Lane:
    id: str
    path: Path
    speed_limit: float
    kind: str = "lane"  # lane | lane_connector
    predecessors: list[str] = field(default_factory=list)
    successors: list[str] = field(default_factory=list)
    turn: str = "straight"
    intersection_id: str | None = None
    signal_group: int | None = None  # connectors: which approach's light controls it
    arm: int | None = None  # junction lanes: arm index
    direction: str = ""  # "in" | "out" | "fwd" | "bwd"
    index: int = 0  # 0 inner, 1 outer
    roadblock: str | None = None  # lanes: their roadblock; connectors: their roadblock connector

    def boundaries(self) -> tuple[np.ndarray, np.ndarray]:
        return self.path.offset(LANE_W / 2).xy, self.path.offset(-LANE_W / 2).xy


@dataclass
class Crosswalk:
    id: str
    polygon: np.ndarray  # [4, 2]
    walk: tuple[np.ndarray, np.ndarray]  # sidewalk-to-sidewalk endpoints
    stripes: list[np.ndarray]


@dataclass
class SignalHead:
    group: int
    position: np.ndarray  # ground point below the head (x, y)
    facing: float  # heading the lamps face (towards approaching traffic)


@dataclass
class WorldMap:
    map_id: str
    layout: str
    lanes: dict[str, Lane]
    intersections: dict[str, np.ndarray]
    drivable_areas: dict[str, np.ndarray]
    crosswalks: dict[str, Crosswalk]
    markings: list[tuple[np.ndarray, str]]  # (polyline, style) style: yellow | white | dashed
    stop_lines: list[np.ndarray]
    signal_heads: list[SignalHead]
    n_groups: int = 0
    # NAVSIM's lane groups: each road's two directions are roadblocks (their halves of the
    # road's drivable area, which the map carries in its place); the connectors from one
    # arm to another a roadblock connector (their polygons joined).
    roadblocks: dict[str, np.ndarray] = field(default_factory=dict)
    roadblocks_of_area: dict[str, tuple[str, ...]] = field(default_factory=dict)
    roadblock_connectors: dict[str, np.ndarray] = field(default_factory=dict)

    def connectors_from(self, lane_id: str) -> list[Lane]:
        return [self.lanes[s] for s in self.lanes[lane_id].successors]

    def to_json(self) -> dict:
        from shapely.geometry import LineString

        def pts(a: np.ndarray, closed: bool = False) -> list:
            # Straight stretches need only their ends; curves keep ~2 cm fidelity.
            a = np.asarray(a)
            if len(a) > 2:
                line = LineString(np.vstack([a, a[:1]]) if closed else a).simplify(0.02)
                a = np.asarray(line.coords)[:-1] if closed else np.asarray(line.coords)
            return [[round(float(x), 3), round(float(y), 3)] for x, y in a]

        lanes, conns = [], []
        for lane in self.lanes.values():
            left, right = lane.boundaries()
            entry = {
                "id": lane.id,
                "centerline": pts(lane.path.xy),
                "left_boundary": pts(left),
                "right_boundary": pts(right),
                "speed_limit": lane.speed_limit,
            }
            if lane.roadblock is not None:
                entry["roadblock_id"] = lane.roadblock
            if lane.kind == "lane":
                entry["predecessors"] = list(lane.predecessors)
                entry["successors"] = list(lane.successors)
                lanes.append(entry)
            else:
                entry.update(
                    {
                        "incoming_lane": lane.predecessors[0],
                        "outgoing_lane": lane.successors[0],
                        "intersection_id": lane.intersection_id,
                        "has_traffic_light": lane.signal_group is not None,
                        "turn": lane.turn,
                    }
                )
                conns.append(entry)
        return {
            "map_id": self.map_id,
            "frame_id": "map",
            "lanes": lanes,
            "lane_connectors": conns,
            "intersections": [{"id": k, "polygon": pts(v, True)} for k, v in self.intersections.items()],
            # Road surfaces are roadblocks (NAVSIM's DAC set), one per direction where the
            # road has them; the junction box is its intersection.
            "drivable_areas": [
                {"id": r, "polygon": pts(self.roadblocks[r], True), "type": "roadblock"}
                if k in self.roadblocks_of_area
                else {"id": k, "polygon": pts(v, True), "type": "generic" if k in self.intersections else "roadblock"}
                for k, v in self.drivable_areas.items()
                for r in self.roadblocks_of_area.get(k, (k,))
            ],
            "crosswalks": [{"id": k, "polygon": pts(c.polygon, True)} for k, c in self.crosswalks.items()],
            "roadblock_connectors": [{"id": k, "polygon": pts(v, True)} for k, v in self.roadblock_connectors.items()],
        }


def _road_polygon(ref: Path) -> np.ndarray:
    edge = HALF_ROAD + SHOULDER
    left, right = ref.offset(edge).xy, ref.offset(-edge).xy
    return np.concatenate([left, right[::-1]])


def _road_halves(ref: Path) -> tuple[np.ndarray, np.ndarray]:
    """The road's right half (the side `ref` drives on) and its left half."""
    edge = HALF_ROAD + SHOULDER
    mid, right, left = ref.xy, ref.offset(-edge).xy, ref.offset(edge).xy
    return np.concatenate([mid, right[::-1]]), np.concatenate([left, mid[::-1]])


def _joined(polygons: list[np.ndarray]) -> np.ndarray:
    """The outline of lane polygons joined (their convex hull where they do not touch)."""
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    union = unary_union([Polygon(p).buffer(0) for p in polygons])
    if union.geom_type != "Polygon":
        union = union.convex_hull
    return np.asarray(union.exterior.coords)[:-1]


def _road_markings(ref: Path) -> list[tuple[np.ndarray, str]]:
    return [
        (ref.xy, "yellow"),
        (ref.offset(LANE_W).xy, "dashed"),
        (ref.offset(-LANE_W).xy, "dashed"),
        (ref.offset(HALF_ROAD).xy, "white"),
        (ref.offset(-HALF_ROAD).xy, "white"),
    ]


def _crosswalk(cid: str, origin: np.ndarray, along: float, s0: float, s1: float) -> Crosswalk:
    """A zebra across a road whose reference leaves `origin` with heading `along`, between
    arc lengths s0 and s1 of that reference."""
    u = np.array([np.cos(along), np.sin(along)])
    n = np.array([-u[1], u[0]])
    a, b = origin + s0 * u, origin + s1 * u
    poly = np.array([a - HALF_ROAD * n, b - HALF_ROAD * n, b + HALF_ROAD * n, a + HALF_ROAD * n])
    mid = 0.5 * (s0 + s1)
    walk = (origin + mid * u - (HALF_ROAD + 1.5) * n, origin + mid * u + (HALF_ROAD + 1.5) * n)
    stripes = []
    for o in np.arange(-HALF_ROAD + 0.3, HALF_ROAD - 0.3, 1.0):
        stripes.append(np.array([a + o * n, b + o * n, b + (o + 0.5) * n, a + (o + 0.5) * n]))
    return Crosswalk(cid, poly, walk, stripes)


def road_layout(rng: np.random.Generator, length: float, curved: bool, bend_to: str | None = None) -> WorldMap:
    """One road, two lanes each way; `curved` adds a bend of 35-80 degrees, to the left or
    right as `bend_to` says (random when None)."""
    if curved:
        side = bend_to if bend_to is not None else ("left" if rng.random() < 0.5 else "right")
        if side not in ("left", "right"):
            raise ValueError(f"a bend goes left or right, not {side!r}")
        angle = float(rng.uniform(35, 80)) * np.pi / 180 * (1 if side == "left" else -1)
        # smoothstep peak curvature 1.5*angle/L: keep the inner lane's radius >= ~35 m
        bend = max(1.5 * abs(angle) * 42.0, 50.0)
        lead = float(rng.uniform(50, 80))  # room to place the ego so it reaches the bend early in the log
        segs = [("straight", lead), ("turn", angle, bend), ("straight", max(length - lead - bend, 20.0))]
    else:
        segs = [("straight", length)]
    ref = build((0.0, 0.0), 0.0, segs)
    lanes = {}
    for k, o in enumerate((LANE_W / 2, 1.5 * LANE_W)):
        lanes[f"fwd_{k}"] = Lane(
            f"fwd_{k}", ref.offset(-o), LANE_SPEED, direction="fwd", index=k, roadblock="road_0_fwd"
        )
        lanes[f"bwd_{k}"] = Lane(
            f"bwd_{k}", ref.offset(o).reversed(), LANE_SPEED, direction="bwd", index=k, roadblock="road_0_bwd"
        )
    fwd_half, bwd_half = _road_halves(ref)
    crosswalks = {}
    stop_lines = []
    if rng.random() < 0.5:
        s_c = float(rng.uniform(70, 110)) if not curved else float(segs[0][1]) * 0.6
        o = ref.at(s_c)
        crosswalks["crosswalk_0"] = _crosswalk("crosswalk_0", o[:2], float(o[2]), -1.5, 1.5)
    return WorldMap(
        map_id="curve" if curved else "straight",
        layout="curve" if curved else "straight",
        lanes=lanes,
        intersections={},
        drivable_areas={"road_0": _road_polygon(ref)},
        crosswalks=crosswalks,
        markings=_road_markings(ref),
        stop_lines=stop_lines,
        signal_heads=[],
        roadblocks={"road_0_fwd": fwd_half, "road_0_bwd": bwd_half},
        roadblocks_of_area={"road_0": ("road_0_fwd", "road_0_bwd")},
    )


def junction_layout(rng: np.random.Generator, arm_length: float, arms: tuple[int, ...]) -> WorldMap:
    """A signalised junction; `arms` are the arm directions in quarter turns (0 = east)."""
    J = JUNCTION_HALF
    lanes: dict[str, Lane] = {}
    markings: list[tuple[np.ndarray, str]] = []
    drivable: dict[str, np.ndarray] = {}
    crosswalks: dict[str, Crosswalk] = {}
    stop_lines, heads = [], []
    roadblocks: dict[str, np.ndarray] = {}
    halves: dict[str, tuple[str, ...]] = {}
    for a in arms:
        phi = a * np.pi / 2
        u = np.array([np.cos(phi), np.sin(phi)])
        ref = build((J * u[0], J * u[1]), phi, [("straight", arm_length)])
        for k, o in enumerate((LANE_W / 2, 1.5 * LANE_W)):
            lanes[f"out_{a}_{k}"] = Lane(
                f"out_{a}_{k}", ref.offset(-o), LANE_SPEED, arm=a, direction="out", index=k, roadblock=f"road_{a}_out"
            )
            lanes[f"in_{a}_{k}"] = Lane(
                f"in_{a}_{k}",
                ref.offset(o).reversed(),
                LANE_SPEED,
                arm=a,
                direction="in",
                index=k,
                roadblock=f"road_{a}_in",
            )
        markings += _road_markings(ref)
        drivable[f"road_{a}"] = _road_polygon(ref)
        roadblocks[f"road_{a}_out"], roadblocks[f"road_{a}_in"] = _road_halves(ref)
        halves[f"road_{a}"] = (f"road_{a}_out", f"road_{a}_in")
        n = np.array([-u[1], u[0]])
        stop_lines.append(np.array([J * u, J * u + HALF_ROAD * n]))
        crosswalks[f"crosswalk_{a}"] = _crosswalk(f"crosswalk_{a}", np.zeros(2), phi, J - 4.0, J - 1.0)
        # the head for approach `a` stands on the far-right corner, facing the approach
        far = -J * u + (HALF_ROAD + 1.0) * n
        heads.append(SignalHead(group=a, position=far, facing=float(wrap(phi))))
    groups = sorted(arms)
    for a in arms:
        for b in arms:
            if b == a:
                continue
            turn_q = (b - (a + 2)) % 4  # 0 straight, 1 left, 3 right (quarter turns CCW)
            turn = {0: "straight", 1: "left", 3: "right"}.get(turn_q)
            if turn is None:
                continue
            pairs = {"straight": (0, 1), "left": (0,), "right": (1,)}[turn]
            for k in pairs:
                src, dst = lanes[f"in_{a}_{k}"], lanes[f"out_{b}_{k}"]
                end = src.path.at(src.path.length)
                start = dst.path.at(0.0)
                cid = f"conn_{a}_{b}_{k}"
                lanes[cid] = Lane(
                    cid,
                    turn_between(end, start),
                    CONNECTOR_SPEED,
                    kind="lane_connector",
                    predecessors=[src.id],
                    successors=[dst.id],
                    turn=turn,
                    intersection_id="junction_0",
                    signal_group=groups.index(a),
                    arm=a,
                    roadblock=f"rbc_{a}_{b}",
                )
                src.successors.append(cid)
                dst.predecessors.append(cid)
    box = np.array([[-J, -J], [J, -J], [J, J], [-J, J]], dtype=np.float64)
    members: dict[str, list[np.ndarray]] = {}
    for lane in lanes.values():
        if lane.kind == "lane_connector":
            left, right = lane.boundaries()
            members.setdefault(lane.roadblock, []).append(np.concatenate([left, right[::-1]]))
    connectors = {k: _joined(v) for k, v in members.items()}
    drivable["junction_0"] = box
    for h in heads:
        h.group = groups.index(h.group)
    layout = "intersection" if len(arms) == 4 else "t_junction"
    return WorldMap(
        map_id=layout,
        layout=layout,
        lanes=lanes,
        intersections={"junction_0": box},
        drivable_areas=drivable,
        crosswalks=crosswalks,
        markings=markings,
        stop_lines=stop_lines,
        signal_heads=heads,
        n_groups=len(groups),
        roadblocks=roadblocks,
        roadblocks_of_area=halves,
        roadblock_connectors=connectors,
    )


def make_layout(kind: str, rng: np.random.Generator, length: float, bend_to: str | None = None) -> WorldMap:
    if kind == "straight":
        return road_layout(rng, length, curved=False)
    if kind == "curve":
        return road_layout(rng, length, curved=True, bend_to=bend_to)
    if kind == "intersection":
        return junction_layout(rng, length, (0, 1, 2, 3))
    if kind == "t_junction":
        missing = int(rng.integers(4))
        return junction_layout(rng, length, tuple(a for a in range(4) if a != missing))
    raise ValueError(f"unknown layout {kind!r}")
