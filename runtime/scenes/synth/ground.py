"""The background of every view: the ground (road paint through the camera's ground-plane projection, a
world-fixed texture through its homography, sun shadows, fog by row depth) and the sky with clouds."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from runtime.scenes.synth.render import clip_near, project

GROUND_NEAR = 0.3  # metres: ground polygons are clipped in front of the camera
TEX_RES = 0.05  # metres per texel of the ground tile
TEX_SIZE = 512  # texels, so the texture repeats every 25.6 m
CLOUD_H, CLOUD_W = 96, 1024  # panorama: elevation 0..CLOUD_TOP, azimuth 0..2 pi
CLOUD_TOP = np.radians(45.0)


@dataclass(frozen=True)
class Textures:
    ground: np.ndarray  # [TEX_SIZE, TEX_SIZE] uint8 brightness modulation, 128 = 1
    clouds: np.ndarray  # [CLOUD_H, CLOUD_W] uint8 cover, 255 = overcast


def _tileable_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth periodic noise in [-1, 1]: random cells upsampled with wrap-around."""
    base = rng.standard_normal((cells, cells)).astype(np.float32)
    big = np.tile(base, (3, 3))
    up = cv2.resize(big, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)[size:2 * size, size:2 * size]
    return up / (np.abs(up).max() + 1e-6)


def make_textures(rng: np.random.Generator) -> Textures:
    g = 0.10 * _tileable_noise(rng, TEX_SIZE, 8) + 0.06 * _tileable_noise(rng, TEX_SIZE, 32) \
        + 0.05 * rng.standard_normal((TEX_SIZE, TEX_SIZE)).astype(np.float32)
    cracks = rng.random((TEX_SIZE, TEX_SIZE)) < 0.0015
    g[cv2.dilate(cracks.astype(np.uint8), np.ones((2, 6), np.uint8)) > 0] -= 0.15  # dark patches and specks
    ground = np.clip((1.0 + g) * 128.0, 0, 255).astype(np.uint8)
    cover = rng.uniform(0.0, 0.8)
    n = 0.7 * _tileable_noise(rng, CLOUD_W, 16)[:CLOUD_H * 4:4] + 0.3 * _tileable_noise(rng, CLOUD_W, 64)[:CLOUD_H * 4:4]
    clouds = (np.clip((n - (1.0 - 2.0 * cover) * 0.5) * 2.5, 0.0, 1.0) * 255).astype(np.uint8)
    return Textures(ground, clouds)


def ground_to_image(k: np.ndarray, world_to_cam: np.ndarray) -> np.ndarray:
    """Homography [3, 3] from world ground points (x, y, 1) at z = 0 to pixels."""
    return k @ np.stack([world_to_cam[:3, 0], world_to_cam[:3, 1], world_to_cam[:3, 3]], axis=1)


def _fill(img: np.ndarray, k, world_to_cam, polys, value, row0: int, line_type: int):
    """Fill world-xy polygons (z = 0) into img, whose row 0 is image row row0. Quads are projected in one
    batch; only those crossing the near plane are clipped one by one."""
    if not polys:
        return
    rot, trans = world_to_cam[:3, :3], world_to_cam[:3, 3]
    out = []
    quads = [p for p in polys if len(p) == 4]
    if quads:
        cam = np.asarray(quads) @ rot[:, :2].T + trans  # [Q, 4, 3]
        z = cam[..., 2]
        whole = z.min(axis=1) >= GROUND_NEAR
        px = project(k, cam[whole])
        px[..., 1] -= row0
        out.extend(np.round(np.clip(px, -1e5, 1e5) * 16).astype(np.int32))
        polys = [q for q, zz in zip(quads, z) if zz.min() < GROUND_NEAR <= zz.max()] + \
                [p for p in polys if len(p) != 4]
    for poly in polys:
        cam = clip_near(poly @ rot[:, :2].T + trans, GROUND_NEAR)
        if cam is None:
            continue
        px = project(k, cam)
        px[:, 1] -= row0
        out.append(np.round(np.clip(px, -1e5, 1e5) * 16).astype(np.int32))
    if out:
        cv2.fillPoly(img, out, value, line_type, 4)


@dataclass(frozen=True)
class ViewCache:
    """What a camera's background needs that does not change over a scene (uint8 images for cv2 arithmetic)."""
    row0: int  # first ground row; the horizon is row cy
    sky_base: np.ndarray  # [row0, W, 3] uint8 gradient, haze to zenith
    sky_cloud: np.ndarray  # [row0, W, 3] uint8 what a full cloud adds to sky_base
    az_rel: np.ndarray  # [W] float32 azimuth of each column relative to the camera's yaw
    map_y: np.ndarray  # [row0, W] float32 row of the cloud panorama
    keep: np.ndarray  # [rows, W] uint8 255 * (1 - fog) of each ground row
    fog: np.ndarray  # [rows, W, 3] uint8 fog colour added to each ground row


def view_cache(k: np.ndarray, width: int, height: int, cam_height: float, sky_top: np.ndarray, haze: np.ndarray,
               fog_distance: float) -> ViewCache:
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    row0 = min(height, int(np.floor(cy)) + 1)
    du = (np.arange(width) - cx) / fx
    el = np.arctan2((cy - np.arange(row0))[:, None] / fy, np.sqrt(1.0 + du * du)[None, :])  # [Hs, W]
    t = (np.clip(el / 0.6, 0.0, 1.0) ** 0.7)[..., None]
    base = haze[None, None, :] * (1 - t) + sky_top[None, None, :] * t
    cloud = np.maximum(np.array([0.93, 0.93, 0.95])[None, None, :] * (0.8 + 0.2 * t), base)
    depth = cam_height * fy / np.maximum(np.arange(row0, height) - cy, 1e-3)
    fog = 1.0 - np.exp(-depth / fog_distance)
    u8 = lambda x: np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)
    fog_img = np.broadcast_to(fog[:, None, None] * haze[None, None, :], (height - row0, width, 3))
    return ViewCache(row0, u8(base), u8(cloud - base), (-np.arctan(du)).astype(np.float32),
                     (el / CLOUD_TOP * CLOUD_H).astype(np.float32),
                     u8(np.broadcast_to((1 - fog)[:, None], (height - row0, width))),
                     u8(fog_img))


def render_background(k: np.ndarray, cam_to_world: np.ndarray, width: int, height: int, cache: ViewCache,
                      paint: list, shadows: tuple, materials: dict, textures: Textures, sun_dir: np.ndarray,
                      sun: float, ambient: float, cloud_shift: float) -> np.ndarray:
    """BGR uint8 [H, W, 3] of ground and sky for a level camera (image y axis pointing down the world z).
    shadows: (outlines [[P, 2]], centres [S, 2], radii [S]) on the ground."""
    assert np.allclose(cam_to_world[:3, 1], [0, 0, -1], atol=1e-6), "cameras are level"
    world_to_cam = np.linalg.inv(cam_to_world)
    row0 = cache.row0
    out = np.empty((height, width, 3), dtype=np.uint8)
    direct = sun * max(sun_dir[2], 0.0)
    if row0 > 0:  # sky: gradient and clouds from the panorama, brighter under more light
        yaw = np.arctan2(cam_to_world[1, 2], cam_to_world[0, 2])
        col = ((cache.az_rel + np.float32(yaw + cloud_shift)) * np.float32(CLOUD_W / (2 * np.pi))) % CLOUD_W
        map_x = np.ascontiguousarray(np.broadcast_to(col, cache.map_y.shape))
        cover = cv2.remap(textures.clouds, map_x, cache.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        sky = cv2.add(cache.sky_base, cv2.multiply(cache.sky_cloud, cv2.merge([cover, cover, cover]), scale=1 / 255))
        out[:row0] = cv2.convertScaleAbs(sky, alpha=min(1.15, 0.55 + 0.5 * (ambient + direct)))
    if row0 >= height:
        return out

    rows = height - row0
    base = np.empty((rows, width, 3), dtype=np.uint8)
    base[:] = np.clip(materials["grass"] * 255.0, 0, 255).astype(np.uint8)
    for material, polys in paint:
        colour = tuple(float(x) for x in np.clip(materials[material] * 255.0, 0, 255))
        _fill(base, k, world_to_cam, polys, colour, row0, cv2.LINE_AA)
    shadow = np.zeros((rows, width), dtype=np.uint8)
    rot, trans = world_to_cam[:3, :3], world_to_cam[:3, 3]
    polys, centres, radii = shadows
    if len(polys):  # cull outlines wholly behind the camera or beside its view before clipping each
        c = centres @ rot[:, :2].T + trans  # [S, 3]
        half = (width / 2 + 1) / k[0, 0]
        near = (c[:, 2] + radii >= GROUND_NEAR) & (np.abs(c[:, 0]) - radii <= half * np.maximum(c[:, 2] + radii, 0))
        polys = [polys[i] for i in np.nonzero(near)[0]]
    for poly in polys:  # one by one: overlapping shadows must not cancel
        cam = clip_near(poly @ rot[:, :2].T + trans, GROUND_NEAR)
        if cam is not None:
            px = project(k, cam)
            px[:, 1] -= row0
            cv2.fillConvexPoly(shadow, np.round(np.clip(px, -1e5, 1e5) * 16).astype(np.int32), 1, cv2.LINE_8, 4)

    h_w2i = ground_to_image(k, world_to_cam)
    tile = TEX_RES * TEX_SIZE
    ox, oy = np.floor(cam_to_world[0, 3] / tile) * tile, np.floor(cam_to_world[1, 3] / tile) * tile
    to_tex = np.array([[1 / TEX_RES, 0, -ox / TEX_RES], [0, 1 / TEX_RES, -oy / TEX_RES], [0, 0, 1]])
    h_sub = to_tex @ np.linalg.inv(h_w2i) @ np.array([[1, 0, 0], [0, 1, row0], [0, 0, 1]])
    tex = cv2.warpPerspective(textures.ground, h_sub, (width, rows), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_WRAP)
    lit, dark = ambient + direct, ambient + 0.15 * direct
    gain = cv2.multiply(tex, cache.keep, scale=lit / 255.0)  # 128 = unit gain
    if len(polys):
        cv2.copyTo(cv2.multiply(tex, cache.keep, scale=dark / 255.0), shadow, gain)
    out[row0:] = cv2.add(cv2.multiply(base, cv2.merge([gain, gain, gain]), scale=1 / 128), cache.fog)
    return out


def shadow_polygon(verts: np.ndarray, sun_dir: np.ndarray) -> np.ndarray | None:
    """Outline [P, 2] on z = 0 of the shadow of points verts [N, 3] lit from sun_dir."""
    if sun_dir[2] <= 0.05:
        return None
    flat = verts[:, :2] - verts[:, 2:3] * (sun_dir[None, :2] / sun_dir[2])
    hull = cv2.convexHull(flat.astype(np.float32))
    return hull[:, 0, :].astype(np.float64)
