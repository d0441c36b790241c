"""Which instance of a role serves a robot: rendezvous hashing over the live instances.

Head replicas of one kind (server/heads.py) and backbones (server/backbone.py) share robots the
same way. Every instance declares a liveliness token ``pact/alive/<role>/<id>`` and watches the
others' (with history, so it also sees those declared before it), and a robot belongs to the
live instance with the highest hash of (robot, instance) (highest-random-weight hashing): when
one goes, only its robots move, and when one joins, only the robots it takes move.

A joining instance owns nothing for ``JOIN_GRACE_S`` after declaring its token, by which time
the others have seen it and stopped serving the robots it takes: a join costs those robots an
output or two, never a doubled one.
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass, field
from typing import Any

from server import protocol as p

JOIN_GRACE_S = 0.1  # a new instance's silence after joining: liveliness on a LAN takes milliseconds


def rendezvous_owner(robot: str, instances: set[str]) -> str | None:
    """The instance that serves ``robot``: highest hash of (robot, instance); None if none."""

    def weight(instance: str) -> bytes:
        return hashlib.blake2b(f"{robot}\0{instance}".encode(), digest_size=8).digest()

    if len(instances) <= 1:  # the common case, on every message: no hashing
        return next(iter(instances), None)
    return max(instances, key=weight)


@dataclass
class Members:
    """This instance (``me``) and the others of its role it sees alive, for ownership checks.

    ``others`` is updated by :meth:`watcher` from Zenoh's callback thread, under ``lock``."""

    me: str
    others: set[str] = field(default_factory=set)
    serving_from_ns: int = 2**63  # the end of the join grace (set by :meth:`join`): owns nothing before
    lock: threading.Lock = field(default_factory=threading.Lock)

    def live(self) -> set[str]:
        """The live instances, this one included (a snapshot)."""
        with self.lock:
            return self.others | {self.me}

    def join(self) -> None:
        """Called right after declaring this instance's token: serve once the grace is over."""
        self.serving_from_ns = p.now_ns() + int(JOIN_GRACE_S * 1e9)

    def owns(self, robot: str, live: set[str], now_ns: int) -> bool:
        return now_ns >= self.serving_from_ns and rendezvous_owner(robot, live) == self.me

    def watcher(self) -> Any:
        """The liveliness subscriber's callback (declare it with ``history=True``)."""
        import zenoh

        def on_instance(sample: Any) -> None:  # only a set update under a lock: no Zenoh calls here
            instance = p.instance_from_liveliness_key(sample.key_expr)
            with self.lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    self.others.add(instance)
                else:
                    self.others.discard(instance)

        return on_instance
