"""A scene's camera images: the header checked before anything is decoded, then the decode, refused
in one line when corrupt."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from runtime.core.errors import InputError
from runtime.core.fields import printable
from runtime.core.image_header import ImageHeaderError, captured_stderr, image_header
from runtime.core.regular_files import open_regular_file, read_regular_file
from runtime.scenes.scene import Camera, Frame, Scene

# The stored pixel grid is what the intrinsics describe, and what the header declares: an EXIF rotation
# would make the decoded size differ from both.
_IMREAD_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
# libjpeg's DCT scaling: a JPEG decoded straight to half its size (about half the cost of a full decode).
_IMREAD_HALF_FLAGS = cv2.IMREAD_REDUCED_COLOR_2 | cv2.IMREAD_IGNORE_ORIENTATION


def check_image_file(path: Path, field: str, camera: Camera) -> None:
    """Read only the image's header: the format by its magic bytes and the size, against the declared one."""
    with open_regular_file(path, field) as fh:
        def read(offset: int, n: int) -> bytes:
            fh.seek(offset)
            return fh.read(n)
        try:
            check_header(path, field, read, camera)
        except OSError as e:
            raise InputError(path, field, f"cannot read image: {e.strerror}") from None


def check_header(path: Path, field: str, read, camera: Camera) -> str:
    """-> "JPEG" or "PNG"; refuses another format, a corrupt header, or a size other than the declared one."""
    try:
        kind, width, height = image_header(read)
    except ImageHeaderError as e:
        raise InputError(path, field, str(e)) from None
    if (width, height) != (camera.width, camera.height):
        raise InputError(path, field, f"image is {width}x{height}, scene.json declares {camera.width}x{camera.height}")
    return kind


def _read_checked(scene: Scene, frame: Frame, cam: str) -> tuple[Path, str, bytes, str]:
    """-> (path, field, file bytes, "JPEG" | "PNG"), the header checked (format and the declared size)."""
    path = scene.image_path(frame, cam)
    field = scene.image_field(frame, cam)
    data = read_regular_file(path, field)
    return path, field, data, check_header(path, field, lambda offset, n: data[offset:offset + n],
                                           scene.cameras[cam])


def _decode(data: bytes, half: bool) -> np.ndarray | None:
    return cv2.imdecode(np.frombuffer(data, dtype=np.uint8), _IMREAD_HALF_FLAGS if half else _IMREAD_FLAGS)


def _decoded_size(camera: Camera, half: bool) -> tuple[int, int]:
    """(height, width) of the decode: the declared size, or half of it (rounded up, as libjpeg scales)."""
    if half:
        return (camera.height + 1) // 2, (camera.width + 1) // 2
    return camera.height, camera.width


def decode_image_unchecked(scene: Scene, frame: Frame, cam: str, half: bool = False) -> np.ndarray | None:
    """load_image without its stderr capture, for a caller that holds one around several decodes: the header is
    checked the same way (an InputError), but a decode that fails or disagrees with the header gives None, and
    the decoder's own complaints are left on stderr for the caller to judge (then redo it with load_image)."""
    _, _, data, kind = _read_checked(scene, frame, cam)
    half = half and kind == "JPEG"
    img = _decode(data, half)
    return None if img is None or img.shape[:2] != _decoded_size(scene.cameras[cam], half) else img


def load_image(scene: Scene, frame: Frame, cam: str, half: bool = False) -> np.ndarray:
    """Decode one camera image as uint8 [H, W, 3] BGR. Its header is checked first (JPEG or PNG, the declared
    size), so nothing larger than the declared size is ever decoded; corrupt data is refused in one line.
    half: a JPEG is decoded by libjpeg's DCT scaling straight to half its size (rounded up); a PNG, which has
    no such decode, at full size, so the caller resizes what it gets."""
    path, field, data, kind = _read_checked(scene, frame, cam)
    c = scene.cameras[cam]
    half = half and kind == "JPEG"
    # libpng and libjpeg print their own complaints on stderr; they belong in our one line instead.
    with captured_stderr() as messages:
        img = _decode(data, half)
    lines = [printable(line.strip())[:200] for line in messages.text().splitlines() if line.strip()]
    # libpng's and libjpeg's own words rather than OpenCV's "[ WARN:0@...]" around them
    complaint = next((line for line in lines if not line.startswith("[")), lines[0] if lines else "")
    if img is None:
        raise InputError(path, field, f"image data does not decode ({complaint or 'corrupt ' + kind})")
    if kind == "JPEG" and ("Corrupt JPEG data" in complaint or "Premature end" in complaint):
        # libjpeg decodes on past damaged data, filling in grey, and only warns.
        raise InputError(path, field, f"image data is corrupt ({complaint})")
    if img.shape[:2] != _decoded_size(c, half):  # the header said otherwise: a decoder disagreeing with it
        raise InputError(path, field, f"image decodes to {img.shape[1]}x{img.shape[0]}{' at half size' if half else ''}"
                                      f", its header and scene.json say {c.width}x{c.height}")
    return img
