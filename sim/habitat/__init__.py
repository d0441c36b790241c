"""Habitat stand-in: an omnidirectional agent with discrete actions and a first-person RGB
camera on the same floor plans as the LiDAR car, a shortest-path (A*) expert, and the recorder.

Entry points: ``HabitatSim`` (sim/habitat/simulator.py), ``ACTIONS`` (sim/habitat/agent.py),
``Camera`` (sim/habitat/render.py), ``record_dataset`` (sim/habitat/record.py).
"""

from sim.habitat.agent import ACTIONS, NUM_ACTIONS
from sim.habitat.render import Camera
from sim.habitat.simulator import EpisodeMetrics, HabitatSim, SimError, StepResult

__all__ = ["ACTIONS", "NUM_ACTIONS", "Camera", "EpisodeMetrics", "HabitatSim", "SimError", "StepResult"]
