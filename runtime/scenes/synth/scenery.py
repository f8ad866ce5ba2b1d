"""Static scenery, never annotated: buildings on the lots beyond the sidewalks, trees and lamp posts along
them, nothing across cross streets or crosswalks."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from runtime.core.geometry import yaw_to_matrix
from runtime.scenes.synth.road import Road
from runtime.scenes.synth.shapes import Mesh, building_mesh, pole_mesh, tree_mesh, without_decals

FACADES = [(0.62, 0.66, 0.7), (0.45, 0.5, 0.6), (0.3, 0.35, 0.55), (0.7, 0.7, 0.68), (0.5, 0.5, 0.5),
           (0.35, 0.42, 0.48), (0.55, 0.6, 0.5), (0.75, 0.8, 0.85)]


@dataclass(frozen=True)
class Prop:
    """Static scenery (buildings, trees, poles), never annotated: its mesh is already in world coordinates."""
    mesh: Mesh
    xy: np.ndarray  # [2] centre, for range culling
    footprint: np.ndarray  # [4, 2] world rectangle that actors must not enter
    far_mesh: Mesh  # the mesh without decals, drawn when far away


def place_props(rng: np.random.Generator, road: Road, s_lo: float, s_hi: float) -> list:
    """Buildings on lots beyond the sidewalks, trees and lamp posts along them, none across cross streets."""
    lay = road.layout
    out = []
    urban = rng.random()
    empty = rng.uniform(0.05, 0.5)
    tree_p = rng.uniform(0.0, 0.9)

    def clear(s, half):
        return all(abs(s - c) > lay.lane_width + half + 3.0 for c in road.cross_streets)

    def place(mesh: Mesh, s: float, d: float, turn: float = 0.0, base: tuple | None = None) -> Prop:
        """base: (x0, x1, y0, y1) of the part that stands on the ground (a trunk), default the whole mesh."""
        (xy,), (h,) = road.pose(np.array([s]), d)
        rot = yaw_to_matrix(h + turn)
        verts = mesh.verts @ rot.T + np.array([xy[0], xy[1], 0.0])
        if base is None:
            base = (mesh.verts[:, 0].min(), mesh.verts[:, 0].max(), mesh.verts[:, 1].min(), mesh.verts[:, 1].max())
        x0, x1, y0, y1 = base
        rect = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) @ rot[:2, :2].T + xy
        placed = dataclasses.replace(mesh, verts=verts, normals=mesh.normals @ rot.T)
        return Prop(placed, xy, rect, without_decals(placed))

    for side in (-1, 1):
        s = s_lo
        while s < s_hi:
            lot = rng.uniform(8.0, 30.0)
            if clear(s + lot / 2, lot / 2) and rng.random() > empty:
                depth = rng.uniform(8.0, 20.0)
                height = rng.uniform(4.0, 10.0) if rng.random() > urban else rng.uniform(8.0, 32.0)
                colour = np.clip(np.array(FACADES[rng.integers(len(FACADES))]) * rng.uniform(0.8, 1.15), 0, 1)
                glass = np.clip(np.array([0.32, 0.26, 0.2]) * rng.uniform(0.7, 1.3), 0, 1)
                mesh = building_mesh(lot - rng.uniform(0.5, 3.0), depth, height, tuple(colour), tuple(glass))
                setback = rng.uniform(0.5, 5.0) + lot * lot / 400.0  # room for the chord on curves
                out.append(place(mesh, s + lot / 2, lay.outer(side) + side * (setback + depth / 2)))
            s += lot + rng.uniform(0.0, 6.0)
        s = s_lo + rng.uniform(0, 10)
        while s < s_hi:
            if clear(s, 2.0) and all(abs(s - w) > 3.0 for w in road.crosswalks):
                if rng.random() < tree_p:
                    leaves = tuple(float(x) for x in np.clip(np.array([0.15, 0.38, 0.2]) * rng.uniform(0.7, 1.3, 3), 0, 1))
                    mesh = tree_mesh(rng.uniform(2.2, 3.2), rng.uniform(1.2, 2.0), rng.uniform(2.0, 4.0), leaves)
                    out.append(place(mesh, s, lay.outer(side) - side * 0.6, base=(-0.15, 0.15, -0.15, 0.15)))
                elif rng.random() < 0.3:
                    out.append(place(pole_mesh(rng.uniform(6.0, 8.0), 1.5), s, lay.kerb(side) + side * 0.35,
                                     turn=np.pi if side > 0 else 0.0, base=(-0.08, 0.08, -0.08, 0.08)))
            s += rng.uniform(8.0, 22.0)
    return out

