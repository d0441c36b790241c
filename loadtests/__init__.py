"""Load tests: ``python loadtests/latency.py --layers 24`` builds, exports and serves a model,
drives simulated robots against it over Zenoh on loopback and reports latency and capacity.

May import everything; nothing imports loadtests.
"""
