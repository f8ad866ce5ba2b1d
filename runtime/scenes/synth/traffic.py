"""Traffic and pedestrians: each actor's motion over the simulation grid from one behaviour (lanes, following
the ego, parked, walking, crossing, cycling, cross traffic, turning), kept only if it comes within annotation
range of the ego and collides with nothing; class sizes with per-instance jitter, look-alike styles."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from runtime.core.geometry import atan2
from runtime.scenes.nuscenes_names import TRACKING_CLASSES
from runtime.scenes.synth.road import Road
from runtime.scenes.synth.shapes import Mesh, Style, actor_mesh

DT = 0.05
SUB = 10  # grid steps per keyframe
ANNOTATION_RANGE = 60.0  # metres from the ego within which boxes are annotated
EGO_SIZE = (1.9, 4.7)  # w, l of the ego's footprint, centred EGO_CENTRE_X ahead of the ego origin
EGO_CENTRE_X = 1.3

SIZE_MEAN = {"car": (1.95, 4.6, 1.7), "truck": (2.5, 7.0, 3.0), "bus": (2.9, 11.0, 3.5),
             "trailer": (2.9, 12.0, 3.8), "motorcycle": (0.8, 2.1, 1.5), "bicycle": (0.6, 1.8, 1.3),
             "pedestrian": (0.7, 0.7, 1.8)}
SIZE_JITTER = {"car": (0.05, 0.08, 0.08), "truck": (0.05, 0.15, 0.08), "bus": (0.03, 0.08, 0.04),
               "trailer": (0.03, 0.1, 0.05), "motorcycle": (0.1, 0.06, 0.06), "bicycle": (0.1, 0.05, 0.06),
               "pedestrian": (0.08, 0.08, 0.06)}
assert set(SIZE_MEAN) == set(TRACKING_CLASSES)

CAR_COLOURS = [(0.92, 0.92, 0.92), (0.74, 0.74, 0.72), (0.42, 0.42, 0.43), (0.09, 0.09, 0.1), (0.14, 0.12, 0.66),
               (0.45, 0.2, 0.1), (0.75, 0.45, 0.18), (0.2, 0.38, 0.15), (0.58, 0.7, 0.78), (0.1, 0.72, 0.9),
               (0.15, 0.28, 0.45), (0.3, 0.55, 0.6)]
BUS_COLOURS = [(0.9, 0.9, 0.88), (0.7, 0.35, 0.1), (0.15, 0.15, 0.7), (0.1, 0.7, 0.9), (0.3, 0.6, 0.2)]
CLOTHES = [(0.15, 0.15, 0.7), (0.7, 0.4, 0.15), (0.2, 0.5, 0.2), (0.85, 0.85, 0.85), (0.1, 0.1, 0.1),
           (0.45, 0.2, 0.55), (0.2, 0.6, 0.85), (0.5, 0.5, 0.5), (0.6, 0.2, 0.3), (0.3, 0.3, 0.55)]
SKIN = [(0.55, 0.65, 0.85), (0.4, 0.5, 0.7), (0.25, 0.35, 0.5), (0.18, 0.25, 0.38)]
@dataclass(frozen=True)
class Actor:
    category: str
    size: np.ndarray  # [3] w, l, h
    style: Style
    mesh: Mesh
    xy: np.ndarray  # [G, 2] world centre
    yaw: np.ndarray  # [G]
    alive: np.ndarray  # [G] bool
    phase: np.ndarray  # [G] walking phase, radians

    def velocity(self, j: int) -> np.ndarray:
        return (self.xy[j + 1] - self.xy[j - 1]) / (2 * DT)


def _yaw_from_motion(xy: np.ndarray, default: np.ndarray) -> np.ndarray:
    """Heading along the motion; held while stationary (back-filled before the first move)."""
    d = np.gradient(xy, axis=0)
    moving = np.hypot(d[:, 0], d[:, 1]) > 0.2 * DT
    if not moving.any():
        return default
    yaw = atan2(d[:, 1], d[:, 0])  # runtime.core.geometry.atan2: the same bits whatever numpy's loop choice
    idx = np.where(moving, np.arange(len(xy)), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = np.argmax(moving)
    return yaw[idx]


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _footprint(xy: np.ndarray, yaw: np.ndarray, w: float, l: float, margin: float) -> np.ndarray:
    """Rectangle corners [S, 4, 2]."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = l / 2 + margin, w / 2 + margin
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # [S, 2, 2]
    return xy[:, None, :] + np.einsum("sij,kj->ski", rot, local)  # [S, 4, 2]


def _overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of rectangles a, b [S, 4, 2] -> [S] bool."""
    hit = np.ones(len(a), dtype=bool)
    for poly in (a, b):
        for e in range(2):
            axis = poly[:, e + 1] - poly[:, e]  # [S, 2]
            pa = np.einsum("ski,si->sk", a, axis)  # [S, 4] corners projected on the axis
            pb = np.einsum("ski,si->sk", b, axis)  # [S, 4]
            hit &= (pa.max(1) >= pb.min(1)) & (pb.max(1) >= pa.min(1))
    return hit


class Traffic:
    """Draws actors one behaviour at a time and keeps those that are seen near the ego and collide with nothing."""

    def __init__(self, rng: np.random.Generator, road: Road, t: np.ndarray, ego_s, ego_xy, ego_yaw, frames: int,
                 obstacles: list):
        """obstacles: static world rectangles [4, 2] (scenery) that no actor may enter."""
        self.rng, self.road, self.t, self.frames = rng, road, t, frames
        self.ego_s, self.ego_xy, self.ego_yaw = ego_s, ego_xy, ego_yaw
        self.keys = 1 + SUB * np.arange(frames)
        self.check = np.arange(1, len(t) - 1, SUB // 2)
        ego_c = ego_xy + EGO_CENTRE_X * np.stack([np.cos(ego_yaw), np.sin(ego_yaw)], -1)
        self.ego_fp = _footprint(ego_c[self.check], ego_yaw[self.check], *EGO_SIZE, 0.3)
        self.actors: list = []
        self.footprints: list = []  # (footprints [S, 4, 2], alive [S], bounds [4]) of accepted actors
        self.obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 4, 2)  # [O, 4, 2]
        self.obstacle_lo, self.obstacle_hi = self.obstacles.min(axis=1), self.obstacles.max(axis=1)
        lay = road.layout
        self.lane_speed = {d: rng.uniform(4.0, 14.0) for d in lay.same_lanes() + lay.oncoming_lanes()}
        self.styles: dict = {c: [] for c in TRACKING_CLASSES}

    # appearance ---------------------------------------------------------------------------------------
    def size(self, cat: str) -> np.ndarray:
        return np.array(SIZE_MEAN[cat]) * np.exp(self.rng.normal(0.0, SIZE_JITTER[cat]))

    def style(self, cat: str, rider: bool) -> Style:
        rng = self.rng
        pool = self.styles[cat]

        def jitter(c, sigma: float) -> tuple:
            return tuple(float(x) for x in np.clip(np.array(c) + rng.normal(0, sigma, 3), 0, 1))

        def pick(cols) -> tuple:
            return jitter(np.array(cols[rng.integers(len(cols))]) * rng.uniform(0.85, 1.1), 0.03)

        if pool and rng.random() < 0.3:  # a look-alike of an earlier instance
            base = pool[rng.integers(len(pool))]
            st = dataclasses.replace(base, primary=jitter(base.primary, 0.015), secondary=jitter(base.secondary, 0.015),
                                     rider=rider)
        else:
            if cat in ("car", "motorcycle", "bicycle"):
                prim, sec = pick(CAR_COLOURS), pick(CLOTHES if cat != "car" else CAR_COLOURS)
            elif cat == "bus":
                prim, sec = pick(BUS_COLOURS), pick(BUS_COLOURS)
            elif cat in ("truck", "trailer"):
                prim, sec = pick(CAR_COLOURS), (pick(CAR_COLOURS) if rng.random() < 0.5 else (0.9, 0.9, 0.9))
            else:
                prim, sec = pick(CLOTHES), pick(CLOTHES)
            acc = pick(SKIN) if cat == "pedestrian" else pick(CAR_COLOURS)
            pattern = str(rng.choice(["plain", "two_tone", "stripe"], p=[0.6, 0.2, 0.2]))
            st = Style(prim, sec, acc, pattern, rider, float(rng.random()))
        pool.append(st)
        return st

    # acceptance ---------------------------------------------------------------------------------------
    def offer(self, cat: str, size, xy, yaw, alive, rider: bool = True) -> bool:
        keys = self.keys[alive[self.keys]]
        if not len(keys) or np.hypot(*(xy[keys] - self.ego_xy[keys]).T).min() > ANNOTATION_RANGE:
            return False
        margin = 0.1 if cat == "pedestrian" else 0.15
        fp = _footprint(xy[self.check], yaw[self.check], size[0], size[1], margin)
        live = alive[self.check]
        lo, hi = fp[live].min(axis=(0, 1)), fp[live].max(axis=(0, 1))
        if (_overlap(fp, self.ego_fp) & live).any():
            return False
        near = np.nonzero(np.all(self.obstacle_hi >= lo, axis=1) & np.all(self.obstacle_lo <= hi, axis=1))[0]
        for rect in self.obstacles[near]:
            if (_overlap(fp, np.broadcast_to(rect, fp.shape)) & live).any():
                return False
        for other_fp, other_live, (olo, ohi) in self.footprints:
            if np.all(ohi >= lo) and np.all(olo <= hi) and (_overlap(fp, other_fp) & live & other_live).any():
                return False
        style = self.style(cat, rider)
        dist = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        self.actors.append(Actor(cat, size, style, actor_mesh(cat, size, style), xy, yaw, alive,
                                 dist / 1.3 * 2 * np.pi))
        self.footprints.append((fp, live, (lo, hi)))
        return True

    def meet(self, spread: float = 55.0) -> tuple[float, float]:
        """A time in the scene and an arc length near the ego then: where a new actor is placed."""
        j = self.rng.integers(1, len(self.t) - 1)
        return self.t[j], self.ego_s[j] + self.rng.uniform(-spread, spread)

    def frenet(self, s, d, default_yaw=None):
        xy, h = self.road.pose(s, d)
        return xy, _yaw_from_motion(xy, h if default_yaw is None else default_yaw)

    def vehicle(self, weights: dict) -> str:
        cats = list(weights)
        p = np.array([weights[c] for c in cats])
        return cats[self.rng.choice(len(cats), p=p / p.sum())]

    # behaviours ---------------------------------------------------------------------------------------
    def lane(self):
        rng, lay = self.rng, self.road.layout
        lanes = lay.same_lanes()[1:] + lay.oncoming_lanes()
        d0 = lanes[rng.integers(len(lanes))]
        sign = 1.0 if d0 <= 0 else -1.0
        v = self.lane_speed[d0]
        cat = self.vehicle({"car": 0.66, "truck": 0.1, "bus": 0.07, "motorcycle": 0.07, "trailer": 0.1})
        t_m, s_m = self.meet()
        s = s_m + sign * v * (self.t - t_m)
        d = np.full_like(s, d0)
        group = [lane for lane in (lay.same_lanes() if sign > 0 else lay.oncoming_lanes()) if lane != d0]
        if group and cat in ("car", "motorcycle") and rng.random() < 0.3:  # a lane change: a slow turn
            t_c = rng.uniform(self.t[0], self.t[-1])
            d = d0 + (group[0] - d0) * _smoothstep((self.t - t_c) / rng.uniform(3.0, 5.0))
        alive = np.ones(len(self.t), dtype=bool)
        if cat == "trailer":  # towed by a truck just ahead
            tsize = self.size("truck")
            tsize[1] = np.clip(tsize[1], 5.0, 6.5)
            size = self.size("trailer")
            xy, yaw = self.frenet(s + sign * (size[1] / 2 + tsize[1] / 2 + 0.6), d)
            if not self.offer("truck", tsize, xy, yaw, alive):
                return
        else:
            size = self.size(cat)
        xy, yaw = self.frenet(s, d)
        self.offer(cat, size, xy, yaw, alive)

    def follow(self):
        rng = self.rng
        cat = self.vehicle({"car": 0.8, "truck": 0.1, "bus": 0.05, "motorcycle": 0.05})
        size = self.size(cat)
        gap = rng.choice([-1, 1]) * rng.uniform(size[1] / 2 + 6.0, 45.0) + EGO_CENTRE_X
        s = self.ego_s + gap + 1.5 * np.sin(2 * np.pi * self.t / rng.uniform(8, 20) + rng.uniform(0, 6.3))
        xy, yaw = self.frenet(s, 0.0)
        self.offer(cat, size, xy, yaw, np.ones(len(self.t), dtype=bool))

    def parked(self):
        rng, lay = self.rng, self.road.layout
        side = int(rng.choice([-1, 1]))
        cat = self.vehicle({"car": 0.64, "truck": 0.07, "trailer": 0.1, "motorcycle": 0.07, "bicycle": 0.08,
                            "bus": 0.04})
        size = self.size(cat)
        _, s0 = self.meet()
        d = lay.parking(side) + rng.normal(0, 0.15)
        if cat == "bicycle":
            d = lay.kerb(side) + side * 0.5
            size[2] = np.clip(size[2], 1.0, 1.2)
        xy, h = self.road.pose(np.full(len(self.t), s0), d)
        flip = np.pi if side > 0 and rng.random() < 0.8 else 0.0
        yaw = h + flip + rng.normal(0, 0.04)
        self.offer(cat, size, xy, yaw, np.ones(len(self.t), dtype=bool), rider=False)

    def walker(self, pair_with=None):
        rng, lay = self.rng, self.road.layout
        side = int(rng.choice([-1, 1]))
        d = lay.kerb(side) + side * rng.uniform(0.8, max(0.9, lay.sidewalk - 1.2))
        v = 0.0 if rng.random() < 0.25 else rng.uniform(0.8, 1.7) * rng.choice([-1, 1])
        t_m, s_m = self.meet(45.0)
        s = s_m + v * (self.t - t_m)
        alive = np.ones(len(self.t), dtype=bool)
        if rng.random() < 0.3:  # comes out of / goes into a building during the scene
            a, b = sorted(rng.uniform(self.t[0], self.t[-1], size=2))
            alive = (self.t >= a) & (self.t <= b + 4.0)
        _, h = self.road.pose(s_m)
        xy, yaw = self.frenet(s, d, np.full(len(self.t), h + rng.uniform(-np.pi, np.pi)))
        size = self.size("pedestrian")
        if self.offer("pedestrian", size, xy, yaw, alive) and rng.random() < 0.25:  # a companion
            xy2, yaw2 = self.frenet(s + rng.normal(0, 0.3), d - side * 0.75, yaw)
            self.offer("pedestrian", self.size("pedestrian"), xy2, yaw2, alive)

    def crosser(self):
        rng, lay = self.rng, self.road.layout
        if self.road.crosswalks and rng.random() < 0.7:
            walks = np.array(self.road.crosswalks)
            near = walks[np.abs(walks - self.ego_s[rng.integers(len(self.t))]) < 80.0]
            if not len(near):
                return
            s_c = near[rng.integers(len(near))] + rng.normal(0, 0.5)
        else:
            s_c = self.meet(50.0)[1]
        side = int(rng.choice([-1, 1]))
        d_from = lay.kerb(side) + side * rng.uniform(0.3, 1.2)
        d_to = lay.kerb(-side) - side * rng.uniform(0.3, 1.2)
        along = rng.choice([-1, 1]) * 30.0
        pts = np.array([[s_c, d_from], [s_c, d_to], [s_c + along, d_to]])
        seg = np.hypot(*np.diff(pts, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        v = rng.uniform(1.0, 1.6)
        p = np.clip(v * (self.t - rng.uniform(self.t[0] - 5.0, self.t[-1])), 0.0, cum[-1])
        s, d = np.interp(p, cum, pts[:, 0]), np.interp(p, cum, pts[:, 1])
        xy, yaw = self.frenet(s, d)
        self.offer("pedestrian", self.size("pedestrian"), xy, yaw, np.ones(len(self.t), dtype=bool))

    def cyclist(self):
        rng, lay = self.rng, self.road.layout
        side = int(rng.choice([-1, 1]))
        d = (lay.right_edge - 0.7) if side < 0 else (lay.left_edge + 0.7)
        cat = "bicycle" if rng.random() < 0.75 else "motorcycle"
        v = (rng.uniform(3.0, 7.0) if cat == "bicycle" else rng.uniform(5.0, 10.0)) * (-side)
        t_m, s_m = self.meet()
        size = self.size(cat)
        if cat == "bicycle":
            size[2] = max(size[2], 1.55)  # with its rider
        xy, yaw = self.frenet(s_m + v * (self.t - t_m), d)
        self.offer(cat, size, xy, yaw, np.ones(len(self.t), dtype=bool))

    def _street_path(self, s_c: float, sign: float, turn: bool) -> np.ndarray:
        """World path along a cross street in direction sign * u, driving on the right; with turn, a right
        turn onto the main road's lanes at the intersection."""
        lay = self.road.layout
        c, u = self.road.cross_frame(s_c)
        t_dir = np.array([u[1], -u[0]])  # main road tangent
        a = lay.lane_width / 2 * sign  # lateral offset (along t) keeping right
        if not turn:
            p = np.linspace(-75.0, 75.0, 151) * sign
            return c + p[:, None] * u + a * t_dir
        lane = lay.same_lanes()[-1] if sign > 0 else lay.oncoming_lanes()[-1]
        b = lane - lay.centre_line  # u coordinate of the target lane
        r = self.rng.uniform(6.0, 10.0)
        start = b - sign * r
        p = np.linspace(-75.0 * sign, start, 60)
        leg1 = c + p[:, None] * u + a * t_dir
        ang = np.linspace(0, np.pi / 2, 16)[1:]
        centre_t = a + sign * r
        arc_t = centre_t - sign * r * np.cos(ang)
        arc_u = start + sign * r * np.sin(ang)
        leg2 = c + arc_u[:, None] * u + arc_t[:, None] * t_dir
        s_end = s_c + sign * r + a
        s3 = s_end + sign * np.arange(1.0, 200.0, 1.0)
        leg3, _ = self.road.pose(s3, lane)
        return np.concatenate([leg1, leg2, leg3], axis=0)

    def cross_traffic(self, turn: bool):
        rng = self.rng
        streets = [s for s in self.road.cross_streets if np.abs(self.ego_s - s).min() < 70.0]
        if not streets:
            return
        s_c = streets[rng.integers(len(streets))]
        path = self._street_path(s_c, float(rng.choice([-1, 1])), turn)
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
        cat = self.vehicle({"car": 0.75, "truck": 0.1, "bus": 0.05, "motorcycle": 0.05, "bicycle": 0.05})
        v = rng.uniform(4.0, 7.0) if turn else rng.uniform(4.0, 12.0)
        size = self.size(cat)
        if cat == "bicycle":
            size[2] = max(size[2], 1.55)
        p = v * (self.t - rng.uniform(self.t[0] - 8.0, self.t[-1]))
        alive = (p >= 0) & (p <= cum[-1])
        pc = np.clip(p, 0, cum[-1])
        xy = np.stack([np.interp(pc, cum, path[:, 0]), np.interp(pc, cum, path[:, 1])], -1)
        h = np.arctan2(*(path[1] - path[0])[::-1])
        self.offer(cat, size, xy, _yaw_from_motion(xy, np.full(len(self.t), h)), alive)

