"""Random road worlds for the PDM-Closed check (plain numpy; neither NAVSIM nor nuPlan).

A world is a road along a spine (straight, arc, S-curve or bend) cut into sections, each a
roadblock of 1-3 lanes in the spine's direction plus an oncoming roadblock on the left;
optionally a junction section (a roadblock connector of lane connectors, an intersection
polygon, red lights, a diagonal connector splitting a lane). Agents of every category, some
far, some appearing late, some touching the ego. Seeds below 1000 are the "stress" profile
(dense random traffic, off-route egos); seeds from 1000 the "calm" one (sparse lane-keeping
traffic, the ego on a route lane). `make_world(seed)` is deterministic: the golden file's
scenes are regenerated from their seeds.
"""

from __future__ import annotations

import numpy as np

LANE_W = 3.5
STEPS = 51  # 0..5 s at 10 Hz


def _spine(rng, s0, s1):
    kind = rng.choice(["straight", "straight", "arc", "scurve", "bend"])
    k0 = rng.uniform(1 / 300, 1 / 45) * rng.choice([-1, 1])
    ds = 0.05
    s = np.arange(s0, s1 + ds, ds)
    if kind == "straight":
        kap = np.zeros_like(s)
    elif kind == "arc":
        kap = np.full_like(s, k0)
    elif kind == "scurve":
        kap = np.where(s < rng.uniform(20, 90), k0, -k0)
    else:
        a, b = sorted(rng.uniform(-20, 120, 2))
        kap = np.where((s > a) & (s < b), k0 * 1.5, 0.0)
    th0 = rng.uniform(-np.pi, np.pi)
    th = th0 + np.concatenate([[0.0], np.cumsum(0.5 * (kap[1:] + kap[:-1]) * ds)])
    x = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(th[1:]) + np.cos(th[:-1])) * ds)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(th[1:]) + np.sin(th[:-1])) * ds)])
    i0 = np.searchsorted(s, 0.0)
    off = rng.uniform(-3000, 3000, 2)
    x, y = x - x[i0] + off[0], y - y[i0] + off[1]
    return s, x, y, th, kind


class Spine:
    def __init__(self, rng, s0, s1):
        self.s, self.x, self.y, self.th, self.kind = _spine(rng, s0, s1)

    def at(self, s, d=0.0):
        s = np.asarray(s, float)
        x = np.interp(s, self.s, self.x)
        y = np.interp(s, self.s, self.y)
        th = np.interp(s, self.s, self.th)
        d = np.asarray(d, float)
        return np.stack([x - np.sin(th) * d, y + np.cos(th) * d, th], -1)


def _samples(rng, a, b):
    """Vertex arc lengths from a to b, random spacing (both ends included)."""
    out = [a]
    step_lo, step_hi = rng.choice([(0.3, 1.0), (0.5, 3.0), (1.0, 5.0)])
    while out[-1] + step_hi < b:
        out.append(out[-1] + rng.uniform(step_lo, step_hi))
    out.append(b)
    return np.array(out)


def quantized(world: dict, digits: int = 3) -> dict:
    """The world with coordinates rounded (short golden files); ego heading to 6 digits."""
    for lane in world["lanes"].values():
        lane["centerline"] = np.round(lane["centerline"], digits)
        lane["polygon"] = np.round(lane["polygon"], digits)
    for block in world["blocks"].values():
        block["polygon"] = np.round(block["polygon"], digits)
    world["intersections"] = {k: np.round(v, digits) for k, v in world["intersections"].items()}
    for a in world["agents"]:
        a["poses"] = np.round(a["poses"], digits)
        a["vels"] = np.round(a["vels"], digits)
        a["size"] = tuple(round(float(x), digits) for x in a["size"])
    e = world["ego"]
    world["ego"] = dict(
        x=round(e["x"], digits),
        y=round(e["y"], digits),
        h=round(e["h"], 6),
        vx=round(e["vx"], digits),
        ax=round(e["ax"], digits),
    )
    return world


def make_world(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    n_same = int(rng.choice([1, 2, 2, 3]))
    n_opp = int(rng.choice([0, 1, 1, 2]))
    s_start, s_end = -rng.uniform(40, 90), rng.uniform(120, 260)
    spine = Spine(rng, s_start - 5, s_end + 5)
    junction = rng.random() < 0.45
    cuts = [s_start]
    if junction:
        x0 = rng.uniform(-10, 60)
        x1 = x0 + rng.uniform(12, 30)
        cuts += [x0, x1]
    elif rng.random() < 0.5:
        cuts += [rng.uniform(-20, 80)]
    cuts.append(s_end)
    sections = []
    for i in range(len(cuts) - 1):
        kind = "connector" if junction and i == 1 else "roadblock"
        sections.append((cuts[i], cuts[i + 1], kind))

    same_d = [-LANE_W * i for i in range(n_same)]
    opp_d = [LANE_W * (j + 1) for j in range(n_opp)]
    lanes, blocks, inters = {}, {}, {}
    speed_choices = [np.nan, 5.0, 8.33, 11.11, 13.89, 15.0, 17.5]
    road_limit = float(rng.choice(speed_choices))

    def lane(name, kind, block, ss, d_of_s, limit, reverse=False):
        lid = str(1000 + len(lanes))
        if reverse:
            ss = ss[::-1]
        dd = d_of_s(ss)
        c = spine.at(ss, dd)[:, :2]
        left = spine.at(ss, dd + (-LANE_W / 2 if reverse else LANE_W / 2))[:, :2]
        right = spine.at(ss, dd - (-LANE_W / 2 if reverse else LANE_W / 2))[:, :2]
        poly = np.concatenate([left, right[::-1]])
        lanes[lid] = dict(
            id=lid, name=name, kind=kind, block=block, centerline=c, polygon=poly, speed_limit=limit, succ=[], pred=[]
        )
        return lid

    for si, (a, b, kind) in enumerate(sections):
        ss = _samples(rng, a, b)
        bid, oid = f"B{si}", f"O{si}"
        lkind = "connector" if kind == "connector" else "lane"
        names = []
        for i, d in enumerate(same_d):
            lim = road_limit if rng.random() < 0.8 else float(rng.choice(speed_choices))
            names.append(lane(f"{bid}L{i}", lkind, bid, ss, lambda s, d=d: np.full_like(s, d), lim))
        if kind == "connector" and n_same > 1 and rng.random() < 0.6:
            i = int(rng.integers(1, n_same))
            d0, d1 = same_d[i], same_d[i - 1]

            def blend(s, d0=d0, d1=d1, a=a, b=b):
                u = np.clip((s - a) / (b - a), 0, 1)
                return d0 + (d1 - d0) * (3 * u**2 - 2 * u**3)

            names.append(lane(f"{bid}X{i}", lkind, bid, ss, blend, float(rng.choice(speed_choices))))
        onames = []
        for j, d in enumerate(opp_d):
            onames.append(
                lane(f"{oid}L{j}", lkind, oid, ss, lambda s, d=d: np.full_like(s, d), road_limit, reverse=True)
            )
        dmax = (max(same_d + [0.0]) if not opp_d else max(opp_d)) + LANE_W / 2
        dmin = min(same_d) - LANE_W / 2
        sb = spine.at(ss, np.full_like(ss, LANE_W / 2))[:, :2]
        sr = spine.at(ss, np.full_like(ss, dmin))[:, :2]
        blocks[bid] = dict(id=bid, kind=kind, polygon=np.concatenate([sb, sr[::-1]]), lanes=names, inc=[], out=[])
        if opp_d:
            ob = spine.at(ss, np.full_like(ss, dmax))[:, :2]
            orr = spine.at(ss, np.full_like(ss, LANE_W / 2))[:, :2]
            blocks[oid] = dict(id=oid, kind=kind, polygon=np.concatenate([ob, orr[::-1]]), lanes=onames, inc=[], out=[])
        if kind == "connector":
            m = 1.0
            top = spine.at(ss, np.full_like(ss, dmax + m))[:, :2]
            bot = spine.at(ss, np.full_like(ss, dmin - m))[:, :2]
            inters[f"I{si}"] = np.concatenate([top, bot[::-1]])

    def link(a: str, b: str) -> None:
        """Block a leads into block b; each lane of a continues into the lane of b that
        starts where it ends."""
        blocks[a]["out"].append(b)
        blocks[b]["inc"].append(a)
        for lid in blocks[a]["lanes"]:
            end = lanes[lid]["centerline"][-1]
            for nid in blocks[b]["lanes"]:
                if np.allclose(lanes[nid]["centerline"][0], end, atol=1e-9):
                    lanes[lid]["succ"].append(nid)
                    lanes[nid]["pred"].append(lid)

    # lane graph: same-direction lanes continue into the next section
    for si in range(len(sections) - 1):
        link(f"B{si}", f"B{si + 1}")
        if n_opp:
            link(f"O{si + 1}", f"O{si}")
    route = [f"B{si}" for si in range(len(sections))]

    # ego
    r = rng.random()
    if seed >= 1000:
        r = 1.0  # calm: on a lane of the route, near its centre
    if r < 0.06 and n_opp:
        s_e, d_e = rng.uniform(-10, 40), opp_d[0] + rng.uniform(-0.8, 0.8)
        h_off = np.pi + rng.normal(0, 0.05)
    elif r < 0.1:
        s_e, d_e, h_off = rng.uniform(-10, 40), min(same_d) - rng.uniform(1.0, 2.5), rng.normal(0, 0.05)
    else:
        s_e = rng.uniform(s_start + 5, min(60.0, s_end - 60))
        d_e = float(rng.choice(same_d)) + (rng.uniform(-0.7, 0.7) if rng.random() < 0.8 else rng.uniform(-2.0, 2.0))
        h_off = rng.normal(0, 0.04) if rng.random() < 0.8 else rng.normal(0, 0.2)
        if seed >= 1000:
            d_e, h_off = float(rng.choice(same_d)) + rng.uniform(-0.4, 0.4), rng.normal(0, 0.02)
    p = spine.at(s_e, d_e)
    ego = dict(
        x=float(p[0]),
        y=float(p[1]),
        h=float((p[2] + h_off + np.pi) % (2 * np.pi) - np.pi),
        vx=float(rng.choice([0.0, rng.uniform(0, 3), rng.uniform(3, 16), rng.uniform(3, 16)])),
        ax=float(rng.uniform(-2, 1.5)),
    )

    # lights
    red = [[] for _ in range(STEPS)]
    conns = [lid for lid, L in lanes.items() if L["kind"] == "connector" and L["block"].startswith("B")]
    if conns and rng.random() < 0.7:
        chosen = [c for c in conns if rng.random() < 0.7] or conns[:1]
        k0 = int(rng.choice([0, 0, 0, 5, 20, 45]))
        k1 = STEPS if rng.random() < 0.8 else int(rng.integers(k0 + 1, STEPS + 1))
        for t in range(k0, k1):
            red[t] = list(chosen)

    # agents
    agents = []
    calm = seed >= 1000  # the calm profile: sparse traffic that mostly keeps to its lanes
    n_ag = int(rng.choice([0, 3, 8, 15, 25, 70] if rng.random() < 0.97 else [70]))
    if calm:
        n_ag = int(rng.choice([0, 2, 4, 6, 10]))
    cats = (
        ["vehicle"] * 8 + ["pedestrian"] * 2 + ["bicycle"] + ["traffic_cone", "barrier", "generic_object", "czone_sign"]
    )
    sizes = {
        "vehicle": (4.0, 5.5, 1.7, 2.2),
        "pedestrian": (0.5, 0.8, 0.5, 0.8),
        "bicycle": (1.6, 1.9, 0.5, 0.8),
        "traffic_cone": (0.3, 0.5, 0.3, 0.5),
        "barrier": (1.5, 2.5, 0.4, 0.6),
        "generic_object": (0.5, 2.0, 0.5, 2.0),
        "czone_sign": (0.5, 1.0, 0.3, 0.6),
    }
    dt = 0.1
    for k in range(n_ag):
        cat = str(rng.choice(cats))
        lo_l, hi_l, lo_w, hi_w = sizes[cat]
        size = (rng.uniform(lo_l, hi_l), rng.uniform(lo_w, hi_w), 1.6)
        moving = cat in ("vehicle", "pedestrian", "bicycle")
        where = rng.random()
        if calm:
            where = 0.6 * where if where < 0.7 else (0.6 + 0.2 * (where - 0.7) / 0.2 if where < 0.9 else 0.95)
        if where < 0.6 and calm:
            d = float(rng.choice(same_d)) + rng.normal(0, 0.2)
            s = s_e + rng.uniform(10, 90)
            hdir = 0.0
        elif where < 0.6:
            d = float(rng.choice(same_d)) + rng.normal(0, 0.4)
            s = s_e + rng.uniform(-25, 90)
            hdir = 0.0
        elif where < 0.8 and opp_d:
            d = float(rng.choice(opp_d)) + rng.normal(0, 0.4)
            s = s_e + rng.uniform(-20, 120)
            hdir = np.pi
        elif where < 0.9:
            d = rng.uniform(min(same_d) - 4, (max(opp_d) if opp_d else 0) + 4)
            s = s_e + rng.uniform(-10, 60)
            hdir = rng.uniform(-np.pi, np.pi)
        else:
            d = rng.uniform(-30, 30)
            s = s_e + rng.uniform(60, 250)
            hdir = rng.uniform(-np.pi, np.pi)
        if k == 0 and rng.random() < 0.15 and not calm:  # touching the ego at t0
            s, d, hdir = s_e + rng.uniform(-1, 5), d_e + rng.uniform(-1.5, 1.5), rng.normal(0, 0.2)
        if calm and not moving:  # statics on the verge
            d = min(same_d) - LANE_W / 2 - rng.uniform(0.5, 3.0)
        if calm and cat == "pedestrian":
            d, hdir = min(same_d) - LANE_W / 2 - rng.uniform(1.0, 4.0), 0.0
        s = float(np.clip(s, spine.s[0], spine.s[-1]))
        q = spine.at(s, d)
        h = q[2] + hdir + rng.normal(0, 0.05)
        v0 = 0.0
        if moving:
            top = {"vehicle": 15.0, "pedestrian": 2.0, "bicycle": 6.0}[cat]
            v0 = float(rng.choice([0.0, rng.uniform(0, top), rng.uniform(0, top)]))
        acc = rng.uniform(-2.5, 1.5) if moving else 0.0
        om = rng.normal(0, 0.08 if not calm else 0.01) if moving else 0.0
        dvel = rng.normal(0, 0.15) if rng.random() < 0.3 else 0.0
        if calm:
            h = q[2] + hdir + rng.normal(0, 0.01)
            dvel = rng.normal(0, 0.03)
            if cat == "vehicle":
                v0 = float(rng.uniform(2, 14)) if rng.random() < 0.8 else 0.0
        if moving and rng.random() < 0.06 and not calm:
            dvel = np.pi  # reversing
        pos = np.array(q[:2])
        poses, vels = [], []
        v, hh = v0, h
        for _ in range(STEPS):
            dirv = np.array([np.cos(hh + dvel), np.sin(hh + dvel)])
            poses.append([pos[0], pos[1], (hh + np.pi) % (2 * np.pi) - np.pi])
            vels.append(v * dirv)
            pos = pos + dt * v * dirv
            v = max(0.0, v + dt * acc)
            hh = hh + dt * om
        valid = np.ones(STEPS, bool)
        u = rng.random()
        if u < 0.07:
            valid[: int(rng.integers(1, 30))] = False
        elif u < 0.13:
            valid[int(rng.integers(1, 40)) :] = False
        agents.append(
            dict(id=f"a{k}", category=cat, size=size, poses=np.array(poses), vels=np.array(vels), valid=valid)
        )
    return dict(
        seed=seed,
        spine_kind=spine.kind,
        lanes=lanes,
        blocks=blocks,
        intersections=inters,
        route=route,
        ego=ego,
        red=red,
        agents=agents,
        timestamp_us=int(1_600_000_000_000_000 + rng.integers(0, 10**12)),
    )


# ----------------------------------------------------------------- crafted lane graphs


class _Graph:
    """A small world of straight lanes (each a rectangle 3.5 m wide around its centreline),
    block polygons given as boxes; block links derived from the lane successors."""

    def __init__(self, name: str):
        self.name = name
        self.lanes: dict[str, dict] = {}
        self.blocks: dict[str, dict] = {}

    def block(self, bid: str, kind: str, x0: float, y0: float, x1: float, y1: float) -> None:
        poly = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
        self.blocks[bid] = dict(id=bid, kind=kind, polygon=poly, lanes=[], inc=[], out=[])

    def lane(self, lid: str, block: str, p0, p1, vertices: int = 5, succ: tuple[str, ...] = ()) -> None:
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        u = np.linspace(0.0, 1.0, vertices)[:, None]
        c = p0 + u * (p1 - p0)
        d = (p1 - p0) / np.linalg.norm(p1 - p0)
        n = np.array([-d[1], d[0]]) * LANE_W / 2
        poly = np.array([p0 + n, p1 + n, p1 - n, p0 - n])
        kind = "connector" if self.blocks[block]["kind"] == "connector" else "lane"
        self.lanes[lid] = dict(
            id=lid, kind=kind, block=block, centerline=c, polygon=poly, speed_limit=10.0, succ=list(succ), pred=[]
        )
        self.blocks[block]["lanes"].append(lid)

    def world(self, route: list[str], x: float, y: float, h: float) -> dict:
        for lane in self.lanes.values():
            for s in lane["succ"]:
                self.lanes[s]["pred"].append(lane["id"])
                a, b = lane["block"], self.lanes[s]["block"]
                if a != b and b not in self.blocks[a]["out"]:
                    self.blocks[a]["out"].append(b)
                    self.blocks[b]["inc"].append(a)
        return dict(
            seed=self.name,
            lanes=self.lanes,
            blocks=self.blocks,
            intersections={},
            route=route,
            ego=dict(x=x, y=y, h=h, vx=5.0, ax=0.0),
            red=[[] for _ in range(STEPS)],
            agents=[],
            timestamp_us=1_600_000_000_000_000,
        )


def _chain(name: str, n: int, length: float = 40.0) -> _Graph:
    """Roadblocks R0 .. R(n-1) east along y = 0, one lane each (a0, a1, ...), linked."""
    g = _Graph(name)
    for i in range(n):
        g.block(f"R{i}", "roadblock", i * length, -2.0, (i + 1) * length, 2.0)
    for i in range(n):
        succ = (f"a{i + 1}",) if i + 1 < n else ()
        g.lane(f"a{i}", f"R{i}", (i * length, 0.0), ((i + 1) * length, 0.0), succ=succ)
    return g


def crafted_route_worlds() -> list[dict]:
    """Lane graphs that take each branch of NAVSIM's route rule (names say which)."""
    out = []
    # the starting lane: two overlapping lanes, the ego heads more like the diagonal one
    g = _Graph("start lane by heading")
    g.block("R0", "roadblock", 0.0, -2.0, 40.0, 6.0)
    g.block("R1", "roadblock", 40.0, -2.0, 80.0, 6.0)
    g.lane("a0", "R0", (0.0, 0.0), (40.0, 0.0), succ=("a1",))
    g.lane("b0", "R0", (0.0, 0.0), (40.0, 3.5), succ=("b1",))
    g.lane("a1", "R1", (40.0, 0.0), (80.0, 0.0))
    g.lane("b1", "R1", (40.0, 3.5), (80.0, 3.5), vertices=3)
    out.append(g.world(["R0", "R1"], 5.0, 0.3, 0.06))
    # off route behind the first roadblock: the backward search prepends R0
    out.append(_chain("backward search", 4).world(["R1", "R2", "R3"], 20.0, 0.2, 0.01))
    # off route on a side road: not behind R1, so the forward search joins it at R2
    g = _chain("forward search", 4)
    g.block("S", "roadblock", 40.0, -30.0, 80.0, -2.0)
    g.lane("s0", "S", (45.0, -25.0), (80.0, 0.0), succ=("a2",))
    out.append(g.world(["R1", "R2", "R3"], 52.0, -20.0, float(np.arctan2(25.0, 35.0))))
    # a roadblock missing between two of the route's: filled in
    out.append(_chain("gap filled", 4).world(["R0", "R2", "R3"], 10.0, 0.0, 0.0))
    # a loop: the second connector overlaps the first, the route is cut before it
    g = _Graph("loop cut")
    g.block("R0", "roadblock", 0.0, -2.0, 40.0, 2.0)
    g.block("C0", "connector", 40.0, -10.0, 60.0, 10.0)
    g.block("R1", "roadblock", 60.0, -2.0, 100.0, 2.0)
    g.block("C1", "connector", 42.0, -8.0, 58.0, 8.0)
    g.block("R2", "roadblock", 40.0, 10.0, 60.0, 50.0)
    g.lane("a0", "R0", (0.0, 0.0), (40.0, 0.0), succ=("c0",))
    g.lane("c0", "C0", (40.0, 0.0), (60.0, 0.0), succ=("a1",))
    g.lane("a1", "R1", (60.0, 0.0), (100.0, 0.0), succ=("c1",))
    g.lane("c1", "C1", (50.0, -8.0), (50.0, 10.0), succ=("a2",))
    g.lane("a2", "R2", (50.0, 10.0), (50.0, 50.0))
    out.append(g.world(["R0", "C0", "R1", "C1", "R2"], 10.0, 0.0, 0.0))
    # no path to the last roadblock: the cheapest of the deepest lanes reached
    g = _Graph("no path found")
    for i in range(3):
        g.block(f"R{i}", "roadblock", i * 40.0, -2.0, (i + 1) * 40.0, 9.0)
    g.lane("a0", "R0", (0.0, 0.0), (40.0, 0.0), succ=("a1", "b1"))
    g.lane("a1", "R1", (40.0, 0.0), (80.0, 0.0))
    g.lane("b1", "R1", (40.0, 0.0), (80.0, 7.0))
    g.lane("a2", "R2", (80.0, 0.0), (120.0, 0.0))
    out.append(g.world(["R0", "R1", "R2"], 10.0, 0.0, 0.0))
    # the rear axle between two lanes, the footprint on both: the one holding the box centre,
    # though the other comes first and touches the footprint too
    g = _Graph("start lane holds the centre")
    g.block("R0", "roadblock", 0.0, -2.0, 40.0, 9.0)
    g.lane("b0", "R0", (0.0, 4.0), (40.0, 4.0))
    g.lane("a0", "R0", (0.0, 0.0), (40.0, 0.0))
    out.append(g.world(["R0"], 10.0, 2.0, -0.6))
    # the ego beside the road: the lane nearest its footprint
    g = _Graph("start lane nearest the footprint")
    g.block("R0", "roadblock", 0.0, -2.0, 40.0, 9.0)
    g.lane("b0", "R0", (0.0, 7.0), (40.0, 7.0))
    g.lane("a0", "R0", (0.0, 0.0), (40.0, 0.0))
    out.append(g.world(["R0"], 10.0, -6.0, 0.3))
    # off route on a road that reaches no route roadblock: the route stays as it is
    g = _chain("off route, unconnected", 3)
    g.block("O", "roadblock", 0.0, 20.0, 40.0, 24.0)
    g.lane("o0", "O", (0.0, 22.0), (40.0, 22.0))
    out.append(g.world(["R0", "R1", "R2"], 10.0, 22.0, 0.0))
    return out
