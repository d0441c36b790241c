"""Predict: gateway -> backbone and head queryables (a whole window, no session), and reply errors."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from server.protocol.codec import (
    MAX_CONTROL_BYTES,
    MAX_PREDICT_BYTES,
    ProtocolError,
    f32_array,
    f32_bytes,
    get_field,
    pack,
    unpack,
)
from server.protocol.image import Image, image_from_map, image_map


@dataclass
class PredictRequest:
    """A window of T <= K steps, oldest first, in the scan message's convention:
    ``actions[t]`` is the action applied after scan t-1 (row 0 is ignored). A row of NaN is a
    step that sent no command (a scan's empty ``action``); ``action_dim`` 0, a window that sent none."""

    ranges: np.ndarray  # [T, num_beams]
    actions: np.ndarray  # [T, action_dim]


def encode_predict_request(r: PredictRequest) -> bytes:
    ranges = np.asarray(r.ranges, dtype=np.float32)
    actions = np.asarray(r.actions, dtype=np.float32)
    return pack(
        {
            "steps": int(ranges.shape[0]),
            "num_beams": int(ranges.shape[1]),
            "action_dim": int(actions.shape[1]),
            "ranges": f32_bytes(ranges),
            "actions": f32_bytes(actions),
        }
    )


def decode_predict_request(payload: bytes) -> PredictRequest:
    what = "predict request"
    m = unpack(payload, MAX_PREDICT_BYTES, what)
    steps = get_field(m, "steps", int, what)
    num_beams = get_field(m, "num_beams", int, what)
    action_dim = get_field(m, "action_dim", int, what)
    if min(steps, num_beams) < 1 or action_dim < 0:
        raise ProtocolError("bad_shape", "predict request needs steps, num_beams >= 1 and action_dim >= 0")
    actions = f32_array(m, "actions", (steps, action_dim), what)
    sent = actions[1:]
    if not np.all(np.isfinite(sent) | np.isnan(sent).all(axis=1, keepdims=True)):
        raise ProtocolError("bad_field", "predict request actions must be finite, or a whole row NaN for none sent")
    return PredictRequest(ranges=f32_array(m, "ranges", (steps, num_beams), what), actions=actions)


@dataclass
class ImagePredictRequest:
    """A window of T <= K camera frames, oldest first, in the image message's convention:
    ``frames[t].action`` is the index applied after frame t-1 (frame 0's is ignored)."""

    frames: list[Image]


def encode_image_predict_request(r: ImagePredictRequest) -> bytes:
    return pack({"steps": len(r.frames), "frames": [image_map(frame) for frame in r.frames]})


def decode_image_predict_request(payload: bytes) -> ImagePredictRequest:
    """Schema checks of every frame (as :func:`decode_image`); an action index is needed from frame 1 on."""
    what = "predict request"
    m = unpack(payload, MAX_PREDICT_BYTES, what)
    frames = get_field(m, "frames", list, what)
    if not frames or get_field(m, "steps", int, what) != len(frames):
        raise ProtocolError("bad_shape", f"{what} needs steps >= 1 equal to the number of frames")
    if not all(isinstance(frame, dict) for frame in frames):
        raise ProtocolError("bad_field", f"{what} frames must be maps")
    decoded = [image_from_map(frame, f"predict frame {t}") for t, frame in enumerate(frames)]
    if any(frame.action is None for frame in decoded[1:]):
        raise ProtocolError(
            "bad_field", f"{what}: every frame after the first needs the action index applied before it"
        )
    return ImagePredictRequest(decoded)


def encode_reply_error(code: str, reason: str) -> bytes:
    """Body of a queryable's error reply (``query.reply_err``)."""
    return pack({"code": code, "reason": reason})


def decode_reply_error(payload: bytes) -> ProtocolError | None:
    """A server's error reply (``code``, ``reason``), or None when the payload is not one: Zenoh's
    own error replies (``Timeout`` when a queryable holds a query past the timeout) are not
    msgpack maps, and mean the server did not answer."""
    try:
        m = unpack(payload, MAX_CONTROL_BYTES, "reply error")
    except ProtocolError:
        return None
    return ProtocolError(str(m.get("code", "error")), str(m.get("reason", "")))
