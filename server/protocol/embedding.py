"""Embedding: backbone -> heads on ``pact/<robot>/embedding`` (and the backbone's /predict reply)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.protocol.codec import (
    MAX_PREDICT_BYTES,
    ProtocolError,
    f32_array,
    f32_bytes,
    get_field,
    pack,
    pose_field,
    stamps_field,
    unpack,
)
from server.protocol.keys import check_robot_id

# The rejection code of an embedding whose trunk is not the head's (counted, never computed).
TRUNK_MISMATCH = "trunk_mismatch"
# ... and of one without the scans that the head's graph reads (``Embedding.scans``).
MISSING_SCAN = "missing_scan"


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
    ``backbone`` is the instance id of the backbone that sent it ("" in a /predict answer):
    with several backbones, which one serves the robot. ``trunk`` names the tokenizer and trunk
    that computed it (``export.bundle.trunk_id``): a head computes only on its own bundle's.
    ``scans`` are the covered steps' scans in the model's beam layout, one per state, sent only by
    a backbone whose bundle's heads read them (``mapping_reads_scan``: the newest;
    ``odometry_registers_scans``: each with the one before); None otherwise.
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
    backbone: str = ""
    trunk: str = ""
    scans: np.ndarray | None = None  # [m, num_beams] float32

    @property
    def step(self) -> int:
        """Index of the newest step inside the window (0..K-1)."""
        return self.first_step + self.states.shape[0] - 1


def _header(e: Embedding) -> dict[str, Any]:
    """Every field of ``e`` but its arrays (one robot's entry of a batch)."""
    return {
        "robot": e.robot,
        "seq": int(e.seq),
        "stamp_ns": int(e.stamp_ns),
        "session": int(e.session),
        "first_step": int(e.first_step),
        "seqs": [int(s) for s in e.seqs],
        "num_states": int(e.states.shape[0]),
        "batch_size": int(e.batch_size),
        "skipped": int(e.skipped),
        "dropped": int(e.dropped),
        "stamps": dict(e.stamps),
        **({"backbone": e.backbone} if e.backbone else {}),
        **({"trunk": e.trunk} if e.trunk else {}),
        **({"origin_pose": [float(v) for v in e.origin_pose]} if e.origin_pose is not None else {}),
    }


def _from_header(m: dict[str, Any], states: np.ndarray, actions: np.ndarray, what: str) -> Embedding:
    return Embedding(
        robot=get_field(m, "robot", str, what),
        seq=get_field(m, "seq", int, what),
        stamp_ns=get_field(m, "stamp_ns", int, what),
        session=get_field(m, "session", int, what),
        first_step=get_field(m, "first_step", int, what),
        seqs=list(get_field(m, "seqs", list, what)),
        states=states,
        actions=actions,
        batch_size=m.get("batch_size", 1),
        skipped=m.get("skipped", 0),
        dropped=m.get("dropped", 0),
        stamps=stamps_field(m, what),
        backbone=str(m.get("backbone", "")),
        trunk=str(m.get("trunk", "")),
        origin_pose=pose_field(m["origin_pose"], "field 'origin_pose'", what)
        if m.get("origin_pose") is not None
        else None,
    )


def _num_states(m: dict[str, Any], what: str) -> int:
    num_states = get_field(m, "num_states", int, what)
    if num_states < 1:
        raise ProtocolError("bad_shape", f"{what} needs num_states >= 1, got {num_states}")
    return num_states


def _dim(m: dict[str, Any], what: str) -> int:
    dim = get_field(m, "dim", int, what)
    if dim < 1:
        raise ProtocolError("bad_shape", f"{what} needs dim >= 1, got {dim}")
    return dim


def _scan_fields(embeddings: list[Embedding], what: str) -> dict[str, Any]:
    """The messages' scans as one float32 block ``scans`` [states, beams], aligned with the
    states block (all messages or none carry them)."""
    scans = [e.scans for e in embeddings]
    if all(s is None for s in scans):
        return {}
    if any(s is None for s in scans):
        raise ValueError(f"{what}: some embeddings carry scans and some do not")
    block = np.concatenate(scans)
    if len(block) != sum(len(e.states) for e in embeddings):
        raise ValueError(f"{what}: {len(block)} scans for {sum(len(e.states) for e in embeddings)} states")
    return {"scan_beams": int(block.shape[1]), "scans": f32_bytes(block)}


def _scans(m: dict[str, Any], counts: list[int], what: str) -> list[np.ndarray | None]:
    """Each message's scans [count, beams] from the ``scans`` block, or Nones where there is none."""
    if "scans" not in m:
        return [None] * len(counts)
    beams = get_field(m, "scan_beams", int, what)
    if beams < 1:
        raise ProtocolError("bad_shape", f"{what} needs scan_beams >= 1, got {beams}")
    block = f32_array(m, "scans", (sum(counts), beams), what)
    ends = np.cumsum(counts)
    return [block[end - n : end] for n, end in zip(counts, ends, strict=True)]


def encode_embedding(e: Embedding) -> bytes:
    arrays = {"dim": int(e.states.shape[1]), "states": f32_bytes(e.states), "actions": f32_bytes(e.actions)}
    return pack({**_header(e), **arrays, **_scan_fields([e], "embedding")})


def decode_embedding(payload: bytes) -> Embedding:
    what = "embedding"
    m = unpack(payload, MAX_PREDICT_BYTES, what)
    num_states, dim = _num_states(m, what), _dim(m, what)
    states = f32_array(m, "states", (num_states, dim), what)
    actions = f32_array(m, "actions", (num_states - 1, dim), what)
    e = _from_header(m, states, actions, what)
    e.scans = _scans(m, [num_states], what)[0]
    return e


def encode_embedding_batch(embeddings: list[Embedding]) -> bytes:
    """One trunk call's embeddings as one message: the robots' fields in ``robots``, their
    states and actions each as one float32 block in the robots' order (what the heads take), and
    their scans as a third block where the backbone sends them."""
    dim = int(embeddings[0].states.shape[1])
    return pack(
        {
            "robots": [_header(e) for e in embeddings],
            "dim": dim,
            "states": f32_bytes(np.concatenate([e.states for e in embeddings])),
            "actions": f32_bytes(np.concatenate([e.actions for e in embeddings]).reshape(-1, dim)),
            **_scan_fields(embeddings, "embedding batch"),
        }
    )


def decode_embedding_batch(payload: bytes) -> list[Embedding]:
    """The embeddings of :func:`encode_embedding_batch`; each robot's arrays are views of the blocks."""
    what = "embedding batch"
    m = unpack(payload, MAX_PREDICT_BYTES, what)
    headers, dim = get_field(m, "robots", list, what), _dim(m, what)
    if not headers or not all(isinstance(h, dict) for h in headers):
        raise ProtocolError("bad_field", f"{what} field 'robots' must be a non-empty list of maps")
    counts = [_num_states(h, what) for h in headers]
    states = f32_array(m, "states", (sum(counts), dim), what)
    actions = f32_array(m, "actions", (sum(counts) - len(counts), dim), what)
    scans = _scans(m, counts, what)
    out, s, a = [], 0, 0
    for h, n, scan in zip(headers, counts, scans, strict=True):
        out.append(_from_header(h, states[s : s + n], actions[a : a + n - 1], what))
        out[-1].scans = scan
        check_robot_id(out[-1].robot)  # it names the keys a head publishes this robot's outputs on
        s, a = s + n, a + n - 1
    return out
