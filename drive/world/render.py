"""Pinhole camera rendering with opencv: road surface, lane markings, crosswalks, stop
lines, vehicles as shaded 3D boxes with brake lights, pedestrians, cones and barriers,
traffic-light heads with the lit lamp in its colour.

Drawn at 2x and reduced with INTER_AREA (cheap anti-aliasing).  Ground geometry is
clipped to the camera's ground wedge with shapely, so nothing behind the camera is
projected; boxes with a corner closer than the near plane are skipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SS = 2  # supersampling factor
NEAR = 0.5
FAR = 90.0
BGR_SKY_TOP, BGR_SKY_LOW = (200, 160, 110), (235, 215, 190)
BGR_GROUND = (70, 105, 85)
BGR_ROAD = (80, 80, 80)
BGR_WHITE = (235, 235, 235)
BGR_YELLOW = (40, 200, 235)
LAMP = {"red": (40, 40, 255), "yellow": (30, 210, 255), "green": (80, 230, 60)}
LAMP_OFF = (35, 35, 35)


@dataclass(frozen=True)
class CameraSpec:
    name: str
    yaw: float  # mounting yaw in base_link (rad, left positive)
    hfov: float  # horizontal field of view (rad)
    width: int
    height: int
    x: float = 1.5  # mount position in base_link (m)
    z: float = 1.6
    pitch: float = np.deg2rad(4.0)  # down

    @property
    def K(self) -> np.ndarray:
        f = (self.width / 2.0) / np.tan(self.hfov / 2.0)
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])

    def rotation(self) -> np.ndarray:
        """Columns are the optical axes (x right, y down, z forward) in base_link."""
        cy, sy, cp, sp = np.cos(self.yaw), np.sin(self.yaw), np.cos(self.pitch), np.sin(self.pitch)
        fwd = np.array([cy * cp, sy * cp, -sp])
        right = np.array([sy, -cy, 0.0])
        down = np.cross(fwd, right)
        return np.stack([right, down, fwd], axis=1)

    def quaternion(self) -> tuple[float, float, float, float]:
        return _quat_from_matrix(self.rotation())


def _quat_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    w = np.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    x = np.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0
    y = np.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0
    z = np.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0
    x = np.copysign(x, R[2, 1] - R[1, 2])
    y = np.copysign(y, R[0, 2] - R[2, 0])
    z = np.copysign(z, R[1, 0] - R[0, 1])
    return (float(x), float(y), float(z), float(w))


def camera_rig(views: int, width: int, height: int) -> list[CameraSpec]:
    specs = [CameraSpec("front", 0.0, np.deg2rad(90.0), width, height)]
    if views >= 3:
        specs += [
            CameraSpec("left", np.deg2rad(70.0), np.deg2rad(90.0), width, height),
            CameraSpec("right", np.deg2rad(-70.0), np.deg2rad(90.0), width, height),
        ]
    return specs


@dataclass
class Box:
    """A box to draw: centre on the ground, heading, size, base colour (BGR 0-255)."""

    x: float
    y: float
    heading: float
    length: float
    width: float
    height: float
    color: tuple[int, int, int]
    z0: float = 0.0
    brake: bool | None = None  # vehicles: brake lights on/off; None: no lights
    lamp: str | None = None  # traffic-light heads: which lamp is lit


class StaticScene:
    """Map geometry prepared once per log for every frame."""

    def __init__(self, world_map) -> None:
        from shapely.geometry import LineString, Polygon
        from shapely.ops import unary_union

        self.road = unary_union([Polygon(p).buffer(0) for p in world_map.drivable_areas.values()])
        marks = {"white": [], "yellow": [], "dashed": []}
        for line, style in world_map.markings:
            ls = LineString(line)
            if style == "dashed":
                n = int(ls.length // 9.0)
                for i in range(n + 1):
                    seg = _substring(ls, 9.0 * i, 9.0 * i + 3.0)
                    if seg is not None:
                        marks["dashed"].append(seg)
            else:
                marks[style].append(ls)
        self.marks = {
            "white": unary_union([g.buffer(0.1, cap_style="flat") for g in marks["white"] + marks["dashed"]]),
            "yellow": unary_union([g.buffer(0.1, cap_style="flat") for g in marks["yellow"]]),
        }
        paint = [Polygon(s) for cw in world_map.crosswalks.values() for s in cw.stripes]
        paint += [LineString(s).buffer(0.25, cap_style="flat") for s in world_map.stop_lines]
        self.paint = unary_union(paint) if paint else None
        self.heads = world_map.signal_heads


def _substring(ls, a: float, b: float):
    from shapely.ops import substring

    if a >= ls.length:
        return None
    return substring(ls, a, min(b, ls.length))


class Renderer:
    def __init__(self, spec: CameraSpec) -> None:
        self.spec = spec
        self.K = spec.K * np.array([[SS], [SS], [1.0]])
        self.R_cb = spec.rotation().T  # base_link -> optical
        self.t_b = np.array([spec.x, 0.0, spec.z])

    # -------------------------------------------------------------- transforms
    def _world_to_cam(self, ego: np.ndarray):
        c, s = np.cos(ego[2]), np.sin(ego[2])
        R_bw = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world -> base_link
        t_w = np.array([ego[0], ego[1], 0.0])
        R = self.R_cb @ R_bw
        t = -self.R_cb @ (R_bw @ t_w + self.t_b)
        return R, t

    def _project(self, P: np.ndarray, R, t) -> tuple[np.ndarray, np.ndarray]:
        pc = P @ R.T + t
        z = pc[:, 2]
        uv = (pc[:, :2] / np.maximum(z[:, None], 1e-6)) * np.array([self.K[0, 0], self.K[1, 1]]) + self.K[:2, 2]
        return uv, z

    def _wedge(self, ego: np.ndarray):
        from shapely.geometry import Polygon

        yaw = ego[2] + self.spec.yaw
        half = self.spec.hfov / 2 + np.deg2rad(4.0)
        cam = np.array([ego[0] + np.cos(ego[2]) * self.spec.x, ego[1] + np.sin(ego[2]) * self.spec.x])
        pts = []
        for r, a in ((NEAR, -half), (FAR, -half), (FAR, half), (NEAR, half)):
            # distance along the optical axis: stretch the side rays
            d = r / np.cos(half)
            pts.append(cam + d * np.array([np.cos(yaw + a), np.sin(yaw + a)]))
        return Polygon(pts)

    # ------------------------------------------------------------------- draw
    def _fill_ground(self, img, geom, color, R, t) -> None:
        import cv2

        if geom is None or geom.is_empty:
            return
        polys = getattr(geom, "geoms", [geom])
        out = []
        for g in polys:
            if g.geom_type != "Polygon" or g.is_empty:
                continue
            ext = np.asarray(g.exterior.coords)
            P = np.c_[ext, np.zeros(len(ext))]
            uv, z = self._project(P, R, t)
            if np.all(z > 0.05):
                out.append(np.round(uv * 16).astype(np.int32))
            for _hole in g.interiors:
                pass  # road/marking unions here have no holes worth drawing
        if out:
            cv2.fillPoly(img, out, color, lineType=cv2.LINE_8, shift=4)

    def _box(self, img, b: Box, R, t) -> None:
        import cv2

        c, s = np.cos(b.heading), np.sin(b.heading)
        lx, ly = b.length / 2, b.width / 2
        base = np.array([[lx, ly], [lx, -ly], [-lx, -ly], [-lx, ly]])
        xy = np.stack([b.x + c * base[:, 0] - s * base[:, 1], b.y + s * base[:, 0] + c * base[:, 1]], 1)
        corners = np.r_[np.c_[xy, np.full(4, b.z0)], np.c_[xy, np.full(4, b.z0 + b.height)]]
        uv, z = self._project(corners, R, t)
        if np.any(z < NEAR):
            return
        faces = {  # corner indices, outward normal (world), shade
            "front": ([0, 1, 5, 4], np.array([c, s, 0.0]), 0.85),
            "rear": ([2, 3, 7, 6], np.array([-c, -s, 0.0]), 0.7),
            "left": ([3, 0, 4, 7], np.array([-s, c, 0.0]), 0.6),
            "right": ([1, 2, 6, 5], np.array([s, -c, 0.0]), 0.75),
            "top": ([4, 5, 6, 7], np.array([0.0, 0.0, 1.0]), 1.0),
        }
        cam_w = -R.T @ t
        center = np.array([b.x, b.y, b.z0 + b.height / 2])
        for name, (idx, n, shade) in faces.items():
            fc = corners[idx].mean(0)
            if np.dot(n, cam_w - fc) <= 0:  # back face
                continue
            col = tuple(int(min(255, v * shade)) for v in b.color)
            cv2.fillConvexPoly(img, np.round(uv[idx] * 16).astype(np.int32), col, lineType=cv2.LINE_8, shift=4)
            if name == "rear" and b.brake is not None:
                self._brake_lights(img, b, c, s, R, t)
            if name == "front" and b.lamp is not None:
                self._lamps(img, b, c, s, R, t)
        del center

    def _quad(self, img, P: np.ndarray, color, R, t) -> None:
        import cv2

        uv, z = self._project(P, R, t)
        if np.all(z > NEAR):
            cv2.fillConvexPoly(img, np.round(uv * 16).astype(np.int32), color, lineType=cv2.LINE_8, shift=4)

    def _brake_lights(self, img, b: Box, c, s, R, t) -> None:
        col = (30, 30, 255) if b.brake else (30, 20, 90)
        rear = np.array([b.x - c * (b.length / 2 + 0.02), b.y - s * (b.length / 2 + 0.02)])
        side = np.array([-s, c])
        z0, z1 = b.z0 + 0.65 * b.height, b.z0 + 0.8 * b.height
        for sign in (1.0, -1.0):
            o0, o1 = sign * (b.width / 2 - 0.05), sign * (b.width / 2 - 0.45)
            p0, p1 = rear + o0 * side, rear + o1 * side
            self._quad(img, np.array([[*p0, z0], [*p1, z0], [*p1, z1], [*p0, z1]]), col, R, t)

    def _lamps(self, img, b: Box, c, s, R, t) -> None:
        face = np.array([b.x + c * (b.length / 2 + 0.02), b.y + s * (b.length / 2 + 0.02)])
        side = np.array([-s, c]) * (b.width * 0.32)
        for k, name in enumerate(("red", "yellow", "green")):
            zc = b.z0 + b.height * (0.8 - 0.3 * k)
            h = b.height * 0.12
            col = LAMP[name] if b.lamp == name else LAMP_OFF
            self._quad(
                img,
                np.array(
                    [
                        [*(face + side), zc - h],
                        [*(face - side), zc - h],
                        [*(face - side), zc + h],
                        [*(face + side), zc + h],
                    ]
                ),
                col,
                R,
                t,
            )

    def render(self, ego: np.ndarray, static: StaticScene, boxes: list[Box]) -> np.ndarray:
        import cv2

        W, H = self.spec.width * SS, self.spec.height * SS
        img = np.empty((H, W, 3), dtype=np.uint8)
        grad = np.linspace(0.0, 1.0, H)[:, None]
        for ch in range(3):
            img[:, :, ch] = (BGR_SKY_TOP[ch] * (1 - grad) + BGR_SKY_LOW[ch] * grad).astype(np.uint8)
        R, t = self._world_to_cam(ego)
        wedge = self._wedge(ego)
        self._fill_ground(img, wedge, BGR_GROUND, R, t)
        self._fill_ground(img, static.road.intersection(wedge), BGR_ROAD, R, t)
        self._fill_ground(img, static.marks["white"].intersection(wedge), BGR_WHITE, R, t)
        self._fill_ground(img, static.marks["yellow"].intersection(wedge), BGR_YELLOW, R, t)
        if static.paint is not None:
            self._fill_ground(img, static.paint.intersection(wedge), BGR_WHITE, R, t)
        cam_w = -R.T @ t
        visible = [b for b in boxes if wedge.buffer(3.0).contains(_point(b.x, b.y))]
        visible.sort(key=lambda b: -np.hypot(b.x - cam_w[0], b.y - cam_w[1]))
        for b in visible:
            self._box(img, b, R, t)
        return cv2.resize(img, (self.spec.width, self.spec.height), interpolation=cv2.INTER_AREA)


def _point(x: float, y: float):
    from shapely.geometry import Point

    return Point(x, y)


def signal_boxes(static: StaticScene, lamp_of_group) -> list[Box]:
    """A pole and a head per signal group; the head's front faces approaching traffic."""
    out = []
    for h in static.heads:
        x, y = float(h.position[0]), float(h.position[1])
        out.append(Box(x, y, h.facing, 0.15, 0.15, 4.6, (60, 60, 60)))
        out.append(Box(x, y, h.facing, 0.35, 0.45, 1.1, (40, 40, 40), z0=4.4, lamp=lamp_of_group(h.group)))
    return out
