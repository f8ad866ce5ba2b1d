"""A z-buffer rasteriser for convex faces in numpy + OpenCV: back-face culling, near-plane clipping,
per-face inverse-depth planes, decals painted on their parent face; flat Lambertian shading with fog.
It returns the image and the per-pixel instance ids, so ground truth visibility is exact."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from runtime.scenes.synth.shapes import MAX_POLY, Mesh

NEAR = 0.1  # metres: faces are clipped to z >= NEAR in the camera frame
SHIFT = 4  # sub-pixel bits for cv2 polygon filling
_ONE = 1 << SHIFT


@dataclass(frozen=True)
class DrawList:
    """Every face of one frame in world coordinates."""
    verts: np.ndarray  # [P, 3]
    faces: np.ndarray  # [F, MAX_POLY]
    normals: np.ndarray  # [F, 3]
    albedo: np.ndarray  # [F, 3]
    parent: np.ndarray  # [F] global index of a decal's face, -1 for solid faces
    instance: np.ndarray  # [F] 0 scenery, i + 1 for actor i


def place_mesh(mesh: Mesh, rot: np.ndarray, trans: np.ndarray, group_offsets: np.ndarray | None = None):
    """Local mesh -> world vertices [P, 3] and normals [F, 3]; group_offsets [5, 3] move animated vertices."""
    verts = mesh.verts if group_offsets is None else mesh.verts + group_offsets[mesh.group]
    return verts @ rot.T + trans, mesh.normals @ rot.T


def assemble(items: list) -> DrawList:
    """items: [(mesh, world verts [P, 3], world normals [F, 3], instance id)] -> one DrawList."""
    verts, faces, normals, albedo, parent, instance = [], [], [], [], [], []
    nv = nf = 0
    for mesh, v, n, inst in items:
        verts.append(v)
        faces.append(mesh.faces + nv)
        normals.append(n)
        albedo.append(mesh.albedo)
        parent.append(np.where(mesh.parent >= 0, mesh.parent + nf, -1))
        instance.append(np.full(len(mesh.faces), inst, dtype=np.int32))
        nv += len(v)
        nf += len(mesh.faces)
    if not items:
        z = np.zeros((0, 3))
        return DrawList(z, np.zeros((0, MAX_POLY), np.int32), z, z.astype(np.float32), np.zeros(0, np.int32),
                        np.zeros(0, np.int32))
    return DrawList(np.concatenate(verts), np.concatenate(faces), np.concatenate(normals),
                    np.concatenate(albedo), np.concatenate(parent).astype(np.int32), np.concatenate(instance))


def clip_near(poly: np.ndarray, near: float) -> np.ndarray | None:
    """Sutherland-Hodgman against the plane z = near for one closed polygon [n, 3] (camera frame)."""
    z = poly[:, 2]
    inside = z >= near
    if inside.all():
        return poly
    if not inside.any():
        return None
    nxt = np.roll(poly, -1, axis=0)
    crossing = inside != np.roll(inside, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crossing, (near - z) / (nxt[:, 2] - z), 0.0)
    cut = poly + t[:, None] * (nxt - poly)
    out = np.stack([poly, cut], axis=1)[np.stack([inside, crossing], axis=1)]  # [m, 3] in polygon order
    return out if len(out) >= 3 else None


def project(k: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Camera-frame points [..., 3] with z > 0 -> pixels [..., 2]."""
    return np.stack([k[0, 0] * pts[..., 0] / pts[..., 2] + k[0, 1] * pts[..., 1] / pts[..., 2] + k[0, 2],
                     k[1, 1] * pts[..., 1] / pts[..., 2] + k[1, 2]], axis=-1)


def shade(draw: DrawList, cam_pos: np.ndarray, sun_dir: np.ndarray, sun: float, ambient: float,
          haze: np.ndarray, fog_distance: float) -> np.ndarray:
    """Per-face colour [F, 3] float in [0, 1]: Lambert under sun + sky light, then distance fog."""
    lit = draw.albedo * (ambient + sun * np.clip(draw.normals @ sun_dir, 0.0, None))[:, None]
    centre = draw.verts[draw.faces].mean(axis=1)  # [F, 3]
    fog = 1.0 - np.exp(-np.linalg.norm(centre - cam_pos, axis=1) / fog_distance)
    return lit * (1 - fog)[:, None] + haze[None, :] * fog[:, None]


def rasterise(k: np.ndarray, world_to_cam: np.ndarray, draw: DrawList, colours: np.ndarray,
              background: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Draw the faces over background [H, W, 3] uint8 with colours [F, 3] float in [0, 1] -> (BGR uint8,
    instance id per pixel int32 [H, W]: 0 where no actor is seen), decals painted onto their parents."""
    height, width = background.shape[:2]
    rot, trans = world_to_cam[:3, :3], world_to_cam[:3, 3]
    cam_pos = -rot.T @ trans
    img = background.copy()
    ids = np.zeros((height, width), dtype=np.int32)
    if not len(draw.faces):
        return img, ids
    table = np.clip(colours * 255.0 + 0.5, 0, 255).astype(np.uint8)
    front = np.einsum("fi,fi->f", draw.normals, cam_pos - draw.verts[draw.faces[:, 0]]) > 1e-9  # [F] faces the camera
    idx = np.nonzero(front)[0]
    pts = (draw.verts @ rot.T + trans)[draw.faces[idx]]  # [F', MAX_POLY, 3] camera frame
    zmin, zmax = pts[..., 2].min(axis=1), pts[..., 2].max(axis=1)
    keep = zmax >= NEAR
    idx, pts, zmin = idx[keep], pts[keep], zmin[keep]
    whole = zmin >= NEAR
    polys = [None] * len(idx)
    px = project(k, np.where(whole[:, None, None], pts, 1.0))  # [F', MAX_POLY, 2]
    for i in np.nonzero(~whole)[0]:  # straddling the near plane: rare, clipped one by one
        clipped = clip_near(_unique_ring(pts[i]), NEAR)
        polys[i] = None if clipped is None else project(k, clipped)
    lo = np.full((len(idx), 2), np.inf)
    hi = np.full((len(idx), 2), -np.inf)
    lo[whole], hi[whole] = px[whole].min(axis=1), px[whole].max(axis=1)
    for i in np.nonzero(~whole)[0]:
        if polys[i] is not None:
            lo[i], hi[i] = polys[i].min(axis=0), polys[i].max(axis=0)
    x0 = np.clip(np.floor(lo[:, 0]), 0, width - 1).astype(np.int64)
    y0 = np.clip(np.floor(lo[:, 1]), 0, height - 1).astype(np.int64)
    x1 = np.clip(np.ceil(hi[:, 0]), 0, width - 1).astype(np.int64)
    y1 = np.clip(np.ceil(hi[:, 1]), 0, height - 1).astype(np.int64)
    visible = (hi[:, 0] >= 0) & (lo[:, 0] <= width - 1) & (hi[:, 1] >= 0) & (lo[:, 1] <= height - 1)

    # inverse depth over the image plane: 1/z = a u + b v + e for the face's plane n . p = c
    n_cam = draw.normals[idx] @ rot.T
    c = np.einsum("fi,fi->f", n_cam, pts[:, 0])  # [F']
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (n_cam[:, 0] / (fx * c)).astype(np.float32)
        b = (n_cam[:, 1] / (fy * c)).astype(np.float32)
        e = ((n_cam[:, 2] - n_cam[:, 0] * cx / fx - n_cam[:, 1] * cy / fy) / c).astype(np.float32)
    fixed = np.round(np.clip(px, -1e6, 1e6) * _ONE).astype(np.int32)
    corner = np.stack([x0, y0], axis=1) * _ONE

    zbuf = np.zeros((height, width), dtype=np.float32)
    solid = np.full((height, width), -1, dtype=np.int32)
    us = np.arange(width, dtype=np.float32)
    vs = np.arange(height, dtype=np.float32)
    parent, instance = draw.parent.tolist(), draw.instance.tolist()
    colour = table.tolist()
    # Python scalars: numpy scalar arithmetic costs microseconds a face in this loop
    a, b, e, face = a.tolist(), b.tolist(), e.tolist(), idx.tolist()
    x0, x1, y0, y1 = x0.tolist(), (x1 + 1).tolist(), y0.tolist(), (y1 + 1).tolist()
    for i in np.nonzero(visible)[0].tolist():
        if polys[i] is None and not whole[i]:
            continue
        f = face[i]
        xa, xb, ya, yb = x0[i], x1[i], y0[i], y1[i]
        mask = np.zeros((yb - ya, xb - xa), dtype=np.uint8)
        poly = fixed[i] - corner[i] if whole[i] else \
            np.round(np.clip(polys[i], -1e6, 1e6) * _ONE).astype(np.int32) - corner[i]
        cv2.fillConvexPoly(mask, poly, 1, cv2.LINE_8, SHIFT)
        m = mask.view(bool)
        p = parent[f]
        if p < 0:
            inv = a[i] * us[xa:xb] + (b[i] * vs[ya:yb] + e[i])[:, None]
            zr = zbuf[ya:yb, xa:xb]
            m &= inv > zr
            np.copyto(zr, inv, where=m)
            np.copyto(solid[ya:yb, xa:xb], f, where=m)
        else:
            m &= solid[ya:yb, xa:xb] == p
        region = img[ya:yb, xa:xb]
        cv2.subtract(region, region, region, mask)  # mask shares m's memory: zero, then add the colour
        cv2.add(region, tuple(colour[f]), region, mask)
        np.copyto(ids[ya:yb, xa:xb], instance[f], where=m)
    return img, ids


def _unique_ring(poly: np.ndarray) -> np.ndarray:
    """Drop the padding repeats of the last vertex."""
    n = len(poly)
    while n > 3 and np.array_equal(poly[n - 1], poly[n - 2]):
        n -= 1
    return poly[:n]
