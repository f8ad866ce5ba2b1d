"""Class meshes built from convex parts (boxes, slanted cabins, octagonal wheels) with flat-coloured decals
(windows, lights, stripes): local frame x forward, y left, z up, origin at the box's gravity centre."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

MAX_POLY = 8  # vertices a face may have (octagon caps)

# Corner c of a hexahedron is (x bit, y bit, z bit) = (c & 1, c >> 1 & 1, c >> 2 & 1); each face lists
# c0..c3 with c0->c1 the decal's a axis and c0->c3 its b axis (upwards on side faces).
_HEXA_FACES = {"front": (1, 3, 7, 5), "rear": (2, 0, 4, 6), "left": (3, 2, 6, 7), "right": (0, 1, 5, 4),
               "top": (4, 5, 7, 6), "bottom": (0, 2, 3, 1)}

GLASS = (0.30, 0.24, 0.20)
TYRE = (0.07, 0.07, 0.08)
DARK = (0.14, 0.14, 0.15)
HEADLIGHT = (0.85, 0.95, 0.97)
TAILLIGHT = (0.12, 0.10, 0.72)
PLATE = (0.85, 0.87, 0.88)


@dataclass(frozen=True)
class Mesh:
    verts: np.ndarray  # [P, 3] local metres
    group: np.ndarray  # [P] animation group: 0 fixed, 1/2 left/right foot, 3/4 left/right hand
    faces: np.ndarray  # [F, MAX_POLY] vertex indices, padded by repeating the last
    normals: np.ndarray  # [F, 3] outward, local
    albedo: np.ndarray  # [F, 3] BGR in [0, 1]
    parent: np.ndarray  # [F] face index a decal lies on, -1 for a solid face (decals follow their parent)


@dataclass(frozen=True)
class Style:
    """An instance's look; look-alikes share a style up to a small colour jitter."""
    primary: tuple  # BGR in [0, 1]
    secondary: tuple
    accent: tuple
    pattern: str  # "plain", "two_tone" or "stripe"
    rider: bool  # two-wheelers: ridden or parked
    variant: float  # [0, 1] shape variant (cabin length, backpack, ...)


class MeshBuilder:
    def __init__(self):
        self.verts, self.group, self.faces, self.normals, self.albedo, self.parent = [], [], [], [], [], []

    def _add_face(self, pts: np.ndarray, normal: np.ndarray, colour, parent: int = -1, groups=None) -> int:
        base = len(self.verts)
        self.verts.extend(pts)
        self.group.extend(groups if groups is not None else [0] * len(pts))
        idx = list(range(base, base + len(pts)))
        self.faces.append(idx + [idx[-1]] * (MAX_POLY - len(idx)))
        self.normals.append(normal / np.linalg.norm(normal))
        self.albedo.append(colour)
        self.parent.append(parent)
        return len(self.faces) - 1

    def hexa(self, corners: np.ndarray, colour, decals: dict | None = None, skip=("bottom",), group_low: int = 0):
        """A convex hexahedron with planar faces; decals: face name -> [(a0, a1, b0, b1, colour)].
        group_low animates the four z-low corners (a foot or a hand swinging)."""
        groups = [group_low if not (c >> 2 & 1) else 0 for c in range(8)]
        for name, (i0, i1, i2, i3) in _HEXA_FACES.items():
            if name in skip:
                continue
            quad = corners[[i0, i1, i2, i3]]
            normal = np.cross(quad[2] - quad[0], quad[3] - quad[1])
            f = self._add_face(quad, normal, colour, groups=[groups[i] for i in (i0, i1, i2, i3)])
            for a0, a1, b0, b1, dcol in (decals or {}).get(name, ()):
                pts = np.array([_bilinear(quad, a, b) for a, b in ((a0, b0), (a1, b0), (a1, b1), (a0, b1))])
                self._add_face(pts, normal, dcol, parent=f)

    def box(self, x0, x1, y0, y1, z0, z1, colour, decals=None, skip=("bottom",), group_low=0):
        return self.cabin(x0, x1, y0, y1, z0, z1, colour, decals=decals, skip=skip, group_low=group_low)

    def cabin(self, x0, x1, y0, y1, z0, z1, colour, top_x=None, top_inset=0.0, decals=None, skip=("bottom",),
              group_low=0):
        """A box whose top face may be shorter (top_x = (x0', x1')) and narrower: slanted screens."""
        tx0, tx1 = top_x if top_x is not None else (x0, x1)
        corners = np.zeros((8, 3))
        for c in range(8):
            hi = c >> 2 & 1
            corners[c, 0] = (tx1 if c & 1 else tx0) if hi else (x1 if c & 1 else x0)
            corners[c, 1] = (y1 - top_inset * hi) if c >> 1 & 1 else (y0 + top_inset * hi)
            corners[c, 2] = z1 if hi else z0
        self.hexa(corners, colour, decals, skip, group_low)

    def prism(self, axis: str, c0: float, c1: float, radius: float, a0: float, a1: float, colour, n: int = 8,
              caps: str = "both", lower_sides_only: bool = False):
        """A regular n-gon prism along `axis` ('y' wheels, 'z' canopies) centred at (c0, c1) in the other two
        axes (x, z for 'y'; x, y for 'z'), spanning a0..a1 along the axis. caps: 'both', 'hi' or 'lo';
        lower_sides_only drops the side faces above the axis (hidden in a vehicle's wheel arch)."""
        ang = (np.arange(n) + 0.5) * 2 * np.pi / n
        ring = np.stack([c0 + radius * np.cos(ang), c1 + radius * np.sin(ang)], axis=-1)  # [n, 2]

        def pt(p, a):
            return np.array([p[0], a, p[1]]) if axis == "y" else np.array([p[0], p[1], a])

        ax = np.array([0.0, 1.0, 0.0]) if axis == "y" else np.array([0.0, 0.0, 1.0])
        lo = np.array([pt(p, a0) for p in ring])
        hi = np.array([pt(p, a1) for p in ring])
        if caps in ("both", "hi"):
            self._add_face(hi, ax, colour)
        if caps in ("both", "lo"):
            self._add_face(lo[::-1], -ax, colour)
        for i in range(n):
            j = (i + 1) % n
            if lower_sides_only and np.sin((i + 1) * 2 * np.pi / n) > 0.01:
                continue
            quad = np.array([lo[i], lo[j], hi[j], hi[i]])
            mid = (quad.mean(axis=0) - pt((c0, c1), (a0 + a1) / 2))
            mid -= ax * (mid @ ax)
            self._add_face(quad, mid, colour)

    def build(self) -> Mesh:
        return Mesh(np.array(self.verts, dtype=np.float64), np.array(self.group, dtype=np.int32),
                    np.array(self.faces, dtype=np.int32), np.array(self.normals, dtype=np.float64),
                    np.array(self.albedo, dtype=np.float32), np.array(self.parent, dtype=np.int32))


def _bilinear(quad: np.ndarray, a: float, b: float) -> np.ndarray:
    return (1 - a) * (1 - b) * quad[0] + a * (1 - b) * quad[1] + a * b * quad[2] + (1 - a) * b * quad[3]


def _wheels(m: MeshBuilder, xs, y_in: float, y_out: float, z_ground: float, r: float):
    for x in xs:
        m.prism("y", x, z_ground + r, r, y_in, y_out, TYRE, caps="hi", lower_sides_only=True)
        m.prism("y", x, z_ground + r, r, -y_out, -y_in, TYRE, caps="lo", lower_sides_only=True)


def _car(m: MeshBuilder, w, l, h, st: Style):
    g = -h / 2
    r = float(np.clip(0.19 * h, 0.28, 0.38))
    belt = g + h * (0.52 + 0.06 * st.variant)
    y_out = w / 2
    y_body = w / 2 - 0.03
    _wheels(m, (0.31 * l, -0.30 * l), y_out - 0.21, y_out, g, r)
    body = st.primary
    side = {"front": [(0.06, 0.22, 0.5, 0.8, HEADLIGHT), (0.78, 0.94, 0.5, 0.8, HEADLIGHT),
                      (0.34, 0.66, 0.25, 0.5, DARK)],
            "rear": [(0.05, 0.2, 0.55, 0.8, TAILLIGHT), (0.8, 0.95, 0.55, 0.8, TAILLIGHT),
                     (0.4, 0.6, 0.25, 0.45, PLATE)]}
    if st.pattern == "stripe":
        side["left"] = side["right"] = [(0.03, 0.97, 0.48, 0.64, st.secondary)]
    m.box(-l / 2, l / 2, -y_body, y_body, g + 0.7 * r, belt, body, decals=side)
    roof = st.secondary if st.pattern == "two_tone" else body
    cx0, cx1 = -l * (0.36 + 0.1 * st.variant), l * 0.22
    glass_side = [(0.07, 0.47, 0.12, 0.88, GLASS), (0.53, 0.93, 0.12, 0.88, GLASS)]
    m.cabin(cx0, cx1, -y_body + 0.05, y_body - 0.05, belt, h / 2, roof,
            top_x=(cx0 + 0.18 * l * (1 - st.variant) + 0.1, cx1 - 0.17 * l), top_inset=0.12,
            decals={"front": [(0.05, 0.95, 0.06, 0.92, GLASS)], "rear": [(0.08, 0.92, 0.12, 0.88, GLASS)],
                    "left": glass_side, "right": glass_side})


def _bus(m: MeshBuilder, w, l, h, st: Style):
    g = -h / 2
    r = 0.5
    _wheels(m, (0.3 * l, -0.28 * l), w / 2 - 0.3, w / 2, g, r)
    wins = [(0.04 + 0.13 * i, 0.15 + 0.13 * i, 0.55, 0.86, GLASS) for i in range(7)]
    side = wins + [(0.02, 0.98, 0.3, 0.42, st.secondary)]
    decals = {"front": [(0.04, 0.96, 0.38, 0.9, GLASS), (0.1, 0.9, 0.92, 0.98, (0.2, 0.6, 0.95)),
                        (0.05, 0.17, 0.12, 0.2, HEADLIGHT), (0.83, 0.95, 0.12, 0.2, HEADLIGHT)],
              "rear": [(0.15, 0.85, 0.62, 0.86, GLASS), (0.05, 0.15, 0.15, 0.3, TAILLIGHT),
                       (0.85, 0.95, 0.15, 0.3, TAILLIGHT)],
              "left": side, "right": side + [(0.8, 0.9, 0.05, 0.86, GLASS)]}
    m.box(-l / 2, l / 2, -w / 2 + 0.03, w / 2 - 0.03, g + 0.28, h / 2 - 0.25, st.primary, decals=decals)
    m.box(-0.2 * l, 0.15 * l, -w / 2 + 0.5, w / 2 - 0.5, h / 2 - 0.25, h / 2, st.accent)


def _truck(m: MeshBuilder, w, l, h, st: Style):
    g = -h / 2
    r = 0.48
    cab = float(np.clip(0.27 * l, 1.7, 2.4))
    _wheels(m, (l / 2 - cab / 2, -l / 2 + 1.0, -l / 2 + 2.1), w / 2 - 0.35, w / 2, g, r)
    cab_top = g + h * (0.72 + 0.12 * st.variant)
    cab_glass = [(0.05, 0.45, 0.55, 0.9, GLASS)]
    m.box(l / 2 - cab, l / 2, -w / 2 + 0.04, w / 2 - 0.04, g + 0.45, cab_top, st.primary,
          decals={"front": [(0.05, 0.95, 0.55, 0.92, GLASS), (0.04, 0.16, 0.15, 0.25, HEADLIGHT),
                            (0.84, 0.96, 0.15, 0.25, HEADLIGHT)],
                  "left": cab_glass, "right": [(0.55, 0.95, 0.55, 0.9, GLASS)]})
    cargo = {"rear": [(0.49, 0.51, 0.05, 0.95, DARK), (0.05, 0.12, 0.03, 0.09, TAILLIGHT),
                      (0.88, 0.95, 0.03, 0.09, TAILLIGHT)]}
    if st.pattern != "plain":
        logo = [(0.15, 0.85, 0.25, 0.75, st.accent)] if st.pattern == "two_tone" else \
            [(0.02, 0.98, 0.1, 0.22, st.accent)]
        cargo["left"] = cargo["right"] = logo
    m.box(-l / 2, l / 2 - cab - 0.2, -w / 2 + 0.03, w / 2 - 0.03, g + 0.55, h / 2, st.secondary, decals=cargo)
    m.box(-l / 2 + 0.3, l / 2 - 0.3, -w / 2 + 0.35, w / 2 - 0.35, g + 0.4, g + 0.56, DARK)


def _trailer(m: MeshBuilder, w, l, h, st: Style):
    g = -h / 2
    r = 0.5
    _wheels(m, (-l / 2 + 1.3, -l / 2 + 2.5), w / 2 - 0.35, w / 2, g, r)
    ribs = [(0.05 + 0.15 * i, 0.07 + 0.15 * i, 0.02, 0.98, st.secondary) for i in range(7)] \
        if st.pattern == "stripe" else [(0.1, 0.9, 0.3, 0.7, st.secondary)] if st.pattern == "two_tone" else []
    m.box(-l / 2, l / 2, -w / 2 + 0.02, w / 2 - 0.02, g + 1.15, h / 2, st.primary,
          decals={"left": ribs, "right": ribs, "rear": [(0.49, 0.51, 0.04, 0.96, DARK),
                                                       (0.05, 0.12, 0.03, 0.08, TAILLIGHT),
                                                       (0.88, 0.95, 0.03, 0.08, TAILLIGHT)]})
    m.box(-l / 2 + 0.3, l / 2 - 0.6, -w / 2 + 0.4, w / 2 - 0.4, g + 0.95, g + 1.16, DARK)
    for y in (-w / 2 + 0.45, w / 2 - 0.6):
        m.box(l / 2 - 2.6, l / 2 - 2.45, y, y + 0.15, g, g + 0.96, DARK)


def _pedestrian(m: MeshBuilder, w, l, h, st: Style):
    """Standing person; the feet and hands swing (groups 1-4) as the instance walks."""
    g = -h / 2
    half = float(np.clip(0.28 * w, 0.15, 0.22))
    hip, top = g + 0.48 * h, g + 0.81 * h
    for side, grp in ((1, 1), (-1, 2)):
        y0, y1 = sorted((side * 0.03, side * half * 0.72))
        m.box(-0.07, 0.07, y0, y1, g, hip, st.secondary, group_low=grp)
    m.box(-0.12, 0.12, -half, half, hip, top, st.primary)
    for side, grp in ((1, 3), (-1, 4)):
        y0, y1 = sorted((side * half, side * (half + 0.07)))
        m.box(-0.05, 0.05, y0, y1, hip - 0.03 * h, top - 0.01, st.primary, group_low=grp)
    _head(m, 0.0, g + 0.86 * h, h / 2, st)
    m.box(-0.04, 0.04, -0.05, 0.05, top, g + 0.86 * h, st.accent)
    if st.variant > 0.7:  # backpack
        m.box(max(-l / 2, -0.25), -0.12, -half + 0.04, half - 0.04, g + 0.55 * h, g + 0.78 * h,
              (0.2, 0.25 + 0.2 * st.variant, 0.2))


def _head(m: MeshBuilder, x_c: float, z0: float, z1: float, st: Style):
    hair = (0.05 + 0.3 * st.variant, 0.08 + 0.25 * st.variant, 0.1 + 0.3 * st.variant)
    m.box(x_c - 0.1, x_c + 0.1, -0.09, 0.09, z0, z1, st.accent,
          decals={"rear": [(0.0, 1.0, 0.35, 1.0, hair)], "left": [(0.0, 1.0, 0.75, 1.0, hair)],
                  "right": [(0.0, 1.0, 0.75, 1.0, hair)], "front": [(0.0, 1.0, 0.85, 1.0, hair)]})


def _two_wheeler(m: MeshBuilder, w, l, h, st: Style, motor: bool):
    g = -h / 2
    r = min(0.31 if motor else 0.34, l / 4)
    half_tyre = 0.06 if motor else 0.025
    for x in (l / 2 - r, -l / 2 + r):
        m.prism("y", x, g + r, r, -half_tyre, half_tyre, TYRE, lower_sides_only=not motor)
    seat = g + min(0.72, 0.55 * h)
    if motor:
        m.box(-l / 2 + r, l / 2 - r - 0.05, -0.16, 0.16, g + 0.35, seat, st.primary,
              decals={"front": [(0.3, 0.7, 0.55, 0.9, HEADLIGHT)], "rear": [(0.3, 0.7, 0.6, 0.9, TAILLIGHT)]})
    else:
        m.box(-l / 2 + r, l / 2 - r, -0.02, 0.02, seat - 0.08, seat - 0.02, st.primary)
        m.box(-0.05, 0.05, -0.02, 0.02, g + r, seat, st.primary)
    bar_x0, bar_x1 = l / 2 - r - 0.12, l / 2 - r - 0.04
    bar_z = min(seat + 0.25, h / 2 - 0.05)
    m.box(bar_x0, bar_x1, -0.05, 0.05, g + r, bar_z, DARK)
    m.box(bar_x0, bar_x1, -w / 2 + 0.02, w / 2 - 0.02, bar_z - 0.04, bar_z, DARK)
    if st.rider and h / 2 - seat > 0.6:  # room for a seated rider
        half = min(0.19, w / 2 - 0.1)
        shirt, trousers = st.secondary, (0.2, 0.2, 0.22)
        for side in (1, -1):
            y0, y1 = sorted((side * 0.04, side * (half + 0.02)))
            m.box(-0.12, 0.2, y0, y1, seat - 0.3, seat, trousers)
        head = h / 2 - 0.24
        m.box(-0.3, -0.04, -half, half, seat, head - 0.04, shirt)
        for side in (1, -1):
            y0, y1 = sorted((side * half, side * (half + 0.06)))
            m.box(-0.12, bar_x0, y0, y1, head - 0.3, head - 0.18, shirt)
        _head(m, -0.17, head, h / 2, dataclasses.replace(st, accent=st.accent if not motor else st.primary))


_BUILDERS = {"car": _car, "bus": _bus, "truck": _truck, "trailer": _trailer, "pedestrian": _pedestrian,
             "motorcycle": lambda m, w, l, h, st: _two_wheeler(m, w, l, h, st, True),
             "bicycle": lambda m, w, l, h, st: _two_wheeler(m, w, l, h, st, False)}


def actor_mesh(category: str, size, style: Style) -> Mesh:
    """The mesh of one instance of `category` with box size [w, l, h]; every vertex lies inside the box."""
    w, l, h = (float(x) for x in size)
    m = MeshBuilder()
    _BUILDERS[category](m, w, l, h, style)
    mesh = m.build()
    assert np.all(np.abs(mesh.verts) <= np.array([l, w, h]) / 2 + 1e-6), category
    return mesh


def without_decals(mesh: Mesh) -> Mesh:
    """The same solid faces, decals dropped: the far level of detail."""
    keep = mesh.parent < 0
    return Mesh(mesh.verts, mesh.group, mesh.faces[keep], mesh.normals[keep], mesh.albedo[keep],
                mesh.parent[keep])


def building_mesh(width: float, depth: float, height: float, colour, glass) -> Mesh:
    """A block of `width` along x, `depth` along y, base at z = 0, with a window band on every floor."""
    m = MeshBuilder()
    floors = max(1, int(height // 3.2))
    bands = [(0.03, 0.97, (3.2 * i + 1.0) / height, (3.2 * i + 2.3) / height, glass) for i in range(floors)
             if (3.2 * i + 2.3) < height - 0.3]
    decals = {name: bands for name in ("front", "rear", "left", "right")}
    m.box(-width / 2, width / 2, -depth / 2, depth / 2, 0.0, height, colour, decals=decals)
    return m.build()


def tree_mesh(trunk_h: float, radius: float, crown_h: float, leaves) -> Mesh:
    m = MeshBuilder()
    m.box(-0.15, 0.15, -0.15, 0.15, 0.0, trunk_h + 0.3, (0.12, 0.2, 0.28))
    m.prism("z", 0.0, 0.0, radius, trunk_h, trunk_h + crown_h, leaves)
    return m.build()


def pole_mesh(height: float, arm: float) -> Mesh:
    m = MeshBuilder()
    grey = (0.35, 0.36, 0.37)
    m.box(-0.08, 0.08, -0.08, 0.08, 0.0, height, grey)
    m.box(-0.06, 0.06, 0.0, arm, height - 0.2, height, grey, skip=())
    return m.build()
