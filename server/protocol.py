"""The wire protocol: every Zenoh key expression and every msgpack schema, in one place.

Every process (backbone, heads, monitor, gateway, clients, load tests) imports this module
instead of spelling keys or field names itself. `docs/protocol.md` documents it with examples.

Conventions:
- Payloads are msgpack maps carrying ``"v": SCHEMA_VERSION``; unknown extra fields are ignored
  (so a newer sender can add fields), a missing or different ``v`` is rejected.
- Float arrays travel as little-endian float32 bytes, their shape given by sibling fields.
- Stage timestamps are ``time.time_ns()`` (CLOCK_REALTIME, ns since the epoch) read by the
  process that passes the stage; they are gathered in a ``stamps`` map that each stage copies
  forward and adds to. Differences between stamps are exact when both come from one machine;
  across machines they are only as good as the hosts' clock sync (see docs/protocol.md).
- Decoders raise :class:`ProtocolError` with a short machine-readable ``code`` and a reason a
  person can act on; the server publishes both on ``pact/<robot>/error``.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

SCHEMA_VERSION = 1
PREFIX = "pact"

# Robot ids are one key-expression chunk made of these characters, so they can never widen a
# key expression (no '*', '$', '/', '?', '#') and read the same in logs, URLs and metrics.
ROBOT_ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")

# Payload limits, checked before decoding. A 720-beam scan is ~3 kB; 4096 beams is ~16 kB.
MAX_SCAN_BYTES = 64 * 1024
MAX_CONTROL_BYTES = 4 * 1024
MAX_PREDICT_BYTES = 4 * 1024 * 1024
# A compressed camera frame: 224x224 RGB is ~10-30 kB as JPEG and at most ~150 kB as PNG.
MAX_IMAGE_BYTES = 1024 * 1024
# Declared width x height above this is rejected before any pixel is decoded (a small PNG can
# declare a huge canvas: a decompression bomb). The backbone's own check is the model's size.
MAX_IMAGE_PIXELS = 1024 * 1024
IMAGE_ENCODINGS = ("png", "jpeg")

HEAD_KINDS = ("policy", "odometry", "mapping")
# The bundle names the odometry head's graph "localization".
HEAD_GRAPHS = {"policy": "policy", "odometry": "localization", "mapping": "mapping"}
HEAD_OUTPUT_TOPICS = {"policy": "action", "odometry": "pose", "mapping": "map"}

# ----------------------------------------------------------------------------------------------
# Key expressions.

SCAN_SUBSCRIPTION = f"{PREFIX}/*/scan"
IMAGE_SUBSCRIPTION = f"{PREFIX}/*/image"  # what a backbone serving an rgb bundle subscribes to
EMBEDDING_SUBSCRIPTION = f"{PREFIX}/*/embedding"
CONTROL_SUBSCRIPTION = f"{PREFIX}/*/control"
ERROR_SUBSCRIPTION = f"{PREFIX}/*/error"
MONITOR_STATUS_KEY = f"{PREFIX}/monitor/status"
MONITOR_ALERT_KEY = f"{PREFIX}/monitor/alert"
# Queryables that /predict uses: the backbone answers a window, each head answers embeddings.
BACKBONE_PREDICT_KEY = f"{PREFIX}/service/backbone/predict"
BACKBONE_MODEL_KEY = f"{PREFIX}/service/backbone/model"  # replies the bundle manifest (msgpack map)
LIVELINESS_PREFIX = f"{PREFIX}/alive"

# Stage stamps: the names in a message's ``stamps`` map, in pipeline order. The robot stamps
# ``scan_sent``; the backbone adds the ``bb_*`` stamps; each head adds ``<head>_recv``,
# ``<head>_done`` and ``<head>_pub`` (:func:`head_stamp`). The monitor and the load test read them.
STAMP_SCAN_SENT = "scan_sent"
STAMP_BB_RECV = "bb_recv"  # the scan reached the backbone process
STAMP_BB_BATCH = "bb_batch"  # its micro-batch closed
STAMP_BB_TOKENIZED = "bb_tokenized"
STAMP_BB_TRUNK_START = "bb_trunk_start"
STAMP_BB_TRUNK = "bb_trunk"  # the trunk call returned
STAMP_BB_PUB = "bb_pub"
HEAD_STAMP_EVENTS = ("recv", "done", "pub")


def head_stamp(head: str, event: str) -> str:
    """``policy_recv``, ``odometry_done``, ``mapping_pub``...: a head's stamp for ``event``."""
    if head not in HEAD_KINDS or event not in HEAD_STAMP_EVENTS:
        raise ValueError(f"no stamp for head {head!r} event {event!r}")
    return f"{head}_{event}"


def robot_key(robot: str, topic: str) -> str:
    """``pact/<robot>/<topic>`` for a valid robot id (topic: scan, embedding, action, ...)."""
    check_robot_id(robot)
    return f"{PREFIX}/{robot}/{topic}"


def scan_key(robot: str) -> str:
    return robot_key(robot, "scan")


def image_key(robot: str) -> str:
    return robot_key(robot, "image")


def embedding_key(robot: str) -> str:
    return robot_key(robot, "embedding")


def output_key(robot: str, head: str) -> str:
    """Where a head's output for ``robot`` goes: action (policy), pose (odometry), map (mapping)."""
    return robot_key(robot, HEAD_OUTPUT_TOPICS[head])


def error_key(robot: str) -> str:
    """Error key for a robot id as it arrived, valid or not (it came as one legal key chunk)."""
    return f"{PREFIX}/{robot}/error"


def control_key(robot: str) -> str:
    return robot_key(robot, "control")


def output_subscription(head: str) -> str:
    """``pact/*/action`` etc.: every robot's outputs of one head kind."""
    return f"{PREFIX}/*/{HEAD_OUTPUT_TOPICS[head]}"


def head_predict_key(head: str) -> str:
    return f"{PREFIX}/service/head/{head}/predict"


def liveliness_key(role: str, instance: str) -> str:
    """Liveliness token of one process: ``pact/alive/backbone/<id>``, ``pact/alive/head/policy/<id>``..."""
    return f"{LIVELINESS_PREFIX}/{role}/{instance}"


def liveliness_selector(role: str) -> str:
    """Every live instance of a role (``backbone``, ``head/policy``, ``monitor``, ``gateway``)."""
    return f"{LIVELINESS_PREFIX}/{role}/*"


def robot_from_key(key: str) -> str:
    """The robot chunk of ``pact/<robot>/<topic>``; not validated (see :func:`check_robot_id`)."""
    parts = str(key).split("/")
    if len(parts) != 3 or parts[0] != PREFIX:
        raise ProtocolError("bad_key", f"expected {PREFIX}/<robot>/<topic>, got {key!r}")
    return parts[1]


def instance_from_liveliness_key(key: str) -> str:
    return str(key).rsplit("/", 1)[-1]


# ----------------------------------------------------------------------------------------------
# Errors and helpers.


class ProtocolError(ValueError):
    """A message that was rejected; ``code`` is stable (counters, tests), ``reason`` is for people."""

    def __init__(self, code: str, reason: str):
        super().__init__(f"{code}: {reason}")
        self.code = code
        self.reason = reason


def check_robot_id(robot: str) -> str:
    if not isinstance(robot, str) or not ROBOT_ID_PATTERN.fullmatch(robot):
        raise ProtocolError(
            "bad_robot_id", f"robot id {robot!r} must be 1-64 characters from A-Z a-z 0-9 _ - (one key chunk)"
        )
    return robot


def now_ns() -> int:
    """The one clock every stage stamp uses (CLOCK_REALTIME, ns)."""
    return time.time_ns()


def f32_bytes(values: Any) -> bytes:
    """Little-endian float32 bytes of an array-like (the wire form of every float array)."""
    return np.ascontiguousarray(values, dtype="<f4").tobytes()


def _pack(message: dict[str, Any]) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, **message}, use_bin_type=True)


def _unpack(payload: bytes, limit: int, what: str) -> dict[str, Any]:
    if len(payload) > limit:
        raise ProtocolError("too_large", f"{what} is {len(payload)} bytes, the limit is {limit}")
    try:
        message = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as err:  # msgpack raises several unrelated types for garbage input
        raise ProtocolError("garbage", f"{what} is not msgpack ({type(err).__name__}: {err})") from None
    if not isinstance(message, dict):
        raise ProtocolError("garbage", f"{what} must be a msgpack map, got {type(message).__name__}")
    version = message.get("v")
    if version != SCHEMA_VERSION:
        raise ProtocolError(
            "schema_version", f"{what} has schema version {version!r}; this end speaks {SCHEMA_VERSION}"
        )
    return message


def _field(message: dict[str, Any], name: str, kinds: type | tuple[type, ...], what: str) -> Any:
    if name not in message:
        raise ProtocolError("bad_field", f"{what} is missing field {name!r}")
    value = message[name]
    # bool is an int subclass; a boolean where a number belongs is a type error.
    if isinstance(value, bool) and bool not in (kinds if isinstance(kinds, tuple) else (kinds,)):
        raise ProtocolError("bad_field", f"{what} field {name!r} must be {_kind_names(kinds)}, got bool")
    if not isinstance(value, kinds):
        raise ProtocolError(
            "bad_field", f"{what} field {name!r} must be {_kind_names(kinds)}, got {type(value).__name__}"
        )
    return value


def _kind_names(kinds: type | tuple[type, ...]) -> str:
    kinds = kinds if isinstance(kinds, tuple) else (kinds,)
    return " or ".join(k.__name__ for k in kinds)


def _finite_float(message: dict[str, Any], name: str, what: str) -> float:
    value = float(_field(message, name, (int, float), what))
    if not np.isfinite(value):
        raise ProtocolError("bad_field", f"{what} field {name!r} must be finite, got {value}")
    return value


def _f32_array(message: dict[str, Any], name: str, shape: tuple[int, ...], what: str) -> np.ndarray:
    raw = _field(message, name, bytes, what)
    expected = math.prod(shape) * 4
    if len(raw) != expected:
        raise ProtocolError(
            "bad_shape", f"{what} field {name!r} has {len(raw)} bytes; shape {list(shape)} float32 needs {expected}"
        )
    return np.frombuffer(raw, dtype="<f4").reshape(shape)


def _pose(value: Any, name: str, what: str) -> tuple[float, float, float]:
    """A pose [x, y, theta] of three finite numbers."""
    if not (
        isinstance(value, list)
        and len(value) == 3
        and all(isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v) for v in value)
    ):
        raise ProtocolError("bad_field", f"{what} {name} must be 3 finite numbers [x, y, theta], got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _stamps(message: dict[str, Any], what: str) -> dict[str, int]:
    stamps = message.get("stamps", {})
    if not isinstance(stamps, dict) or not all(isinstance(k, str) and isinstance(v, int) for k, v in stamps.items()):
        raise ProtocolError("bad_field", f"{what} field 'stamps' must map stage names to int ns")
    return stamps


# ----------------------------------------------------------------------------------------------
# Scan: robot -> backbone on pact/<robot>/scan.


@dataclass
class Scan:
    """One LiDAR scan (ROS LaserScan fields) and the action applied after the previous scan.

    ``action`` is a_{t-1} for this scan s_t (zeros for a robot's first scan). ``stamp_ns`` is
    the sensor time (LaserScan header.stamp, the robot's clock); ``sent_ns`` is when the robot
    published it (its clock too) and is what end-to-end latency is measured from.

    ``reset_pose`` makes this scan the first of a new trajectory: the backbone starts a new
    window with it and odometry restarts at that pose. Carrying the reset inside the scan keeps
    it in order with the scans (a separate control message travels on another publisher, and
    Zenoh orders messages per publisher only).
    """

    seq: int
    stamp_ns: int
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray  # [num_beams] float32, REP 117: +inf no return, -inf too close, NaN invalid
    action: np.ndarray  # [action_dim] float32
    sent_ns: int = 0
    reset_pose: tuple[float, float, float] | None = None

    @property
    def num_beams(self) -> int:
        return int(self.ranges.shape[0])


def full_circle_scan(seq: int, ranges: np.ndarray, action: np.ndarray, range_max: float = 10.0) -> Scan:
    """A scan over [-pi, pi) with ``len(ranges)`` beams (the presets' geometry), stamped now."""
    ranges = np.asarray(ranges, np.float32)
    return Scan(
        seq=seq,
        stamp_ns=now_ns(),
        angle_min=-math.pi,
        angle_increment=2 * math.pi / ranges.shape[0],
        range_min=0.0,
        range_max=range_max,
        ranges=ranges,
        action=np.asarray(action, np.float32),
    )


def encode_scan(scan: Scan) -> bytes:
    return _pack(
        {
            "seq": int(scan.seq),
            "stamp_ns": int(scan.stamp_ns),
            "sent_ns": int(scan.sent_ns or now_ns()),
            "angle_min": float(scan.angle_min),
            "angle_increment": float(scan.angle_increment),
            "range_min": float(scan.range_min),
            "range_max": float(scan.range_max),
            "ranges": f32_bytes(scan.ranges),
            "action": f32_bytes(scan.action),
            **({"reset_pose": [float(v) for v in scan.reset_pose]} if scan.reset_pose is not None else {}),
        }
    )


def decode_scan(payload: bytes) -> Scan:
    """Schema-level checks only; :func:`check_scan_geometry` checks it against a model."""
    what = "scan"
    m = _unpack(payload, MAX_SCAN_BYTES, what)
    seq = _field(m, "seq", int, what)
    if seq < 0:
        raise ProtocolError("bad_field", f"scan field 'seq' must be >= 0, got {seq}")
    ranges_raw = _field(m, "ranges", bytes, what)
    action_raw = _field(m, "action", bytes, what)
    for name, raw in (("ranges", ranges_raw), ("action", action_raw)):
        if len(raw) % 4 or not raw:
            raise ProtocolError(
                "bad_shape", f"scan field {name!r} must be non-empty float32 bytes, got {len(raw)} bytes"
            )
    action = np.frombuffer(action_raw, dtype="<f4")
    if not np.all(np.isfinite(action)):
        raise ProtocolError(
            "bad_field", f"scan field 'action' must be finite (it feeds the model), got {action.tolist()}"
        )
    range_min = _finite_float(m, "range_min", what)
    range_max = _finite_float(m, "range_max", what)
    if not 0 <= range_min < range_max:
        raise ProtocolError("bad_field", f"scan needs 0 <= range_min < range_max, got {range_min}, {range_max}")
    return Scan(
        seq=seq,
        stamp_ns=_field(m, "stamp_ns", int, what),
        sent_ns=m.get("sent_ns", 0) if isinstance(m.get("sent_ns", 0), int) else 0,
        angle_min=_finite_float(m, "angle_min", what),
        angle_increment=_finite_float(m, "angle_increment", what),
        range_min=range_min,
        range_max=range_max,
        ranges=np.frombuffer(ranges_raw, dtype="<f4"),
        action=action,
        reset_pose=_pose(m["reset_pose"], "field 'reset_pose'", what) if m.get("reset_pose") is not None else None,
    )


def check_scan_geometry(scan: Scan, num_beams: int, angle_min: float, angle_increment: float, action_dim: int) -> None:
    """Reject a scan the model was not trained for (beam count, angles, action width).

    NaN and +-inf ranges are data (REP 117) and pass; the tokenizer masks them.
    """
    if scan.num_beams != num_beams:
        raise ProtocolError("beam_count", f"scan has {scan.num_beams} beams; the model expects {num_beams}")
    if abs(scan.angle_min - angle_min) > 1e-4 or abs(scan.angle_increment - angle_increment) > 1e-6:
        raise ProtocolError(
            "geometry",
            f"scan angle_min/angle_increment {scan.angle_min:.6f}/{scan.angle_increment:.8f} do not match the "
            f"model's {angle_min:.6f}/{angle_increment:.8f}",
        )
    if scan.action.shape[0] != action_dim:
        raise ProtocolError(
            "bad_shape", f"scan action has {scan.action.shape[0]} values; the model expects {action_dim}"
        )


# ----------------------------------------------------------------------------------------------
# Image: robot -> backbone on pact/<robot>/image (bundles whose observation is rgb).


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
    return _pack(_image_map(image))


def _image_map(image: Image) -> dict[str, Any]:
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
    return _image_fields(_unpack(payload, MAX_IMAGE_BYTES, "image"), "image")


def _image_fields(m: dict[str, Any], what: str) -> Image:
    seq = _field(m, "seq", int, what)
    if seq < 0:
        raise ProtocolError("bad_field", f"{what} field 'seq' must be >= 0, got {seq}")
    encoding = _field(m, "encoding", str, what)
    if encoding not in IMAGE_ENCODINGS:
        raise ProtocolError("bad_encoding", f"{what} encoding {encoding!r} is not one of {', '.join(IMAGE_ENCODINGS)}")
    width, height = _field(m, "width", int, what), _field(m, "height", int, what)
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
        stamp_ns=_field(m, "stamp_ns", int, what),
        encoding=encoding,
        width=width,
        height=height,
        data=_field(m, "data", bytes, what),
        action=action,
        sent_ns=sent if isinstance(sent, int) and not isinstance(sent, bool) else 0,
        reset_pose=_pose(m["reset_pose"], "field 'reset_pose'", what) if m.get("reset_pose") is not None else None,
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


# ----------------------------------------------------------------------------------------------
# Control: anyone -> backbone and heads on pact/<robot>/control.

CONTROL_OPS = ("reset",)


@dataclass
class Control:
    """``reset``: the backbone drops the robot's window (the next scan starts step 0) and the
    odometry head sets the robot's pose to ``pose`` (default 0, 0, 0).

    This is for tools that reset a robot from outside. A robot that publishes scans resets with
    :attr:`Scan.reset_pose` instead, which cannot overtake (or be overtaken by) its scans."""

    op: str
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)


def encode_control(control: Control) -> bytes:
    return _pack({"op": control.op, "pose": [float(p) for p in control.pose]})


def decode_control(payload: bytes) -> Control:
    what = "control"
    m = _unpack(payload, MAX_CONTROL_BYTES, what)
    op = _field(m, "op", str, what)
    if op not in CONTROL_OPS:
        raise ProtocolError("bad_field", f"control op {op!r} is not one of {', '.join(CONTROL_OPS)}")
    return Control(op=op, pose=_pose(m.get("pose", [0.0, 0.0, 0.0]), "pose", what))


# ----------------------------------------------------------------------------------------------
# Embedding: backbone -> heads on pact/<robot>/embedding (and the backbone's /predict reply).


@dataclass
class Embedding:
    """Trunk outputs for the newest steps of a robot's window.

    ``states[i]`` is X(s) and ``actions[i]`` is X(a) of step ``first_step + i``; there is one
    action fewer than states (the newest action slot is a placeholder). Normally the message
    covers the newest step and the one before it (what odometry needs); when the backbone
    caught up on several pending scans in one trunk call it covers all of them, so odometry
    integrates every step and policy/mapping use only the newest. ``seqs`` are the scans'
    sequence numbers. ``session`` identifies the window (a new id on reset, large gap, expiry or
    backbone restart). ``batch_size`` is how many robots shared the trunk call, ``skipped`` how
    many scans this message caught up on without their own trunk call, ``dropped`` how many of
    this robot's scans the backbone has dropped since it started (queue full, older than K).
    ``origin_pose`` is the pose the robot's reset scan set for this window (odometry starts the
    session there); None when the window began without one (first contact, gap, expiry).
    """

    robot: str
    seq: int
    stamp_ns: int
    session: int
    first_step: int
    seqs: list[int]
    states: np.ndarray  # [m, D]
    actions: np.ndarray  # [m - 1, D]
    batch_size: int = 1
    skipped: int = 0
    dropped: int = 0
    stamps: dict[str, int] = field(default_factory=dict)
    origin_pose: tuple[float, float, float] | None = None

    @property
    def step(self) -> int:
        """Index of the newest step inside the window (0..K-1)."""
        return self.first_step + self.states.shape[0] - 1


def encode_embedding(e: Embedding) -> bytes:
    return _pack(
        {
            "robot": e.robot,
            "seq": int(e.seq),
            "stamp_ns": int(e.stamp_ns),
            "session": int(e.session),
            "first_step": int(e.first_step),
            "seqs": [int(s) for s in e.seqs],
            "num_states": int(e.states.shape[0]),
            "dim": int(e.states.shape[1]),
            "states": f32_bytes(e.states),
            "actions": f32_bytes(e.actions),
            "batch_size": int(e.batch_size),
            "skipped": int(e.skipped),
            "dropped": int(e.dropped),
            "stamps": dict(e.stamps),
            **({"origin_pose": [float(v) for v in e.origin_pose]} if e.origin_pose is not None else {}),
        }
    )


def decode_embedding(payload: bytes) -> Embedding:
    what = "embedding"
    m = _unpack(payload, MAX_PREDICT_BYTES, what)
    num_states = _field(m, "num_states", int, what)
    dim = _field(m, "dim", int, what)
    if num_states < 1 or dim < 1:
        raise ProtocolError("bad_shape", f"embedding needs num_states >= 1 and dim >= 1, got {num_states}, {dim}")
    return Embedding(
        robot=_field(m, "robot", str, what),
        seq=_field(m, "seq", int, what),
        stamp_ns=_field(m, "stamp_ns", int, what),
        session=_field(m, "session", int, what),
        first_step=_field(m, "first_step", int, what),
        seqs=list(_field(m, "seqs", list, what)),
        states=_f32_array(m, "states", (num_states, dim), what),
        actions=_f32_array(m, "actions", (num_states - 1, dim), what),
        batch_size=m.get("batch_size", 1),
        skipped=m.get("skipped", 0),
        dropped=m.get("dropped", 0),
        stamps=_stamps(m, what),
        origin_pose=_pose(m["origin_pose"], "field 'origin_pose'", what) if m.get("origin_pose") is not None else None,
    )


# ----------------------------------------------------------------------------------------------
# Head outputs: pact/<robot>/action, pact/<robot>/pose, pact/<robot>/map.


@dataclass
class HeadOutput:
    """What every head output carries: which scan it answers and the stage stamps so far."""

    robot: str
    seq: int
    stamp_ns: int
    replica: str
    stamps: dict[str, int]


@dataclass
class ActionOut(HeadOutput):
    action: np.ndarray  # [action_dim] float32 (continuous: steering rad; discrete: logits)
    index: int | None = None  # discrete bundles: the chosen action (argmax of the logits)


@dataclass
class PoseOut(HeadOutput):
    """Integrated pose of the robot (x, y, theta in the odometry frame) and the last step's delta."""

    x: float
    y: float
    theta: float
    delta: tuple[float, float, float]
    steps: int  # how many deltas this message integrated (0 after a window restart)


@dataclass
class MapOut(HeadOutput):
    """Local occupancy, row-major like the mapping head's output; values 0..100 (percent, like
    nav_msgs/OccupancyGrid without unknown)."""

    occupancy: np.ndarray  # [size, size] uint8
    extent_m: float


def _head_fields(o: HeadOutput) -> dict[str, Any]:
    return {"robot": o.robot, "seq": int(o.seq), "stamp_ns": int(o.stamp_ns), "replica": o.replica, "stamps": o.stamps}


def _decode_head_fields(m: dict[str, Any], what: str) -> dict[str, Any]:
    return {
        "robot": _field(m, "robot", str, what),
        "seq": _field(m, "seq", int, what),
        "stamp_ns": _field(m, "stamp_ns", int, what),
        "replica": _field(m, "replica", str, what),
        "stamps": _stamps(m, what),
    }


def encode_action(o: ActionOut) -> bytes:
    index = {} if o.index is None else {"index": int(o.index)}
    return _pack({**_head_fields(o), "dim": int(o.action.shape[0]), "action": f32_bytes(o.action), **index})


def decode_action(payload: bytes) -> ActionOut:
    m = _unpack(payload, MAX_PREDICT_BYTES, "action")
    dim = _field(m, "dim", int, "action")
    index = _field(m, "index", int, "action") if m.get("index") is not None else None
    return ActionOut(**_decode_head_fields(m, "action"), action=_f32_array(m, "action", (dim,), "action"), index=index)


def encode_pose(o: PoseOut) -> bytes:
    return _pack(
        {
            **_head_fields(o),
            "x": float(o.x),
            "y": float(o.y),
            "theta": float(o.theta),
            "delta": [float(d) for d in o.delta],
            "steps": int(o.steps),
        }
    )


def decode_pose(payload: bytes) -> PoseOut:
    what = "pose"
    m = _unpack(payload, MAX_PREDICT_BYTES, what)
    return PoseOut(
        **_decode_head_fields(m, what),
        x=float(_field(m, "x", (int, float), what)),
        y=float(_field(m, "y", (int, float), what)),
        theta=float(_field(m, "theta", (int, float), what)),
        delta=tuple(float(d) for d in _field(m, "delta", list, what)),
        steps=_field(m, "steps", int, what),
    )


def encode_map(o: MapOut) -> bytes:
    occupancy = np.ascontiguousarray(o.occupancy, dtype=np.uint8)
    return _pack(
        {
            **_head_fields(o),
            "size": int(occupancy.shape[0]),
            "extent_m": float(o.extent_m),
            "occupancy": occupancy.tobytes(),
        }
    )


def decode_map(payload: bytes) -> MapOut:
    what = "map"
    m = _unpack(payload, MAX_PREDICT_BYTES, what)
    size = _field(m, "size", int, what)
    raw = _field(m, "occupancy", bytes, what)
    if len(raw) != size * size:
        raise ProtocolError("bad_shape", f"map occupancy has {len(raw)} bytes; size {size} needs {size * size}")
    return MapOut(
        **_decode_head_fields(m, what),
        occupancy=np.frombuffer(raw, dtype=np.uint8).reshape(size, size),
        extent_m=float(_field(m, "extent_m", (int, float), what)),
    )


DECODERS = {"policy": decode_action, "odometry": decode_pose, "mapping": decode_map}


# ----------------------------------------------------------------------------------------------
# Error: pact/<robot>/error.


@dataclass
class ErrorMsg:
    robot: str
    code: str
    reason: str
    source: str  # which process rejected it: backbone, head/policy, ...
    seq: int | None = None
    stamp_ns: int = 0


def encode_error(e: ErrorMsg) -> bytes:
    return _pack(
        {
            "robot": e.robot,
            "code": e.code,
            "reason": e.reason,
            "source": e.source,
            "seq": e.seq,
            "stamp_ns": int(e.stamp_ns or now_ns()),
        }
    )


def decode_error(payload: bytes) -> ErrorMsg:
    what = "error"
    m = _unpack(payload, MAX_CONTROL_BYTES, what)
    seq = m.get("seq")
    return ErrorMsg(
        robot=_field(m, "robot", str, what),
        code=_field(m, "code", str, what),
        reason=_field(m, "reason", str, what),
        source=_field(m, "source", str, what),
        seq=seq if isinstance(seq, int) else None,
        stamp_ns=_field(m, "stamp_ns", int, what),
    )


# ----------------------------------------------------------------------------------------------
# Predict: gateway -> backbone queryable (a whole window, no session).


@dataclass
class PredictRequest:
    """A window of T <= K steps, oldest first, in the scan message's convention:
    ``actions[t]`` is the action applied after scan t-1 (row 0 is ignored)."""

    ranges: np.ndarray  # [T, num_beams]
    actions: np.ndarray  # [T, action_dim]


def encode_predict_request(r: PredictRequest) -> bytes:
    ranges = np.asarray(r.ranges, dtype=np.float32)
    actions = np.asarray(r.actions, dtype=np.float32)
    return _pack(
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
    m = _unpack(payload, MAX_PREDICT_BYTES, what)
    steps = _field(m, "steps", int, what)
    num_beams = _field(m, "num_beams", int, what)
    action_dim = _field(m, "action_dim", int, what)
    if min(steps, num_beams, action_dim) < 1:
        raise ProtocolError("bad_shape", "predict request needs steps, num_beams and action_dim >= 1")
    actions = _f32_array(m, "actions", (steps, action_dim), what)
    if not np.all(np.isfinite(actions[1:])):
        raise ProtocolError("bad_field", "predict request actions must be finite")
    return PredictRequest(ranges=_f32_array(m, "ranges", (steps, num_beams), what), actions=actions)


@dataclass
class ImagePredictRequest:
    """A window of T <= K camera frames, oldest first, in the image message's convention:
    ``frames[t].action`` is the index applied after frame t-1 (frame 0's is ignored)."""

    frames: list[Image]


def encode_image_predict_request(r: ImagePredictRequest) -> bytes:
    return _pack({"steps": len(r.frames), "frames": [_image_map(frame) for frame in r.frames]})


def decode_image_predict_request(payload: bytes) -> ImagePredictRequest:
    """Schema checks of every frame (as :func:`decode_image`); an action index is needed from frame 1 on."""
    what = "predict request"
    m = _unpack(payload, MAX_PREDICT_BYTES, what)
    frames = _field(m, "frames", list, what)
    if not frames or _field(m, "steps", int, what) != len(frames):
        raise ProtocolError("bad_shape", f"{what} needs steps >= 1 equal to the number of frames")
    if not all(isinstance(frame, dict) for frame in frames):
        raise ProtocolError("bad_field", f"{what} frames must be maps")
    decoded = [_image_fields(frame, f"predict frame {t}") for t, frame in enumerate(frames)]
    if any(frame.action is None for frame in decoded[1:]):
        raise ProtocolError(
            "bad_field", f"{what}: every frame after the first needs the action index applied before it"
        )
    return ImagePredictRequest(decoded)


def encode_reply_error(code: str, reason: str) -> bytes:
    """Body of a queryable's error reply (``query.reply_err``)."""
    return _pack({"code": code, "reason": reason})


def decode_reply_error(payload: bytes) -> ProtocolError:
    try:
        m = _unpack(payload, MAX_CONTROL_BYTES, "reply error")
        return ProtocolError(str(m.get("code", "error")), str(m.get("reason", "")))
    except ProtocolError as err:
        return err


# ----------------------------------------------------------------------------------------------
# Monitor status: pact/monitor/status (and alerts on pact/monitor/alert), plain msgpack maps.
#
# status = {"v", "sent_ns", "budget_ms", "window_s", "robots": {robot: {"rate_hz", "scans",
#           "steps", "drops", "misses", "errors", "stages": {stage: {"p50", "p95", "p99", "n"}}}},
#           "batch": {"mean", "max", "n"}, "alerts": [alert...]}
# alert  = {"v", "robot", "kind": "p99_over_budget"|"rate_low", "value", "limit", "message", "sent_ns"}


def encode_status(status: dict[str, Any]) -> bytes:
    return _pack(status)


def decode_status(payload: bytes) -> dict[str, Any]:
    return _unpack(payload, MAX_PREDICT_BYTES, "monitor status")
