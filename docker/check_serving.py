"""The serving image's promise, checked inside it (at build time and by tests/test_images.py).

Every serving role's code loads, torch and the other training libraries are not installed, and
no module of the simulator is imported: of the `sim` package a serving process reads only the
scanner specifications that the protocol checks scans against. The bundle at /bundle loads.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import pkgutil
import sys

# What `pact serve router|backbone|head|monitor|gateway|health`, `pact up` and `pact security` run.
SERVING_MODULES = [
    "pact.cli",
    "server.cli",
    "server.head_cli",
    "server.router",
    "server.backbone",
    "server.heads",
    "server.monitor",
    "server.gateway",
    "server.health",
    "server.up",
    "server.security.cli",
    "export.bundle",
]
NOT_INSTALLED = ["torch", "scipy", "numba", "matplotlib", "safetensors", "onnx"]
# The scanner specifications the protocol validates scans against; everything else in sim simulates.
SENSOR_SPECS = {"sim.sensor", "sim.scanners"}


def main() -> int:
    failures = [f"{name} is installed" for name in NOT_INSTALLED if importlib.util.find_spec(name)]
    for name in SERVING_MODULES:
        importlib.import_module(name)
    import sim

    simulator = {info.name for info in pkgutil.iter_modules(sim.__path__, "sim.")} - SENSOR_SPECS
    loaded = [name for name in sys.modules if any(name == s or name.startswith(f"{s}.") for s in simulator)]
    failures += [f"{name} is imported" for name in sorted(loaded)]
    bundle = os.environ.get("PACT_BUNDLE", "/bundle")
    from export.bundle import load_bundle

    load_bundle(bundle)
    for failure in failures:
        print(f"check_serving: {failure}", file=sys.stderr)
    if not failures:
        modules = len(SERVING_MODULES)
        print(f"check_serving: {modules} serving modules load without torch or the simulator; {bundle} loads")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
