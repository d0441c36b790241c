"""Robot-side code: the PactClient library (sync and asyncio), the closed-loop simulated robot
and the dataset replay client.

May import: server.protocol (the wire format), sim, zenoh. Never imports model or export.
"""
