"""The road: a smooth curved centreline (the ego's lane) with a cross-section of lanes, parking strips and
sidewalks, cross streets and crosswalks, and the ground polygons (world xy, z = 0) that paint it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DS = 0.5  # metres between centreline samples


@dataclass(frozen=True)
class RoadLayout:
    """Cross-section offsets d (metres, positive to the left of the ego's direction); the ego lane is d = 0,
    the leftmost of the lanes in its direction, right-hand traffic."""
    lane_width: float
    lanes_same: int
    lanes_oncoming: int
    shoulder: float  # parking strip beyond each edge line
    sidewalk: float

    @property
    def centre_line(self) -> float:
        return self.lane_width / 2

    @property
    def right_edge(self) -> float:
        return -self.lane_width / 2 - self.lane_width * (self.lanes_same - 1)

    @property
    def left_edge(self) -> float:
        return self.lane_width / 2 + self.lane_width * self.lanes_oncoming

    def same_lanes(self) -> list:
        return [-self.lane_width * i for i in range(self.lanes_same)]

    def oncoming_lanes(self) -> list:
        return [self.lane_width * (i + 1) for i in range(self.lanes_oncoming)]

    def parking(self, side: int) -> float:
        """Centre of the parking strip on the right (side -1) or left (+1)."""
        return self.right_edge - self.shoulder / 2 if side < 0 else self.left_edge + self.shoulder / 2

    def kerb(self, side: int) -> float:
        return self.right_edge - self.shoulder if side < 0 else self.left_edge + self.shoulder

    def outer(self, side: int) -> float:
        """Where the sidewalk ends and the lots (buildings, grass) begin."""
        return self.kerb(side) + side * self.sidewalk


@dataclass(frozen=True)
class Road:
    s0: float  # arc length of the first sample
    xy: np.ndarray  # [M, 2] world
    heading: np.ndarray  # [M] unwrapped, radians
    layout: RoadLayout
    cross_streets: tuple  # arc lengths where a straight street crosses
    crosswalks: tuple  # arc lengths of zebra crossings

    @property
    def s1(self) -> float:
        return self.s0 + DS * (len(self.xy) - 1)

    def pose(self, s, d=0.0) -> tuple[np.ndarray, np.ndarray]:
        """Arc length(s) s [...] and lateral offset(s) d -> world xy [..., 2] and heading [...]."""
        s = np.asarray(s, dtype=np.float64)
        grid = self.s0 + DS * np.arange(len(self.xy))
        h = np.interp(s, grid, self.heading)
        x = np.interp(s, grid, self.xy[:, 0]) - np.sin(h) * d
        y = np.interp(s, grid, self.xy[:, 1]) + np.cos(h) * d
        return np.stack([x, y], axis=-1), h

    def cross_frame(self, s_c: float) -> tuple[np.ndarray, np.ndarray]:
        """Centre (on the main road's centre line) and unit direction (to the left) of the cross street at s_c."""
        c, h = self.pose(s_c, self.layout.centre_line)
        return c, np.array([-np.sin(h), np.cos(h)])


def make_road(rng: np.random.Generator, s_lo: float, s_hi: float) -> Road:
    """A road covering arc lengths [s_lo, s_hi]; s = 0 sits at a random map position and heading."""
    n = int(np.ceil((s_hi - s_lo) / DS)) + 1
    s = s_lo + DS * np.arange(n)
    kappa = np.zeros(n)
    pos = s_lo
    while pos < s_hi:  # piecewise-constant curvature, radius >= 80 m so offsets never fold over
        seg = rng.uniform(40.0, 160.0)
        if rng.random() < 0.5:
            k = rng.choice([-1, 1]) * rng.uniform(1 / 500, 1 / 80)
            kappa[(s >= pos) & (s < pos + seg)] = k
        pos += seg
    win = int(20.0 / DS)  # blend curvature steps over 20 m, like a clothoid
    kappa = np.convolve(np.pad(kappa, win, mode="edge"), np.ones(2 * win + 1) / (2 * win + 1), mode="same")[win:-win]
    heading = np.cumsum(kappa) * DS
    heading -= np.interp(0.0, s, heading)
    heading += rng.uniform(-np.pi, np.pi)
    step = np.stack([np.cos(heading), np.sin(heading)], axis=-1) * DS
    xy = np.cumsum(step, axis=0)
    xy += rng.uniform(300.0, 1700.0, size=2) - np.array([np.interp(0.0, s, xy[:, 0]), np.interp(0.0, s, xy[:, 1])])
    layout = RoadLayout(lane_width=float(rng.uniform(3.2, 3.7)), lanes_same=int(rng.integers(1, 3)),
                        lanes_oncoming=int(rng.integers(1, 3)), shoulder=float(rng.uniform(2.4, 3.2)),
                        sidewalk=float(rng.uniform(2.5, 4.0)))
    span = s_hi - s_lo
    crosses = sorted(rng.uniform(s_lo + 60, s_hi - 60, size=int(rng.integers(0, 2 + int(span // 400)))))
    crosses = tuple(float(c) for i, c in enumerate(crosses) if i == 0 or c - crosses[i - 1] > 60)
    walks = [c + sign * (layout.lane_width + 3.0) for c in crosses for sign in (-1, 1)]
    mid = rng.uniform(s_lo + 40, s_hi - 40, size=int(rng.integers(1, 3 + int(span // 250))))
    walks += [w for w in mid if all(abs(w - c) > 15.0 for c in crosses)]
    walks = tuple(sorted(float(w) for w in walks))
    return Road(s_lo, xy, heading, layout, crosses, walks)


def _band(road: Road, s_a: float, s_b: float, d0: float, d1: float, step: float) -> np.ndarray:
    """The ground strip between offsets d0 < d1 over arc lengths [s_a, s_b] as one polygon [P, 2]."""
    s = np.linspace(s_a, s_b, max(2, int(np.ceil((s_b - s_a) / step)) + 1))
    right, _ = road.pose(s, d0)
    left, _ = road.pose(s[::-1], d1)
    return np.concatenate([right, left], axis=0)


def _quads(road: Road, s: np.ndarray, length: float, d0: float, d1: float) -> list:
    """Ground quads [4, 2] from arc length s to s + length between offsets d0 and d1, one per entry of s."""
    a0, _ = road.pose(s, d0)
    a1, _ = road.pose(s + length, d0)
    b1, _ = road.pose(s + length, d1)
    b0, _ = road.pose(s, d1)
    return list(np.stack([a0, a1, b1, b0], axis=1))  # Q x [4, 2]


def ground_polygons(road: Road, s_ego: float, reach: float, detail: float) -> list:
    """Ground paint within arc length reach of s_ego (dashes and zebras within detail):
    [(material, [polygon [P, 2] world xy, ...])] in paint order."""
    lay = road.layout
    s_a, s_b = max(road.s0, s_ego - reach), min(road.s1, s_ego + reach)
    q_a, q_b = max(road.s0, s_ego - detail), min(road.s1 - 3.0, s_ego + detail)
    paint = []
    walk = [_band(road, s_a, s_b, lay.outer(-1), lay.kerb(-1), 3.0), _band(road, s_a, s_b, lay.kerb(1), lay.outer(1), 3.0)]
    paint.append(("sidewalk", walk))
    paint.append(("asphalt", [_band(road, s_a, s_b, lay.kerb(-1), lay.kerb(1), 3.0)]))
    streets = []
    for s_c in road.cross_streets:
        if s_a - 20 < s_c < s_b + 20:
            c, u = road.cross_frame(s_c)
            t = np.array([u[1], -u[0]]) * lay.lane_width
            far = u * 70.0
            streets.append(np.array([c - far - t, c - far + t, c + far + t, c + far - t]))
    paint.append(("asphalt", streets))
    lines = [_band(road, s_a, s_b, lay.right_edge - 0.08, lay.right_edge + 0.08, 3.0),
             _band(road, s_a, s_b, lay.left_edge - 0.08, lay.left_edge + 0.08, 3.0)]
    dashed = [d - lay.lane_width / 2 for d in lay.same_lanes()[1:]] + \
             [d + lay.lane_width / 2 for d in lay.oncoming_lanes()[:-1]]
    starts = np.arange(np.ceil(q_a / 9.0) * 9.0, q_b, 9.0)
    for d in dashed:
        lines += _quads(road, starts, 3.0, d - 0.07, d + 0.07)
    paint.append(("paint", lines))
    c = lay.centre_line
    paint.append(("yellow", [_band(road, s_a, s_b, c - 0.22, c - 0.1, 3.0), _band(road, s_a, s_b, c + 0.1, c + 0.22, 3.0)]))
    zebra = []
    stripes = np.arange(lay.right_edge + 0.3, lay.left_edge - 0.3, 1.1)
    for s_w in road.crosswalks:
        if q_a < s_w < q_b:
            for d in stripes:
                zebra += _quads(road, np.array([s_w - 1.5]), 3.0, d, d + 0.55)
    paint.append(("paint", zebra))
    return paint
