"""Bird's-eye-view plots of one scene in the ego's t0 frame, beside the front camera image.

Drawn: drivable area, intersections, lanes and connectors (outline + centreline), the
route centreline, connectors red at t0, agents at t0 (with their next 4 s), the ego box,
and every trajectory given (expert, planned, baselines). The ego's forward direction
points up, its left to the left.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from artifacts.atomic import write_bytes

CATEGORY_COLORS = {"vehicle": "#1f77b4", "pedestrian": "#9467bd", "bicycle": "#17becf"}
STATIC_COLOR = "#7f7f7f"
TRAJ_STYLES = {"human": ("#2ca02c", "-"), "constant_velocity": ("#ff7f0e", "--"), "pdm_closed": ("#8c564b", ":")}
MODEL_COLORS = ("#d62728", "#e377c2", "#bcbd22", "#9edae5", "#ff9896")
VIEW_FORWARD = (-15.0, 60.0)  # metres behind / ahead of the rear axle
VIEW_LATERAL = 30.0


def to_ego(points: np.ndarray, ego) -> np.ndarray:
    """Global (x, y) -> ego frame (x forward, y left) at t0."""
    c, s = np.cos(ego.heading), np.sin(ego.heading)
    d = np.asarray(points, float)[..., :2] - np.array([ego.x, ego.y])
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def _screen(local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego frame -> plot axes: horizontal = right (-y), vertical = forward (x)."""
    return -local[..., 1], local[..., 0]


def box_corners(x: float, y: float, heading: float, front: float, rear: float, width: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    local = np.array([[front, width / 2], [front, -width / 2], [-rear, -width / 2], [-rear, width / 2]])
    return np.stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]], -1)


def _poly(ax, ring: np.ndarray, ego, **kw) -> None:
    from matplotlib.patches import Polygon

    hx, hy = _screen(to_ego(ring, ego))
    ax.add_patch(Polygon(np.stack([hx, hy], -1), closed=True, **kw))


def _line(ax, pts: np.ndarray, ego, **kw) -> None:
    hx, hy = _screen(to_ego(pts, ego))
    ax.plot(hx, hy, **kw)


def draw_bev(ax, inputs, plans: dict[str, np.ndarray]) -> None:
    ego = inputs.ego
    m = inputs.map
    for ring in m.drivable_areas.rings:
        _poly(ax, ring, ego, facecolor="#e8e8e8", edgecolor="none", zorder=0)
    for ring in m.intersections.rings:
        _poly(ax, ring, ego, facecolor="#d6d6d6", edgecolor="none", zorder=1)
    red = set(inputs.traffic_lights.red_at(0))
    for lanes in (m.lanes, m.lane_connectors):
        for lane_id, ring, centre in zip(lanes.ids, lanes.polygons, lanes.centerlines):
            is_red = lane_id in red
            _poly(
                ax,
                ring,
                ego,
                facecolor="none",
                edgecolor="#d62728" if is_red else "#b0b0b0",
                linewidth=1.2 if is_red else 0.5,
                zorder=2,
            )
            _line(ax, centre, ego, color="#a0a0a0", linewidth=0.5, linestyle=(0, (4, 4)), zorder=2)
    _line(ax, inputs.route.centerline, ego, color="#1f77b4", linewidth=0.8, alpha=0.5, zorder=3, label="route")
    ag = inputs.agents
    for i, cat in enumerate(ag.categories):
        steps = np.flatnonzero(ag.valid[i])
        if not len(steps):
            continue
        color = CATEGORY_COLORS.get(cat, STATIC_COLOR)
        if ag.valid[i, 0]:
            x, y, h = ag.poses[i, 0]
            length, width = ag.sizes[i, 0], ag.sizes[i, 1]
            _poly(
                ax,
                box_corners(x, y, h, length / 2, length / 2, width),
                ego,
                facecolor=color,
                alpha=0.6,
                edgecolor=color,
                zorder=4,
            )
        if len(steps) > 1:
            _line(ax, ag.poses[i, steps, :2], ego, color=color, linewidth=0.6, alpha=0.4, zorder=4)
    v = inputs.vehicle
    _poly(
        ax,
        box_corners(ego.x, ego.y, ego.heading, v.rear_axle_to_front, v.rear_axle_to_rear, v.width),
        ego,
        facecolor="black",
        alpha=0.8,
        edgecolor="black",
        zorder=5,
    )
    k = 0
    for label, plan in plans.items():
        pts = np.vstack([[0.0, 0.0], np.asarray(plan, float)[:, :2]])
        name = label.split("@")[0]
        if name in TRAJ_STYLES:
            color, style = TRAJ_STYLES[name]
        else:
            color, style = MODEL_COLORS[k % len(MODEL_COLORS)], "-"
            k += 1
        hx, hy = _screen(pts)
        ax.plot(hx, hy, color=color, linestyle=style, marker="o", markersize=2.5, linewidth=1.4, zorder=6, label=label)
    ax.set_xlim(-VIEW_LATERAL, VIEW_LATERAL)
    ax.set_ylim(*VIEW_FORWARD)
    ax.set_aspect("equal")
    ax.set_xlabel("right [m]")
    ax.set_ylabel("forward [m]")
    ax.legend(loc="lower right", fontsize=6, framealpha=0.8)


def decode_jpeg(data: bytes) -> np.ndarray | None:
    """RGB image, or None when the bytes are not a readable image."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if img is None else img[:, :, ::-1]


def render_scene(inputs, plans: dict[str, np.ndarray], front: np.ndarray | None = None, title: str = "") -> bytes:
    """PNG bytes: the BEV, and the front image beside it when given."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.0 if front is not None else 4.5, 5.0), dpi=110)
    FigureCanvasAgg(fig)
    if front is not None:
        ax_bev, ax_img = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.3]})
        ax_img.imshow(front)
        ax_img.set_axis_off()
        ax_img.set_title("front camera", fontsize=8)
    else:
        ax_bev = fig.subplots(1, 1)
    draw_bev(ax_bev, inputs, plans)
    ax_bev.set_title(title or inputs.token, fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def write_scene_plot(
    path: Path, inputs, plans: dict[str, np.ndarray], front_jpeg: bytes | None = None, title: str = ""
) -> None:
    front = decode_jpeg(front_jpeg) if front_jpeg else None
    write_bytes(path, render_scene(inputs, plans, front, title))
