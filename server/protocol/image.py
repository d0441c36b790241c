"""Image: robot -> backbone on ``pact/<robot>/image`` (bundles whose observation is rgb)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from server.protocol.codec import MAX_IMAGE_BYTES, MAX_IMAGE_PIXELS, ProtocolError, get_field, pack, pose_field, unpack
from server.protocol.keys import now_ns

IMAGE_ENCODINGS = ("png", "jpeg")


@dataclass
class Image:
    """One compressed camera frame (uint8 RGB) and the discrete action applied after the previous one.

    ``action`` is the index of a_{t-1} (None on a trajectory's first frame); ``stamp_ns`` is the
    capture time and ``sent_ns`` the publish time (robot clock), as in :class:`Scan`, and so is
    ``reset_pose``. ``width`` and ``height`` are what the sender encoded; the backbone checks
    them, and the decoded header, against the model's image size before decoding any pixel.
    """

    seq: int
    stamp_ns: int
    encoding: str  # one of IMAGE_ENCODINGS
    width: int
    height: int
    data: bytes
    action: int | None = None
    sent_ns: int = 0
    reset_pose: tuple[float, float, float] | None = None


def compress_pixels(pixels: np.ndarray, encoding: str = "jpeg", quality: int = 90) -> bytes:
    """PNG (lossless) or JPEG bytes of uint8 RGB pixels [H, W, 3]: what a robot puts in ``data``."""
    import io

    from PIL import Image as PILImage

    if encoding not in IMAGE_ENCODINGS:
        raise ValueError(f"encoding must be one of {', '.join(IMAGE_ENCODINGS)}, got {encoding!r}")
    pixels = np.asarray(pixels)
    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] != 3:
        raise ValueError(f"pixels must be uint8 [H, W, 3], got {pixels.dtype} {list(pixels.shape)}")
    out = io.BytesIO()
    options = {"quality": quality} if encoding == "jpeg" else {"compress_level": 1}  # fastest deflate level
    PILImage.fromarray(pixels, "RGB").save(out, format=encoding.upper(), **options)
    return out.getvalue()


def image_message(
    seq: int,
    pixels: np.ndarray,
    action: int | None,
    encoding: str = "jpeg",
    quality: int = 90,
    reset_pose: tuple[float, float, float] | None = None,
) -> Image:
    """An :class:`Image` of uint8 RGB ``pixels`` [H, W, 3], compressed and stamped now."""
    data = compress_pixels(pixels, encoding, quality)
    height, width = np.asarray(pixels).shape[:2]
    return Image(seq, now_ns(), encoding, int(width), int(height), data, action, reset_pose=reset_pose)


def encode_image(image: Image) -> bytes:
    return pack(image_map(image))


def image_map(image: Image) -> dict[str, Any]:
    return {
        "seq": int(image.seq),
        "stamp_ns": int(image.stamp_ns),
        "sent_ns": int(image.sent_ns or now_ns()),
        "encoding": image.encoding,
        "width": int(image.width),
        "height": int(image.height),
        "data": bytes(image.data),
        "action": None if image.action is None else int(image.action),
        **({"reset_pose": [float(v) for v in image.reset_pose]} if image.reset_pose is not None else {}),
    }


def decode_image(payload: bytes) -> Image:
    """Schema-level checks only (no pixel is decoded here); :func:`decode_pixels` decodes."""
    return image_from_map(unpack(payload, MAX_IMAGE_BYTES, "image"), "image")


def image_from_map(m: dict[str, Any], what: str) -> Image:
    seq = get_field(m, "seq", int, what)
    if seq < 0:
        raise ProtocolError("bad_field", f"{what} field 'seq' must be >= 0, got {seq}")
    encoding = get_field(m, "encoding", str, what)
    if encoding not in IMAGE_ENCODINGS:
        raise ProtocolError("bad_encoding", f"{what} encoding {encoding!r} is not one of {', '.join(IMAGE_ENCODINGS)}")
    width, height = get_field(m, "width", int, what), get_field(m, "height", int, what)
    if width < 1 or height < 1:
        raise ProtocolError("image_size", f"{what} width and height must be >= 1, got {width}x{height}")
    if width * height > MAX_IMAGE_PIXELS:
        raise ProtocolError("too_large", f"{what} is {width}x{height}; the limit is {MAX_IMAGE_PIXELS} pixels")
    action = m.get("action")
    if action is not None and (isinstance(action, bool) or not isinstance(action, int) or action < 0):
        raise ProtocolError("bad_field", f"{what} field 'action' must be an action index >= 0 or nil, got {action!r}")
    sent = m.get("sent_ns", 0)
    return Image(
        seq=seq,
        stamp_ns=get_field(m, "stamp_ns", int, what),
        encoding=encoding,
        width=width,
        height=height,
        data=get_field(m, "data", bytes, what),
        action=action,
        sent_ns=sent if isinstance(sent, int) and not isinstance(sent, bool) else 0,
        reset_pose=pose_field(m["reset_pose"], "field 'reset_pose'", what) if m.get("reset_pose") is not None else None,
    )


def decode_pixels(image: Image, height: int, width: int) -> np.ndarray:
    """The frame as uint8 RGB [height, width, 3], or ProtocolError: ``image_size`` when the
    declared or encoded size is not the model's (checked from the header, before the pixels are
    decompressed, so a bomb never expands), ``undecodable`` when the bytes are not a whole
    8-bit RGB image in the declared encoding."""
    import io

    from PIL import Image as PILImage

    if (image.height, image.width) != (height, width):
        raise ProtocolError(
            "image_size", f"image is {image.width}x{image.height}; the model takes {width}x{height} (width x height)"
        )
    try:
        frame = PILImage.open(io.BytesIO(image.data), formats=[image.encoding.upper()])
    except Exception as err:  # PIL raises UnidentifiedImageError, OSError, SyntaxError...
        raise ProtocolError(
            "undecodable", f"image data is not {image.encoding} ({type(err).__name__}: {err})"
        ) from None
    with frame:
        if frame.size != (width, height):
            raise ProtocolError(
                "image_size", f"the {image.encoding} data is {frame.size[0]}x{frame.size[1]}; declared {width}x{height}"
            )
        if frame.mode != "RGB":
            raise ProtocolError("undecodable", f"image is mode {frame.mode}; the model takes 8-bit RGB")
        try:
            frame.load()
        except Exception as err:  # truncated or corrupt data
            raise ProtocolError(
                "undecodable", f"image data does not decode as {image.encoding} ({type(err).__name__}: {err})"
            ) from None
        return np.asarray(frame, dtype=np.uint8)
