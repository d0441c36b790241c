"""Staging directories of exports killed with SIGKILL are cleaned up by the next export."""

import os
import subprocess
import sys

from export.exporter import remove_stale_staging
from export.spec import MANIFEST_FILE


def dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


def test_stale_staging_is_removed_and_a_running_export_is_left_alone(tmp_path):
    out = tmp_path / "bundle"
    out.mkdir()
    (out / MANIFEST_FILE).write_text("{}")
    dead = tmp_path / f".bundle.tmp-{dead_pid()}-abc"
    running = tmp_path / f".bundle.tmp-{os.getpid()}-xyz"
    for path in (dead, running):
        path.mkdir()
        (path / "trunk.onnx").write_bytes(b"half written")
    assert remove_stale_staging(out) == [dead]
    assert not dead.exists() and running.exists() and (out / MANIFEST_FILE).is_file()


def test_an_export_killed_mid_swap_gets_its_previous_bundle_back(tmp_path):
    out = tmp_path / "bundle"
    aside = tmp_path / f".bundle.old-{dead_pid()}-q"
    (aside / "bundle").mkdir(parents=True)
    (aside / "bundle" / MANIFEST_FILE).write_text('{"previous": true}')
    assert remove_stale_staging(out) == [aside]
    assert (out / MANIFEST_FILE).read_text() == '{"previous": true}' and not aside.exists()
