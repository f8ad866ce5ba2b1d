"""Video frames of a tracking result: the six cameras with the tracks' 3D wireframes beside an ego-centred
bird's-eye view (BEV), written as an mp4; numpy + OpenCV only."""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Mapping

import cv2
import numpy as np

from runtime.core.atomic_io import atomic_path
from runtime.core.errors import InputError
from runtime.core.geometry import boxes_world_to_ego, invert_transform, quat_to_matrix, quat_to_yaw, transform_points
from runtime.scenes.images import load_image
from runtime.scenes.nuscenes_names import CAMERA_NAMES
from runtime.scenes.scene import Box, Frame, Scene
from runtime.tracking.preprocess import ego_to_img, resize_image

NEAR = 0.1  # metres: wireframe edges are clipped to this camera depth before the perspective divide
BEV_RANGE = 55.0  # metres from the ego to each side of the BEV: the detection range (51.2 m) and a margin
BEV_RING_STEP = 10.0  # metres between range rings
EGO_SIZE = (1.9, 4.6)  # w, l of the drawn ego car, centred on the ego origin
MOSAIC_ORDER = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
GT_COLOUR = (150, 150, 150)
GT_HIDDEN_COLOUR = (90, 90, 90)  # ground truth with num_pts == 0 (not visible)
BEV_BACKGROUND = (32, 32, 32)
RING_COLOUR = (62, 62, 62)
FONT = cv2.FONT_HERSHEY_SIMPLEX

# Box points in units of the half extents (x along the length, y along the width, z up, gravity centre):
# 0-3 bottom (front-left, front-right, back-right, back-left), 4-7 the same on top, 8 bottom centre,
# 9 the middle of the bottom front edge (8 -> 9 is the heading tick).
_UNIT_POINTS = np.array([[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
                         [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1],
                         [0, 0, -1], [1, 0, -1]], dtype=np.float64)
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                   [0, 4], [1, 5], [2, 6], [3, 7], [8, 9]])


@dataclass(frozen=True)
class Layout:
    """Where everything sits in a video frame: camera tiles in a grid, the square BEV to their right."""
    width: int
    height: int
    tile_width: int
    tile_height: int
    tiles: dict  # camera name -> (x, y) of the tile's top-left pixel
    bev_x: int
    bev_y: int
    bev_side: int
    bev_range: float = BEV_RANGE

    @property
    def bev_scale(self) -> float:
        """Pixels per metre in the BEV."""
        return self.bev_side / (2.0 * self.bev_range)


def mosaic_order(scene: Scene) -> list[str]:
    """A nuScenes rig as front-left, front, front-right over back-left, back, back-right; any other in file order."""
    if set(scene.cameras) == set(CAMERA_NAMES):
        return list(MOSAIC_ORDER)
    return list(scene.cameras)


def frame_layout(scene: Scene, width: int = 1600, bev_range: float = BEV_RANGE) -> Layout:
    """Tiles of the first camera's aspect ratio, 3 a row, and a BEV as tall as the mosaic; about `width` wide
    in all, every size even (video codecs want that)."""
    cams = mosaic_order(scene)
    cols = min(3, len(cams))
    rows = math.ceil(len(cams) / cols)
    first = scene.cameras[cams[0]]
    aspect = first.height / first.width
    tile_w = max(2, 2 * round(width / (cols + rows * aspect) / 2))
    tile_h = max(2, 2 * round(tile_w * aspect / 2))
    tiles = {cam: ((i % cols) * tile_w, (i // cols) * tile_h) for i, cam in enumerate(cams)}
    side = rows * tile_h
    return Layout(cols * tile_w + side, side, tile_w, tile_h, tiles, cols * tile_w, 0, side, bev_range)


def track_colour(tracking_id: str) -> tuple[int, int, int]:
    """A vivid BGR colour from a hash of the id: the same id gets the same colour in every frame and run."""
    h = zlib.crc32(tracking_id.encode("utf-8"))
    hsv = np.array([[[h % 180, 190 + (h >> 8) % 66, 210 + (h >> 16) % 46]]], dtype=np.uint8)
    return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0])


def short_id(tracking_id: str) -> str:
    """The part of an id worth reading on screen: after the last '/' (ground-truth ids are scene/instance)."""
    return tracking_id.rsplit("/", 1)[-1][-8:]


@dataclass(frozen=True)
class DrawBoxes:
    """Boxes to draw, as equal-length arrays in the world frame."""
    center: np.ndarray  # [N, 3]
    size: np.ndarray  # [N, 3] w, l, h
    rotation: np.ndarray  # [N, 4] qw, qx, qy, qz
    velocity: np.ndarray  # [N, 2]
    ids: list  # [N] tracking ids (ground-truth instances)
    labels: list  # [N] class names
    hidden: np.ndarray  # [N] bool: ground truth with num_pts == 0 (drawn darker)

    def __len__(self) -> int:
        return len(self.ids)


def _rows(values: list, n: int) -> np.ndarray:
    return np.array(values, dtype=np.float64).reshape(len(values), n)  # [N, n], also for N = 0


def tracks_to_draw(boxes: Iterable[Mapping]) -> DrawBoxes:
    """Submission boxes (validated by runtime.evaluation.submission) -> DrawBoxes."""
    boxes = list(boxes)
    return DrawBoxes(*(_rows([b[key] for b in boxes], n)
                       for key, n in (("translation", 3), ("size", 3), ("rotation", 4), ("velocity", 2))),
                     [b["tracking_id"] for b in boxes], [b["tracking_name"] for b in boxes],
                     np.zeros(len(boxes), dtype=bool))


def annotations_to_draw(boxes: Iterable[Box]) -> DrawBoxes:
    boxes = list(boxes)
    return DrawBoxes(_rows([b.translation for b in boxes], 3), _rows([b.size for b in boxes], 3),
                     _rows([b.rotation for b in boxes], 4), _rows([b.velocity for b in boxes], 2),
                     [b.instance for b in boxes], [b.category for b in boxes],
                     np.array([b.num_pts == 0 for b in boxes], dtype=bool))


def box_points(boxes: DrawBoxes) -> np.ndarray:
    """The 10 wireframe points of each box (see _UNIT_POINTS) in the world frame -> [N, 10, 3]."""
    half = boxes.size[:, [1, 0, 2]] / 2.0  # [N, 3] half length, half width, half height
    local = _UNIT_POINTS[None] * half[:, None, :]  # [N, 10, 3]
    return np.einsum("nij,nkj->nki", quat_to_matrix(boxes.rotation), local) + boxes.center[:, None, :]  # [N, 10, 3]


def clip_to_depth(a: np.ndarray, b: np.ndarray, near: float = NEAR) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments a -> b [E, 3] as (u*d, v*d, d) (an affine image of 3D space, so cutting here is cutting in
    3D) -> (keep [E], a', b'): the part of each kept segment with depth >= near. Without the cut, a point
    behind the camera divides by a negative depth and the edge wraps across the image."""
    da, db = a[:, 2], b[:, 2]
    keep = (da >= near) | (db >= near)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(keep & ((da < near) | (db < near)), (near - da) / (db - da), 0.0)[:, None]  # [E, 1]
    cut = a + t * (b - a)
    return keep, np.where((da < near)[:, None], cut, a), np.where((db < near)[:, None], cut, b)


def clip_to_rect(p0: np.ndarray, p1: np.ndarray, width: int, height: int):
    """Liang-Barsky: the part of segment p0 -> p1 (float pixels) inside [0, width-1] x [0, height-1], or None.
    Clipping in float keeps far-off endpoints from overflowing OpenCV's integer coordinates."""
    d = p1 - p0
    t0, t1 = 0.0, 1.0
    for p, q in ((-d[0], p0[0]), (d[0], width - 1 - p0[0]), (-d[1], p0[1]), (d[1], height - 1 - p0[1])):
        if p == 0:
            if q < 0:
                return None
        elif p < 0:
            t0 = max(t0, q / p)
        else:
            t1 = min(t1, q / p)
    if t0 > t1:
        return None
    return p0 + t0 * d, p0 + t1 * d


def _draw_segment(img: np.ndarray, p0, p1, colour, thickness: int) -> tuple | None:
    """Draw the visible part of a float segment; returns its integer end points, or None when nothing shows."""
    clipped = clip_to_rect(np.asarray(p0, np.float64), np.asarray(p1, np.float64), img.shape[1], img.shape[0])
    if clipped is None:
        return None
    q0, q1 = (tuple(int(v) for v in np.round(q)) for q in clipped)
    cv2.line(img, q0, q1, colour, thickness, cv2.LINE_8)
    return q0, q1


def _put_label(img: np.ndarray, text: str, x: int, y_bottom: int, colour, scale: float = 0.4) -> None:
    """Text whose lowest pixel sits at y_bottom, kept inside the image, outlined in black to read on any image."""
    (tw, th), base = cv2.getTextSize(text, FONT, scale, 1)
    x = int(min(max(x, 1), img.shape[1] - tw - 1))
    y = int(min(max(y_bottom - base, th + 1), img.shape[0] - base - 1))
    cv2.putText(img, text, (x, y), FONT, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (x, y), FONT, scale, colour, 1, cv2.LINE_AA)


def draw_camera_boxes(img: np.ndarray, ego_to_img_world: np.ndarray, points: np.ndarray, boxes: DrawBoxes) -> None:
    """Wireframes into one camera image. ego_to_img_world [4, 4]: world -> (u*d, v*d, d) at this image size."""
    labels = []
    for n in range(len(boxes)):
        h = transform_points(ego_to_img_world, points[n])  # [10, 3]
        if not np.any(h[:, 2] >= NEAR):
            continue
        keep, a, b = clip_to_depth(h[_EDGES[:, 0]], h[_EDGES[:, 1]])
        colour = track_colour(boxes.ids[n])
        ends = []
        for e in np.nonzero(keep)[0]:
            drawn = _draw_segment(img, a[e, :2] / a[e, 2], b[e, :2] / b[e, 2], colour, 2)
            if drawn is not None:
                ends.extend(drawn)
        if ends:
            top = min(ends, key=lambda p: p[1])
            labels.append((f"{short_id(boxes.ids[n])} {boxes.labels[n]}", top, colour))
    for text, (x, y), colour in labels:  # after every wireframe, so no edge crosses a label
        _put_label(img, text, x - 10, y - 3, colour)


def camera_tile(scene: Scene, frame: Frame, cam: str, layout: Layout, points: np.ndarray,
                boxes: DrawBoxes) -> np.ndarray:
    img = resize_image(load_image(scene, frame, cam), layout.tile_width, layout.tile_height).copy()
    world_to_ego = invert_transform(frame.ego_to_world)
    draw_camera_boxes(img, ego_to_img(scene.cameras[cam], layout.tile_width, layout.tile_height) @ world_to_ego,
                      points, boxes)
    (tw, th), base = cv2.getTextSize(cam, FONT, 0.4, 1)
    cv2.rectangle(img, (0, 0), (tw + 6, th + base + 4), (0, 0, 0), -1)
    cv2.putText(img, cam, (3, th + 3), FONT, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.rectangle(img, (0, 0), (img.shape[1] - 1, img.shape[0] - 1), (0, 0, 0), 1)
    return img


def bev_pixels(layout: Layout, xy: np.ndarray) -> np.ndarray:
    """Ego-frame points [..., 2] (x forward, y left) -> float pixels [..., 2] of the BEV image: forward is up."""
    c = layout.bev_side / 2.0
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([c - xy[..., 1] * layout.bev_scale, c - xy[..., 0] * layout.bev_scale], axis=-1)


def _footprints(center: np.ndarray, yaw: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Ego-frame box footprints [N, 4, 2] (front-left, front-right, back-right, back-left) from centres [N, 2]."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # [N, 2, 2]
    local = _UNIT_POINTS[None, :4, :2] * size[:, None, [1, 0]] / 2.0  # [N, 4, 2]
    return np.einsum("nij,nkj->nki", rot, local) + center[:, None, :]  # [N, 4, 2]


def _inside(p: np.ndarray, side: int) -> bool:
    return bool(0 <= p[0] <= side - 1 and 0 <= p[1] <= side - 1)


def _draw_polygon(img: np.ndarray, pts: np.ndarray, colour, thickness: int) -> None:
    for i in range(len(pts)):
        _draw_segment(img, pts[i], pts[(i + 1) % len(pts)], colour, thickness)


def draw_bev(layout: Layout, ego_to_world: np.ndarray, boxes: DrawBoxes, gt: DrawBoxes | None) -> np.ndarray:
    """The BEV image [side, side, 3]: rings every 10 m, ground truth thin grey, the ego, then the tracks as
    footprints with a heading tick, a 1-second velocity arrow and the id."""
    side = layout.bev_side
    img = np.full((side, side, 3), BEV_BACKGROUND, dtype=np.uint8)
    centre = (side // 2, side // 2)
    for r in np.arange(BEV_RING_STEP, layout.bev_range * 1.5, BEV_RING_STEP):
        cv2.circle(img, centre, int(round(r * layout.bev_scale)), RING_COLOUR, 1, cv2.LINE_AA)
    if gt is not None and len(gt):
        g_centre, g_yaw, _ = boxes_world_to_ego(ego_to_world, gt.center, quat_to_yaw(gt.rotation), gt.velocity)
        for n, foot in enumerate(_footprints(g_centre[:, :2], g_yaw, gt.size)):
            _draw_polygon(img, bev_pixels(layout, foot), GT_HIDDEN_COLOUR if gt.hidden[n] else GT_COLOUR, 1)
    ego = _footprints(np.zeros((1, 2)), np.zeros(1), np.array([[EGO_SIZE[0], EGO_SIZE[1], 1.0]]))[0]
    ego_px = np.round(bev_pixels(layout, ego)).astype(np.int32)
    cv2.fillPoly(img, [ego_px], (235, 235, 235))
    nose = np.round(bev_pixels(layout, np.array([[EGO_SIZE[1] / 2, 0.0], [EGO_SIZE[1] / 4, 0.6],
                                                   [EGO_SIZE[1] / 4, -0.6]]))).astype(np.int32)
    cv2.fillPoly(img, [nose], (40, 40, 200))
    if len(boxes):
        t_centre, t_yaw, t_vel = boxes_world_to_ego(ego_to_world, boxes.center, quat_to_yaw(boxes.rotation),
                                                    boxes.velocity)
        feet = _footprints(t_centre[:, :2], t_yaw, boxes.size)  # [N, 4, 2]
        for n in range(len(boxes)):
            colour = track_colour(boxes.ids[n])
            px = bev_pixels(layout, feet[n])
            _draw_polygon(img, px, colour, 2)
            mid = bev_pixels(layout, t_centre[n, :2])
            _draw_segment(img, mid, (px[0] + px[1]) / 2.0, colour, 2)  # heading: centre -> front edge
            tip = bev_pixels(layout, t_centre[n, :2] + t_vel[n])
            if np.linalg.norm(tip - mid) >= 3 and _inside(mid, side) and _inside(tip, side):
                cv2.arrowedLine(img, tuple(int(v) for v in np.round(mid)), tuple(int(v) for v in np.round(tip)),
                                colour, 1, cv2.LINE_AA, tipLength=0.25)
            if _inside(mid, side):
                _put_label(img, short_id(boxes.ids[n]), int(px[:, 0].max()) + 3, int(px[:, 1].min()), colour, 0.35)
    return img


def _frame_text(img: np.ndarray, lines: list) -> None:
    for i, text in enumerate(lines):
        cv2.putText(img, text, (6, 16 + 15 * i), FONT, 0.4, (225, 225, 225), 1, cv2.LINE_AA)


def render_frame(scene: Scene, frame: Frame, boxes: Iterable[Mapping], gt_boxes: Iterable[Box] | None = None,
                 layout: Layout | None = None) -> np.ndarray:
    """One video frame, uint8 [H, W, 3] BGR. boxes: the frame's submission boxes (world frame); gt_boxes:
    annotations to draw in grey in the BEV, or None."""
    layout = frame_layout(scene) if layout is None else layout
    tracks = tracks_to_draw(boxes)
    out = np.zeros((layout.height, layout.width, 3), dtype=np.uint8)
    points = box_points(tracks)  # [N, 10, 3]
    for cam, (x, y) in layout.tiles.items():
        out[y:y + layout.tile_height, x:x + layout.tile_width] = camera_tile(scene, frame, cam, layout, points, tracks)
    gt = None if gt_boxes is None else annotations_to_draw(gt_boxes)
    bev = draw_bev(layout, frame.ego_to_world, tracks, gt)
    index = next((i for i, f in enumerate(scene.frames) if f.token == frame.token), None)
    where = f"frame {frame.token}" if index is None else f"frame {index + 1}/{len(scene.frames)}"
    seconds = (frame.timestamp_us - scene.frames[0].timestamp_us) / 1e6
    text = [scene.name, f"{where}  t={seconds:.1f}s", f"{len(tracks)} tracks"]
    if gt is not None:
        text.append(f"{len(gt)} ground truth (grey)")
    _frame_text(bev, text)
    out[layout.bev_y:layout.bev_y + layout.bev_side, layout.bev_x:layout.bev_x + layout.bev_side] = bev
    return out


def render_video(scene: Scene, results: Mapping[str, list], out: str | Path, fps: float = 2.0, gt: bool = True,
                 frames: Iterable[int] | None = None, width: int = 1600,
                 on_frame: Callable[[], None] | None = None) -> Layout:
    """Write the frames (indices into scene.frames, all by default) as an mp4 (codec mp4v) to `out`,
    atomically. results: {token: submission boxes}, holding every rendered frame's token."""
    layout = frame_layout(scene, width)
    indices = range(len(scene.frames)) if frames is None else frames
    with atomic_path(out) as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (layout.width, layout.height))
        try:
            if not writer.isOpened():
                raise InputError(out, "--out", "OpenCV cannot open an mp4v video writer for this file")
            for i in indices:
                frame = scene.frames[i]
                gt_boxes = scene.annotations[frame.token] if gt and scene.annotations is not None else None
                writer.write(render_frame(scene, frame, results[frame.token], gt_boxes, layout))
                if on_frame is not None:
                    on_frame()
        finally:
            writer.release()
    return layout
