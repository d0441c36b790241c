"""Why a ROS 2 sqlite3 bag will not open: sqlite refuses a database file shorter than its header
says ("database disk image is malformed", even for the tables before the cut), so a truncated
``.db3`` has no readable rows and the importer names the file and how much of it is missing."""

from __future__ import annotations

import struct
from pathlib import Path

SQLITE_MAGIC = b"SQLite format 3\0"


def truncation(db: Path) -> str | None:
    """ "truncated: N of M bytes" when ``db``'s header (page size x page count) says it is longer."""
    with open(db, "rb") as f:
        header = f.read(100)
    if len(header) < 100 or not header.startswith(SQLITE_MAGIC):
        return None
    (page_size,) = struct.unpack_from(">H", header, 16)
    (pages,) = struct.unpack_from(">I", header, 28)
    want, have = (65536 if page_size == 1 else page_size) * pages, db.stat().st_size
    return f"{db} is truncated: {have} of its {want} bytes" if have < want else None


def damage(bag: Path) -> str | None:
    """The truncation of the first ``.db3`` of ``bag`` (a folder or the file) that has one."""
    files = sorted(bag.glob("*.db3")) if bag.is_dir() else [bag] if bag.suffix == ".db3" else []
    return next((found for found in map(truncation, files) if found), None)
