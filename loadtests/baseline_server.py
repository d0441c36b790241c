"""The paper-style serving path, for comparison: PyTorch eager, the whole window every step.

This is how the reference deployment runs PACT: for every new scan it re-tokenizes all K
scans of the window, runs the trunk and the policy head in PyTorch eager mode, one robot at a
time, and answers with the action (``model.inference.PactPolicy`` with ``retokenize=True``, one
per robot). It speaks the same protocol as the real server (scans in
on ``pact/*/scan``, actions out on ``pact/<robot>/action``), so the load test drives it with
the same traffic.

When a step takes longer than the scan period, scans queue up; like a robot stack that always
acts on the newest scan, each robot's backlog is folded into its window and only its newest
scan is answered. The skipped scans show up as lost (deadline misses) in the load test.

    python -m loadtests.baseline_server --checkpoint RUN --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import contextlib
import queue
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from clients.stack import endpoint, free_port, wait_for_pipeline
from server import protocol
from server.process import stop_event_on_signals
from server.supervisor import ServiceGroup, python_command
from server.transport import ZenohOptions, declare_fast_publisher, open_session


def serve(checkpoint: str | None, layers: int | None, options: ZenohOptions, threads: int, stop: threading.Event):
    import torch

    from model.checkpoint import load_checkpoint
    from model.configuration_pact import preset
    from model.inference import PactPolicy
    from model.modeling_pact import PactModel

    torch.set_num_threads(threads)
    if checkpoint:
        model, _ = load_checkpoint(checkpoint)
    else:
        model = PactModel(preset("paper", n_layer=layers)).eval()
    cfg = model.cfg
    inbox: queue.SimpleQueue[tuple[str, bytes, int]] = queue.SimpleQueue()
    session = open_session(options)
    subscriber = session.declare_subscriber(
        protocol.SCAN_SUBSCRIPTION,
        lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes(), protocol.now_ns())),
    )
    publishers: dict[str, object] = {}
    robots: dict[str, PactPolicy] = {}
    print(f"baseline ready: paper-style PyTorch eager, {cfg.n_layer} layers, K={cfg.context_steps}", flush=True)
    while not stop.is_set():
        try:
            pending = [inbox.get(timeout=0.1)]
        except queue.Empty:
            continue
        while not inbox.empty():
            pending.append(inbox.get())
        newest: dict[str, tuple[protocol.Scan, int]] = {}
        for key, payload, received in pending:
            try:
                robot = protocol.check_robot_id(protocol.robot_from_key(key))
                scan = protocol.decode_scan(payload)
            except protocol.ProtocolError as err:
                print(f"rejected a scan on {key}: {err}", flush=True)
                continue
            policy = robots.setdefault(robot, PactPolicy(model, heads=("policy",), retokenize=True))
            policy.observe(scan.ranges, scan.action)  # scan.action: what was applied after the last scan
            newest[robot] = (scan, received)
        for robot, (scan, received) in newest.items():
            start = protocol.now_ns()
            action = robots[robot].outputs().action  # tokenizes all the window's scans again
            done = protocol.now_ns()
            if robot not in publishers:
                publishers[robot] = declare_fast_publisher(session, protocol.output_key(robot, "policy"))
            out = protocol.ActionOut(
                robot=robot,
                seq=scan.seq,
                stamp_ns=scan.stamp_ns,
                replica="baseline",
                stamps={"received": received, "inference_start": start, "inference_done": done},
                action=action.astype(np.float32),
            )
            publishers[robot].put(protocol.encode_action(out))
    subscriber.undeclare()
    session.close()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="run directory (config.json + model.safetensors)")
    source.add_argument("--layers", type=int, help="random paper-preset model with this many layers")
    parser.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect to")
    parser.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    args = parser.parse_args(argv)
    stop = stop_event_on_signals()
    serve(args.checkpoint, args.layers, ZenohOptions(listen=args.listen, connect=args.connect), args.threads, stop)


@contextlib.contextmanager
def serving_baseline(
    checkpoint: Path | None, layers: int, log_dir: Path, threads: int, nice: int = 0
) -> Iterator[tuple[ServiceGroup, int]]:
    """Start this server as a service (like clients/stack.py does the real one); yield
    (group, port) once it answers a probe, stop it on exit."""
    port = free_port()
    source = ["--checkpoint", str(checkpoint)] if checkpoint else ["--layers", str(layers)]
    with ServiceGroup(log_dir, nice=nice) as group:
        command = python_command(
            "loadtests.baseline_server", *source, "--listen", endpoint(port), "--threads", str(threads)
        )
        group.start("baseline", command)
        wait_for_pipeline(group, port, ("action",))
        yield group, port


if __name__ == "__main__":
    main()
