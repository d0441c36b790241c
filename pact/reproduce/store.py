"""Result store: one JSON file per finished experiment unit under ``OUT/data/``, plus
``OUT/data/manifest.json`` (command, scale, seed, hardware, which units are done, wall times).

Each file is written to a temporary name and renamed, so a killed run leaves either the whole
result or none; a unit whose file exists is finished and is never re-run. The report is made
from these files alone (``pact reproduce --report-only``).
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

from model.configuration_pact import LEGACY_ODOMETRY_NAME, current_name

DATA_DIR = "data"
MANIFEST = "manifest.json"


def write_json_atomic(path: Path, doc: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f, indent=1)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def hardware() -> dict[str, Any]:
    """What the numbers were measured on (the report prints it)."""
    import torch

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,  # training runs use it
    }


class ResultStore:
    """The finished units of one reproduction, keyed by unit id (e.g. ``h1.odometry.pact-T.n40``)."""

    def __init__(self, out: Path):
        self.dir = Path(out) / DATA_DIR

    def path(self, unit_id: str) -> Path:
        if not unit_id or "/" in unit_id or unit_id.startswith("."):
            raise ValueError(f"bad unit id {unit_id!r}")
        return self.dir / f"{unit_id}.json"

    def _stored(self, unit_id: str) -> Path:
        """The file holding ``unit_id``: its own, or one stored under the odometry head's old name."""
        path = self.path(unit_id)
        legacy = path.with_name(path.name.replace("odometry", LEGACY_ODOMETRY_NAME))
        return legacy if not path.is_file() and legacy.is_file() else path

    def has(self, unit_id: str) -> bool:
        return self._stored(unit_id).is_file()

    def get(self, unit_id: str) -> dict[str, Any]:
        """The stored record (``result``, ``wall_s``, ``finished``) of a finished unit."""
        return json.loads(self._stored(unit_id).read_text())

    def put(self, unit_id: str, result: dict[str, Any], wall_s: float) -> None:
        record = {"id": unit_id, "result": result, "wall_s": round(wall_s, 2), "finished": _now()}
        write_json_atomic(self.path(unit_id), record)

    def all(self) -> dict[str, dict[str, Any]]:
        if not self.dir.is_dir():
            return {}
        files = sorted(self.dir.glob("*.json"))
        return {current_name(p.stem): json.loads(p.read_text()) for p in files if p.name != MANIFEST}

    def manifest(self) -> dict[str, Any]:
        path = self.dir / MANIFEST
        doc = json.loads(path.read_text()) if path.is_file() else {}
        if "units" in doc:
            doc["units"] = {current_name(u): v for u, v in doc["units"].items()}
        return doc

    def write_manifest(self, doc: dict[str, Any]) -> None:
        write_json_atomic(self.dir / MANIFEST, doc)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
