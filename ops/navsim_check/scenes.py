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
