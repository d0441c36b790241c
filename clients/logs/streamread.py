"""Bags read front to back, for the files rosbags cannot open because their end is missing
(rosbags needs an MCAP file's summary and a ROS 1 bag's index, both written last, so a killed
recorder or a truncated copy has neither): MCAP with the ``mcap`` stream reader, ROS 1 bag
format 2.0 record by record here. Each gives its topics up to where the file breaks off, then
its decoded messages in file order, raising at the damage so the caller can say where it stopped.
"""

from __future__ import annotations

import bz2
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from clients.logs import rosmsgs

# ROS 1 bag format 2.0: record op codes (index data 0x04 and chunk info 0x06 are skipped).
ROS1_MAGIC = b"#ROSBAG V2.0\n"
OP_MESSAGE, OP_BAG_HEADER, OP_CHUNK, OP_CONNECTION = 0x02, 0x03, 0x05, 0x07


@dataclass(frozen=True)
class Topic:
    """One topic of a bag: what the importer picks its streams from."""

    id: int
    topic: str
    msgtype: str
    msgcount: int | None  # None: unknown (a damaged file read front to back)


class Ros1BagError(ValueError):
    """A ROS 1 bag that stops being readable; the message says at which byte and why."""


DAMAGE = (Ros1BagError, KeyError, IndexError, struct.error)  # what a corrupt record raises here


def _fields(header: bytes, offset: int) -> dict[str, bytes]:
    """A record header's ``name=value`` fields (each prefixed by its uint32 length)."""
    fields, pos = {}, 0
    while pos < len(header):
        (size,) = struct.unpack_from("<I", header, pos)
        if pos + 4 + size > len(header):
            raise Ros1BagError(f"the record header at byte {offset} is corrupt")
        name, _, value = bytes(header[pos + 4 : pos + 4 + size]).partition(b"=")
        fields[name.decode(errors="replace")] = value
        pos += 4 + size
    return fields


def _read(f: BinaryIO, size: int, what: str, chunk_at: int | None) -> bytes:
    start = f.tell()
    data = f.read(size)
    if len(data) != size:
        where = f"at byte {start + len(data)}" if chunk_at is None else f"in the chunk at byte {chunk_at}"
        raise Ros1BagError(f"the file breaks off {where} inside {what}")
    return data


def _records(f: BinaryIO, chunk_at: int | None = None) -> Iterator[tuple[int, dict[str, bytes], bytes]]:
    """(byte offset, header fields, data) of each record of ``f`` (a file, or the decompressed
    chunk at byte ``chunk_at``) until its end."""
    while True:
        offset = f.tell()
        head = f.read(4)
        if not head:
            return
        f.seek(offset)
        (header_len,) = struct.unpack("<I", _read(f, 4, "a record's header length", chunk_at))
        header = _read(f, header_len, f"the header of the record at byte {offset}", chunk_at)
        (data_len,) = struct.unpack("<I", _read(f, 4, f"the record at byte {offset}", chunk_at))
        data = _read(f, data_len, f"the data of the record at byte {offset}", chunk_at)
        yield offset, _fields(header, offset if chunk_at is None else chunk_at), data


def _decompress(fields: dict[str, bytes], data: bytes, offset: int) -> bytes:
    kind = fields.get("compression", b"none").decode()
    if kind == "none":
        return data
    if kind == "bz2":
        return bz2.decompress(data)
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise Ros1BagError(f"the chunk at byte {offset} has compression {kind!r} (this reader knows none, bz2, lz4)")


def _ros1_records(path: Path) -> Iterator[tuple[int, dict[str, bytes], bytes]]:
    """Every connection and message record of a ROS 1 bag, those inside chunks included."""
    import io

    with open(path, "rb") as f:
        if f.read(len(ROS1_MAGIC)) != ROS1_MAGIC:
            raise Ros1BagError(f"{path} is not a ROS 1 bag of format 2.0 (no '#ROSBAG V2.0' line)")
        for offset, fields, data in _records(f):
            op = fields.get("op", b"\0")[0]
            if op == OP_CHUNK:
                try:
                    inner = _decompress(fields, data, offset)
                except (OSError, ValueError, RuntimeError) as err:
                    raise Ros1BagError(f"the chunk at byte {offset} does not decompress: {err}") from None
                for _, inner_fields, inner_data in _records(io.BytesIO(inner), offset):
                    yield offset, inner_fields, inner_data
            elif op in (OP_MESSAGE, OP_CONNECTION):
                yield offset, fields, data


def ros2_typename(ros1_type: str) -> str:
    """``sensor_msgs/LaserScan`` -> ``sensor_msgs/msg/LaserScan`` (rosbags' names)."""
    package, _, name = ros1_type.partition("/")
    return f"{package}/msg/{name}"


def _connection(fields: dict[str, bytes], data: bytes) -> tuple[int, str, str]:
    """(connection id, topic, rosbags type name) of a connection record."""
    (conn,) = struct.unpack("<I", fields["conn"])
    return conn, fields["topic"].decode(), ros2_typename(_fields(data, 0)["type"].decode())


class Ros1Stream:
    """The ``.bag`` files ``paths`` in order, as one stream; topics are numbered across files by
    (topic, type). Messages decode with the importer's typestore (rosbags' ``deserialize_ros1``),
    which holds every type the importer reads."""

    def __init__(self, paths: list[Path]):
        self.paths = paths
        ids: dict[tuple[str, str], int] = {}
        try:
            for path in paths:
                for _, fields, data in _ros1_records(path):
                    if fields["op"][0] == OP_CONNECTION:
                        ids.setdefault(_connection(fields, data)[1:], len(ids))
        except DAMAGE:
            pass  # the damaged end: the connections before it are all there are
        self.ids = ids
        self.topics = [Topic(i, topic, msgtype, None) for (topic, msgtype), i in ids.items()]

    def messages(self, ids: set[int]) -> Iterator[tuple[int, int, object]]:
        """(topic id, receive time ns, decoded message) of the topics ``ids``, in file order."""
        store = rosmsgs.typestore()
        for path in self.paths:
            wanted: dict[int, Topic] = {}  # this file's connection id -> topic
            for _, fields, data in _ros1_records(path):
                if fields["op"][0] == OP_CONNECTION:
                    conn, name, msgtype = _connection(fields, data)
                    i = self.ids.get((name, msgtype))
                    if i in ids:
                        wanted[conn] = self.topics[i]
                    continue
                topic = wanted.get(struct.unpack("<I", fields["conn"])[0])
                if topic is not None:
                    sec, nsec = struct.unpack("<II", fields["time"])
                    yield topic.id, sec * 1_000_000_000 + nsec, store.deserialize_ros1(data, topic.msgtype)


class McapStream:
    """An MCAP file through the ``mcap`` stream reader (messages decode as ROS 2 CDR)."""

    def __init__(self, path: Path):
        from mcap.stream_reader import Channel, Schema, StreamReader

        self.path = path
        schemas: dict[int, str] = {}
        self.topics: list[Topic] = []
        with open(path, "rb") as f:
            try:
                for record in StreamReader(f).records:
                    if isinstance(record, Schema):
                        schemas[record.id] = record.name
                    elif isinstance(record, Channel):
                        self.topics.append(Topic(record.id, record.topic, schemas.get(record.schema_id, "?"), None))
            except Exception:  # noqa: BLE001 - the damaged end: the channels before it are all there are
                pass

    def messages(self, ids: set[int]) -> Iterator[tuple[int, int, object]]:
        """(channel id, log time ns, decoded message) of the channels ``ids``, in file order."""
        from mcap.stream_reader import Message, StreamReader

        by_id = {t.id: t for t in self.topics if t.id in ids}
        store = rosmsgs.typestore()
        with open(self.path, "rb") as f:
            for record in StreamReader(f).records:
                topic = by_id.get(record.channel_id) if isinstance(record, Message) else None
                if topic is not None:
                    yield topic.id, record.log_time, store.deserialize_cdr(record.data, topic.msgtype)


def front_to_back(paths: list[Path]) -> Ros1Stream | McapStream | None:
    """The stream reader for what rosbags could not open, None when there is none for it."""
    if all(p.suffix == ".bag" and p.is_file() for p in paths):
        return Ros1Stream(paths)
    path = paths[0]
    if path.suffix == ".mcap":
        return McapStream(path)
    found = sorted(path.glob("*.mcap")) if path.is_dir() else []
    return McapStream(found[0]) if found else None
