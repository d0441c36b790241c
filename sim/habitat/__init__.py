"""Habitat stand-in: an omnidirectional agent with discrete actions and a first-person RGB
camera on the same floor plans as the LiDAR car, a shortest-path (A*) expert, and the recorder.

Entry points, imported from their modules (the package itself loads nothing, so the `pact`
command does not pay for numba and scipy at start): ``HabitatSim`` (sim/habitat/simulator.py),
``ACTIONS`` (sim/habitat/agent.py), ``Camera`` (sim/habitat/render.py), ``record_dataset``
(sim/habitat/record.py).
"""
