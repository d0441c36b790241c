"""Turn what the fleet sent and received into the load test's numbers.

End-to-end latency of a scan is ``received_ns - sent_ns`` of its action, both read by the load
generator with the protocol's clock. A scan is a deadline miss when its action came later than
the budget or never. The stage breakdown comes from the stamps each stage added to the message
(see server/protocol/keys.py): each stage's time is the gap between its stamp and the previous one.
"""

from __future__ import annotations

from collections import defaultdict

from clients.stats import summarize_ms
from loadtests.traffic import RobotLog
from server import protocol as p

# The stage that ends at each stamp the server writes (server/backbone.py, server/heads.py; the
# monitor reads the same stamps). Stamps not named here report their gap under their own name,
# so nothing is hidden when the server adds a stage. ``scan_sent`` is the robot's send time.
STAGE_OF_STAMP: dict[str, str] = {
    p.STAMP_SCAN_SENT: "sent",
    p.STAMP_BB_RECV: "transport_in",  # robot -> backbone
    p.STAMP_BB_BATCH: "queue",  # waiting for the batch to close and the previous batch to finish
    p.STAMP_BB_TOKENIZED: "tokenize",
    p.STAMP_BB_TRUNK_START: "window",  # assembling the batch of windows for the trunk
    p.STAMP_BB_TRUNK: "trunk",
    p.STAMP_BB_PUB: "publish",
    p.head_stamp("policy", "recv"): "transport",  # backbone -> policy head
    p.head_stamp("policy", "done"): "head",
    p.head_stamp("policy", "pub"): "head_publish",
}


def stage_gaps(sent_ns: int, stamps: dict[str, int], received_ns: int) -> dict[str, float]:
    """Milliseconds between consecutive stamps (sorted by time), named by the stamp that ends
    each gap; the last gap (head output published -> robot) is ``deliver``."""
    ordered = sorted(stamps.items(), key=lambda kv: kv[1])
    gaps: dict[str, float] = {}
    previous = sent_ns
    for name, t in ordered:
        if name == p.STAMP_SCAN_SENT:
            continue  # the same instant as sent_ns
        stage = STAGE_OF_STAMP.get(name, name)
        gaps[stage] = gaps.get(stage, 0.0) + (t - previous) / 1e6
        previous = t
    gaps["deliver"] = (received_ns - previous) / 1e6
    return gaps


def analyze(logs: list[RobotLog], start_ns: int, warmup_s: float, duration_s: float, budget_ms: float) -> dict:
    """Summary over the scans sent after the warm-up: e2e percentiles, misses, rates, stages."""
    begin = start_ns + int(warmup_s * 1e9)
    measured_s = max(duration_s - warmup_s, 1e-9)
    e2e: list[float] = []
    stages: dict[str, list[float]] = defaultdict(list)
    sent = received = late = lost = 0
    rates = {}
    for log in logs:
        answered = 0
        for seq, sent_ns in log.sent_ns.items():
            if sent_ns < begin:
                continue
            sent += 1
            reply = log.replies.get(seq)
            if reply is None:
                lost += 1
                continue
            received += 1
            ms = (reply.received_ns - sent_ns) / 1e6
            e2e.append(ms)
            if ms > budget_ms:
                late += 1
            else:
                answered += 1
            for stage, gap in stage_gaps(sent_ns, reply.message.stamps, reply.received_ns).items():
                stages[stage].append(gap)
        rates[log.robot] = answered / measured_s
    rate_values = list(rates.values()) or [0.0]
    return {
        "e2e_ms": summarize_ms(e2e),
        "deadline_misses": late + lost,
        "late": late,
        "lost": lost,
        "messages": {"sent": sent, "received": received},
        "stages_ms": {name: summarize_ms(values) for name, values in stages.items()},
        "rate_hz_per_robot": {
            "min": round(min(rate_values), 3),
            "mean": round(sum(rate_values) / len(rate_values), 3),
            "max": round(max(rate_values), 3),
        },
    }
