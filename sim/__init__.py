"""Robot data: ROS map_server maps and a procedural office generator, a MuSHR-style car
(kinematic bicycle), a 720-beam 2D LiDAR, an MPC expert over a trajectory library, and the
dataset recorder and reader.

May import: numpy, scipy, numba, PIL, yaml. Never imports model, export, server or clients.
Conventions (frames, sensor, local map, dataset layout) are in docs/sim.md.

Entry points: ``sim.simulator.Simulator`` and ``load_map``, ``sim.dataset.open_dataset`` and
``ranges_to_bev``, ``sim.lidar.sensor_config``, ``sim.record.record_dataset``.
"""
