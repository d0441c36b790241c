"""Which reader a robot log needs, told by its content rather than its name: a folder (a ROS 2
bag holds metadata.yaml, a ROS 1 folder .bag files) or a file starting with a bag's magic bytes
is a bag; a text file, or gzipped one, of CARMEN message lines is a CARMEN log. Standard library
only, so the CLI's help can name the per-kind defaults without loading the readers."""

from __future__ import annotations

import gzip
import re
from pathlib import Path
from typing import TextIO

from clients.logs.sqlitecheck import SQLITE_MAGIC

# Split at a pose jump of more than this between consecutive scans, by kind of log: a bag streams
# scans (centimetres apart at 13 Hz); a corrected CARMEN log holds SLAM keyframes 0.5-1.2 m apart.
MAX_JUMP_M = {"bag": 1.0, "carmen": 3.0}
# A CARMEN log's stamps carry no time when fewer than this fraction of its scans have one of their
# own (every stamp 0 or equal, printed to 6 significant digits, wrapped); --scan-rate then gives it.
MIN_DISTINCT_STAMPS = 0.5
MCAP_MAGIC = b"\x89MCAP"
ROS1_MAGIC = b"#ROSBAG "
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
GZIP_MAGIC = b"\x1f\x8b"
# CARMEN message names, to recognise a log by content; other names of the same shape may follow.
CARMEN_MESSAGES = {"FLASER", "RLASER", "ROBOTLASER1", "ROBOTLASER2", "RAWLASER1", "RAWLASER2", "ODOM", "PARAM",
                   "SYNC", "TRUEPOS", "NEFF", "SONAR", "NMEAGGA", "NMEARMC", "VELOCITY"}  # fmt: skip
MESSAGE_NAME = re.compile(r"[A-Z][A-Z0-9_]*")
SNIFF_LINES = 50


class LogError(ValueError):
    """A path that is no log the importer reads; the message says what it reads."""


def open_text(path: Path) -> TextIO:
    """A text log, gunzipped when it starts with gzip's magic bytes."""
    with open(path, "rb") as f:
        gz = f.read(2) == GZIP_MAGIC
    if gz:
        return gzip.open(path, "rt", encoding="ascii", errors="replace")
    return open(path, encoding="ascii", errors="replace")


def is_carmen(path: Path) -> bool:
    """A text file (or gzipped one) whose first lines start with CARMEN message names, one known."""
    names = []
    try:
        with open_text(path) as f:
            for line in f:
                word = line.split(maxsplit=1)[0] if line.strip() else "#"
                if not word.startswith("#"):
                    names.append(word)
                if len(names) >= SNIFF_LINES:
                    break
    except (OSError, EOFError):
        return False
    return bool(names) and all(MESSAGE_NAME.fullmatch(n) for n in names) and bool(CARMEN_MESSAGES & set(names))


def log_kind(path: Path) -> str:
    """ "bag" or "carmen"; raises LogError for anything else."""
    if not path.exists():
        raise LogError(f"{path} does not exist")
    if path.is_dir():
        return "bag"
    if is_carmen(path):
        return "carmen"
    with open(path, "rb") as f:
        head = f.read(16)
    if path.suffix in BAG_SUFFIXES or head.startswith((ROS1_MAGIC, MCAP_MAGIC, SQLITE_MAGIC)):
        return "bag"
    raise LogError(
        f"{path} is neither a ROS bag (a ROS 1 .bag file or folder of them, a ROS 2 bag folder, an .mcap or "
        ".db3 file) nor a CARMEN log (text lines FLASER, ROBOTLASER1, ODOM, ...; plain or gzipped)"
    )
