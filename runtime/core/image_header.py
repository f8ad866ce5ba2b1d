"""Image files before decoding: the format and size from the header alone (JPEG and PNG, by their bytes, whatever
the name says), and the capture of what the C decoders print on stderr, so an error stays one line."""

from __future__ import annotations

import contextlib
import os
import struct
import sys
import tempfile
import zlib

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SIGNATURE = b"\xff\xd8\xff"
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}  # frame headers


class ImageHeaderError(ValueError):
    """An image whose header is not that of a JPEG or PNG, or is corrupt."""


def image_header(read) -> tuple[str, int, int]:
    """("JPEG" | "PNG", width, height) from the header alone, whatever the file name says; read(offset, n)
    returns up to n bytes. The JPEG walk accepts only well-formed segments (no bytes between them), so its
    first frame header is also the one libjpeg decodes."""
    head = read(0, 33)
    if head.startswith(PNG_SIGNATURE):
        if len(head) < 33:
            raise ImageHeaderError("PNG file cut short in its header")
        length, chunk, width, height = struct.unpack(">I4sII", head[8:24])
        if length != 13 or chunk != b"IHDR" or zlib.crc32(head[12:29]) != struct.unpack(">I", head[29:33])[0]:
            raise ImageHeaderError("corrupt PNG header (no valid IHDR chunk first)")
        if not (0 < width < 2 ** 31 and 0 < height < 2 ** 31):
            raise ImageHeaderError(f"corrupt PNG header (size {width}x{height})")
        return "PNG", width, height
    if head.startswith(JPEG_SIGNATURE):
        pos = 2
        while True:
            marker = read(pos, 4)
            if len(marker) < 4:
                raise ImageHeaderError("JPEG file cut short before its frame header")
            if marker[0] != 0xFF:
                raise ImageHeaderError(f"corrupt JPEG header (no marker at byte {pos})")
            if marker[1] == 0xFF:  # a fill byte before the marker
                pos += 1
                continue
            if marker[1] in (0x00, 0x01, 0xD8, 0xD9, 0xDA) or 0xD0 <= marker[1] <= 0xD7:
                raise ImageHeaderError(f"corrupt JPEG header (marker {marker[1]:#04x} before the frame header)")
            (length,) = struct.unpack(">H", marker[2:])
            if length < 2:
                raise ImageHeaderError(f"corrupt JPEG header (segment length {length} at byte {pos})")
            if marker[1] in _JPEG_SOF:
                sof = read(pos + 4, 5)
                if len(sof) < 5 or length < 8:
                    raise ImageHeaderError("JPEG file cut short in its frame header")
                _, height, width = struct.unpack(">BHH", sof)
                if width == 0 or height == 0:
                    raise ImageHeaderError(f"JPEG frame header declares {width}x{height} (a DNL height is "
                                           "not supported)")
                return "JPEG", width, height
            pos += 2 + length
    raise ImageHeaderError(f"not a JPEG or PNG image (the file starts with {head[:8].hex(' ') or 'nothing'})")


class _Captured:
    def __init__(self):
        self._text = ""

    def text(self) -> str:
        return self._text


@contextlib.contextmanager
def captured_stderr():
    """Capture what C code writes to file descriptor 2 meanwhile (libpng and libjpeg print there directly).
    Where fd 2 cannot be duplicated (closed), nothing is captured."""
    captured = _Captured()
    try:
        saved = os.dup(2)
    except OSError:
        yield captured
        return
    sys.stderr.flush()
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield captured
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            captured._text = tmp.read(1 << 16).decode("utf-8", "replace")
