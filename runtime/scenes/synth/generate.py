"""Scene assembly: the world of (seed, index), its frames rendered in all six cameras, exact annotations
(num_pts = visible pixels over all cameras), written as a startrack.scene/1 directory by SceneWriter."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from runtime.core.geometry import compose as compose_tf
from runtime.core.geometry import invert_transform, yaw_to_matrix, yaw_to_quat
from runtime.scenes.nuscenes_names import CAMERA_NAMES
from runtime.scenes.scene import Box, Frame
from runtime.scenes.synth.ground import Textures, make_textures, render_background, shadow_polygon, view_cache
from runtime.scenes.synth.render import assemble, place_mesh, rasterise, shade
from runtime.scenes.synth.rig import make_rig
from runtime.scenes.synth.road import ground_polygons
from runtime.scenes.synth.world import ANNOTATION_RANGE, DT, World, simulate_world
from runtime.scenes.writer import SceneWriter

START_US = 1_533_000_000_000_000  # an epoch-like first timestamp (2018, as nuScenes)
KEYFRAME_US = 500_000
ACTOR_RANGE = 120.0  # metres: actors farther away are not drawn (fog hides them)
PROP_RANGE = 200.0
PROP_DETAIL = 90.0  # scenery farther away is drawn without decals
NOISE_MARGIN = 16


def scene_name(seed: int, index: int) -> str:
    return f"synth-s{seed}-{index:03d}"


def _token(*parts) -> str:
    return hashlib.sha1("/".join(str(p) for p in parts).encode()).hexdigest()[:32]


@dataclass(frozen=True)
class SynthScene:
    name: str
    world: World
    cameras: dict  # name -> runtime.scenes.scene.Camera
    textures: Textures
    noise: np.ndarray  # [H + NOISE_MARGIN, W + NOISE_MARGIN, 3] int16 sensor noise, cropped per image
    views: dict  # camera name -> ground.ViewCache

    def frame_token(self, k: int) -> str:
        return _token(self.name, "frame", k)

    def instance_token(self, i: int) -> str:
        return _token(self.name, "instance", i)

    def timestamp_us(self, k: int) -> int:
        return START_US + k * KEYFRAME_US


def build_scene(seed: int, index: int, frames: int, width: int, height: int) -> SynthScene:
    """Everything about scene `index` of `seed` is drawn here from its own generator, so scenes are
    independent of each other and of the order they are made in."""
    rng = np.random.default_rng([seed, index])
    world = simulate_world(rng, frames)
    textures = make_textures(rng)
    noise = np.round(rng.normal(0.0, 1.6, size=(height + NOISE_MARGIN, width + NOISE_MARGIN, 3))).astype(np.int16)
    cameras = make_rig(width, height)
    wt = world.weather
    views = {name: view_cache(c.intrinsic, width, height, c.cam_to_ego[2, 3], wt.sky_top, wt.haze, wt.fog_distance)
             for name, c in cameras.items()}
    return SynthScene(scene_name(seed, index), world, cameras, textures, noise, views)


def _frame_geometry(scene: SynthScene, k: int):
    """The DrawList (actors in range, animated; scenery in range) and the shadows (outlines, centres, radii)."""
    w = scene.world
    j = w.grid_index(k)
    ego = w.ego_xy[j]
    sun_dir = w.weather.sun_dir[j]
    items, shadows = [], []
    for i, a in enumerate(w.actors):
        if not a.alive[j] or np.hypot(*(a.xy[j] - ego)) > ACTOR_RANGE:
            continue
        offsets = None
        if a.category == "pedestrian":
            moving = min(1.0, np.hypot(*a.velocity(j)) / 0.5)
            sw = np.sin(a.phase[j]) * moving * min(0.17, a.size[1] / 2 - 0.08)  # feet stay inside the box
            offsets = np.array([[0, 0, 0], [sw, 0, 0], [-sw, 0, 0], [-0.6 * sw, 0, 0], [0.6 * sw, 0, 0]])
        verts, normals = place_mesh(a.mesh, yaw_to_matrix(a.yaw[j]), np.array([*a.xy[j], a.size[2] / 2]), offsets)
        items.append((a.mesh, verts, normals, i + 1))
        shadows.append(shadow_polygon(verts, sun_dir))
    for p in w.props:
        dist = np.hypot(*(p.xy - ego))
        if dist <= PROP_RANGE:
            mesh = p.mesh if dist <= PROP_DETAIL else p.far_mesh
            items.append((mesh, mesh.verts, mesh.normals, 0))
            if dist <= ACTOR_RANGE:
                shadows.append(shadow_polygon(p.mesh.verts, sun_dir))
    shadows = [s for s in shadows if s is not None]
    centres = np.array([s.mean(axis=0) for s in shadows]).reshape(-1, 2)  # [S, 2]
    radii = np.array([np.hypot(*(s - c).T).max() for s, c in zip(shadows, centres)])
    return assemble(items), (shadows, centres, radii)


def render_frame(scene: SynthScene, k: int) -> dict:
    """Frame k in every camera: name -> (BGR uint8 [H, W, 3], instance ids int32 [H, W]: 0 for nothing,
    i + 1 where actor i is seen)."""
    w = scene.world
    j = w.grid_index(k)
    wt = w.weather
    draw, shadows = _frame_geometry(scene, k)
    paint = ground_polygons(w.road, w.ego_s[j], 400.0, 150.0)
    ego_to_world = w.ego_to_world(k)
    out = {}
    for c, name in enumerate(CAMERA_NAMES):
        cam = scene.cameras[name]
        cam_to_world = compose_tf(ego_to_world, cam.cam_to_ego)
        world_to_cam = invert_transform(cam_to_world)
        bg = render_background(cam.intrinsic, cam_to_world, cam.width, cam.height, scene.views[name], paint,
                               shadows, wt.materials, scene.textures, wt.sun_dir[j], wt.sun[j], wt.ambient[j],
                               0.004 * j * DT)
        colours = shade(draw, cam_to_world[:3, 3], wt.sun_dir[j], wt.sun[j], wt.ambient[j], wt.haze, wt.fog_distance)
        img, ids = rasterise(cam.intrinsic, world_to_cam, draw, colours, bg)
        out[name] = (_sensor(scene, img, wt.exposure[c], k, c), ids)
    return out


def _sensor(scene: SynthScene, img: np.ndarray, gain: float, k: int, c: int) -> np.ndarray:
    """Lens blur, per-camera exposure and fixed-pattern-free sensor noise (a crop that moves per image)."""
    img = cv2.GaussianBlur(img, (3, 3), 0.6)
    h, w = img.shape[:2]
    oy, ox = (7 * k + 3 * c) % NOISE_MARGIN, (5 * k + 11 * c) % NOISE_MARGIN
    noisy = img.astype(np.int16) * np.int16(round(gain * 64)) // 64 + scene.noise[oy:oy + h, ox:ox + w]
    return np.clip(noisy, 0, 255).astype(np.uint8)


def annotate(scene: SynthScene, k: int, views: dict) -> list:
    """Boxes of actors alive within ANNOTATION_RANGE of the ego at frame k, with num_pts from the id buffers."""
    w = scene.world
    j = w.grid_index(k)
    counts = sum(np.bincount(ids.ravel(), minlength=len(w.actors) + 1) for _, ids in views.values())
    boxes = []
    for i, a in enumerate(w.actors):
        if not a.alive[j] or np.hypot(*(a.xy[j] - w.ego_xy[j])) > ANNOTATION_RANGE:
            continue
        boxes.append(Box(scene.instance_token(i), a.category, np.array([a.xy[j, 0], a.xy[j, 1], a.size[2] / 2]),
                         a.size.copy(), yaw_to_quat(a.yaw[j]), a.velocity(j), int(counts[i + 1])))
    return boxes


def write_scene(out_root: str | Path, seed: int, index: int, frames: int, width: int, height: int,
                on_frame=None) -> Path:
    """Render and write scene `index` of `seed` to out_root/<name>/; on_frame() is called after each frame."""
    scene = build_scene(seed, index, frames, width, height)
    target = Path(out_root) / scene.name
    frame_list, annotations = [], {}
    with SceneWriter(target) as writer:
        for k in range(frames):
            views = render_frame(scene, k)
            images = {name: writer.write_image(f"{name}/{k:04d}.jpg", views[name][0]) for name in CAMERA_NAMES}
            token = scene.frame_token(k)
            frame_list.append(Frame(token, scene.timestamp_us(k), scene.world.ego_to_world(k), images))
            annotations[token] = annotate(scene, k, views)
            if on_frame is not None:
                on_frame()
        writer.set_scene(scene.name, scene.cameras, frame_list, lidar_to_ego=np.eye(4))  # the LiDAR: at the origin
        writer.set_annotations(annotations)
    return target
