"""`pact up --models DIR`: a model repository, and new versions rolled out to a driving fleet.

DIR holds bundles as ``DIR/NAME/VERSION/`` (Triton's layout; ``pact export --name NAME
--version VERSION --out DIR/NAME/VERSION``). The controller here runs in the `pact up` process:
it starts and stops each version's backbone and heads, and tells every backbone which version
serves which robot (server/protocol/models.py). `pact model list|status|deploy|rollback` asks
it over Zenoh (``pact/service/models/control``).

A rollout (``deploy NAME/VERSION --robots r1,r2 | --fraction F | --all``):

1. the version's backbone and heads start beside the serving ones and warm up; a backbone of a
   version serves only the robots assigned to it, so meanwhile they serve nothing. The deploy
   waits until every one has declared its liveliness token; if one exits first the deploy fails
   and no robot moves;
2. a new assignment is published that applies to scans stamped ``ROLLOUT_LEAD_S`` later, by
   which time every backbone has it: each scan is served by exactly one version, none twice and
   none by nobody. A moved robot starts a new window on its new backbone (its first K - 1
   embeddings from a shorter window), and its pose continues from its old version's last one;
3. a version no robot is assigned to any more drains for ``DRAIN_S`` and stops, except the one
   ``rollback`` would return to: after ``--all`` the old stable version stays up as the standby
   (serving nobody) until a later ``--all`` replaces it, so a rollback is as quick as a deploy
   to a running canary.

``rollback`` returns the canary's robots to the stable version, or (no canary) every robot to
the version that was stable before: the standby, or started again if it had stopped (two
rollbacks in a row). With ``--auto-rollback`` a canary is compared with the stable version on
the monitor's numbers and rolled back when it is worse by a threshold (:class:`CanaryCheck`), or
when one of its processes dies.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server import protocol as p
from server.launch import StackPlan
from server.supervisor import RestartPolicy, Restarts, ServiceGroup

log = logging.getLogger("pact.server.models")

ROLLOUT_LEAD_S = 0.3  # a new assignment applies to scans stamped this long after it is sent
DRAIN_S = 2.0  # a version left without robots keeps running this long (scans in flight), then stops
WARM_TIMEOUT_S = 120.0  # a new version's processes must all be up within this
REPUBLISH_S = 1.0  # the assignment is put again this often, for a process that missed one
CONTROL_TIMEOUT_S = 180.0  # how long `pact model` waits for a deploy (warm-up included)


class RepositoryError(ValueError):
    """A repository, or a version in it, that cannot be served; the message says why."""


@dataclass(frozen=True)
class RepoVersion:
    """One ``DIR/NAME/VERSION/`` bundle: where it is, what it is, or why it cannot be served."""

    model: p.ModelRef
    path: Path
    trunk: str = ""
    content_sha256: str = ""
    problem: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"model": str(self.model), "path": str(self.path), "trunk": self.trunk,
                "content_sha256": self.content_sha256, "problem": self.problem}  # fmt: skip


def _version_order(version: str) -> tuple[int, int, str]:
    """Numbers in numeric order (2 before 10), then other labels by name."""
    return (0, int(version), "") if version.isdigit() else (1, 0, version)


def scan_repository(root: Path) -> list[RepoVersion]:
    """Every ``NAME/VERSION`` directory under ``root``, by name then version; a bundle whose
    manifest is unreadable, or names another version than its directory, carries the reason."""
    from export.bundle import BundleError, read_manifest
    from export.identity import content_sha256, model_ref, trunk_id

    if not root.is_dir():
        raise RepositoryError(f"model repository {root} is not a directory")
    found = []
    for name_dir in sorted(d for d in root.iterdir() if d.is_dir() and not d.name.startswith(".")):
        versions = [d for d in name_dir.iterdir() if d.is_dir() and not d.name.startswith(".")]
        for version_dir in sorted(versions, key=lambda d: _version_order(d.name)):
            try:
                model = p.ModelRef(name_dir.name, version_dir.name)
            except ValueError as err:
                log.warning("skipping %s: %s", version_dir, err)
                continue
            try:
                manifest = read_manifest(version_dir)
                named = model_ref(manifest)
                if named and named != str(model):
                    raise BundleError(f"its manifest names it {named}, not {model}")
                found.append(RepoVersion(model, version_dir, trunk_id(manifest), content_sha256(manifest)))
            except (BundleError, KeyError, TypeError) as err:
                found.append(RepoVersion(model, version_dir, problem=str(err)))
    return found


def first_version(root: Path, serve: p.ModelRef | None) -> RepoVersion:
    """The version a stack starts with: ``serve``, or the newest version of the repository's one
    model; RepositoryError when that is not there, cannot be served, or is ambiguous."""
    versions = scan_repository(root)
    if serve is None:
        names = sorted({v.model.name for v in versions})
        if len(names) != 1:
            found = ", ".join(names) or "none"
            raise RepositoryError(f"{root} holds models {found}: name the one to serve first with --serve NAME/VERSION")
        servable = [v for v in versions if not v.problem]
        if not servable:
            raise RepositoryError(f"{root} has no version of {names[0]} that can be served")
        return servable[-1]
    return checked_version(versions, serve)


def checked_version(versions: list[RepoVersion], model: p.ModelRef) -> RepoVersion:
    for version in versions:
        if version.model == model:
            if version.problem:
                raise RepositoryError(f"{model} cannot be served: {version.problem}")
            return version
    known = ", ".join(str(v.model) for v in versions) or "none"
    raise RepositoryError(f"no {model} in the repository (it holds {known})")


@dataclass
class Running:
    """A version whose processes the controller started (names in its ServiceGroup)."""

    version: RepoVersion
    processes: list[str]
    stop_at: float | None = None  # monotonic: it drains until then (no robot assigned), then stops


@dataclass(frozen=True)
class CanaryCheck:
    """When a canary is rolled back by itself (``--auto-rollback``): once it has published
    ``min_actions`` actions, if its e2e p99 is over ``max_p99_ratio`` times the stable version's
    (plus ``slack_ms``, so two fast versions are not compared on noise), or its share of late or
    withheld actions is ``max_bad_rate`` above the stable version's."""

    max_p99_ratio: float = 1.5
    slack_ms: float = 2.0
    max_bad_rate: float = 0.01
    min_actions: int = 100

    def verdict(self, canary: dict[str, Any], stable: dict[str, Any]) -> str | None:
        """Why the canary must go back (None: it may stay), from the two versions' counts since
        it started (``actions``, ``bad``) and their e2e p99 over the monitor's window."""
        if canary["actions"] < self.min_actions or not stable["actions"]:
            return None
        if canary["p99"] is not None and stable["p99"] is not None:
            if canary["p99"] > self.max_p99_ratio * stable["p99"] + self.slack_ms:
                return f"e2e p99 {canary['p99']:.1f} ms against the stable version's {stable['p99']:.1f} ms"
        canary_rate, stable_rate = canary["bad"] / canary["actions"], stable["bad"] / stable["actions"]
        if canary_rate > stable_rate + self.max_bad_rate:
            return f"{100 * canary_rate:.2f} % of actions late or withheld against {100 * stable_rate:.2f} %"
        return None


class ModelController:
    """The versions a stack serves and the assignment of robots to them (module docstring).

    Commands run one at a time on the controller's own thread (a deploy waits for warm-up);
    status and list are answered at once. ``lock`` guards the group and the state."""

    def __init__(self, plan: StackPlan, group: ServiceGroup, session: Any, check: CanaryCheck = CanaryCheck()):
        import zenoh

        self.plan, self.group, self.session, self.check = plan, group, session, check
        self.root = plan.models
        self.lock = threading.RLock()
        self.running: dict[str, Running] = {}  # by NAME/VERSION
        self.assignment: p.Assignment | None = None
        self.history: list[str] = []  # stable versions before the current one, newest last
        self.tokens: dict[str, set[tuple[str, str]]] = {}  # model -> (role, instance) of its live tokens
        self.monitor: dict[str, Any] = {}  # the monitor's newest status
        self.auto: dict[str, Any] | None = None  # an armed canary check: models and counts at its start
        self.events: deque = deque(maxlen=50)
        self.ops: queue.Queue = queue.Queue()
        block = zenoh.CongestionControl.BLOCK  # an assignment is small and rare: never dropped
        self.publisher = session.declare_publisher(p.MODEL_ASSIGNMENT_KEY, congestion_control=block)
        self.last_put = 0.0
        session.declare_queryable(p.MODEL_ASSIGNMENT_KEY, self._answer_assignment)
        session.declare_queryable(p.MODEL_CONTROL_KEY, self._answer_control)
        session.declare_subscriber(p.MONITOR_STATUS_KEY, self._on_monitor)
        session.liveliness().declare_subscriber(f"{p.LIVELINESS_PREFIX}/**", self._on_token, history=True)
        self.worker = threading.Thread(target=self._work, name="model-controller", daemon=True)
        self.worker.start()

    # -- what the stack knows ----------------------------------------------------------------------

    def _on_token(self, sample: Any) -> None:
        """A process of some version declared or dropped its token (Zenoh's thread: sets only)."""
        import zenoh

        key = str(sample.key_expr)
        instance = p.instance_from_liveliness_key(key)
        model = p.model_of_instance(instance)
        if not model:
            return
        with self.lock:
            tokens = self.tokens.setdefault(model, set())
            if sample.kind == zenoh.SampleKind.PUT:
                tokens.add((p.role_from_liveliness_key(key), instance))
            else:
                tokens.discard((p.role_from_liveliness_key(key), instance))

    def _on_monitor(self, sample: Any) -> None:
        try:
            self.monitor = p.decode_status(sample.payload.to_bytes())
        except p.ProtocolError:
            pass

    def warm(self, model: str) -> bool:
        """Every process of ``model`` has declared its token: its backbone and each head kind."""
        wanted = {"backbone", *(f"head/{kind}" for kind in self.plan.heads)}
        with self.lock:
            return wanted <= {role for role, _ in self.tokens.get(model, set())}

    def model_for(self, robot: str) -> str:
        a = self.assignment
        return "" if a is None else a.rule.model_for(robot)

    def status(self) -> dict[str, Any]:
        with self.lock:
            a = self.assignment
            rule = a.rule if a is not None else None
            versions = []
            for model, run in self.running.items():
                state = "draining" if run.stop_at is not None else "starting"
                if model == self.standby() and run.stop_at is None:
                    state = "standby"
                if rule is not None and model == rule.stable:
                    state = "stable"
                elif rule is not None and model == rule.canary:
                    state = "canary"
                versions.append({**run.version.as_dict(), "state": state, "processes": list(run.processes)})
            robots = sorted(self.monitor.get("robots", {}))
            return {
                "repository": str(self.root),
                "assignment": None if a is None else {"epoch": a.epoch, "since_ns": a.since_ns, **a.rule.as_dict()},
                "versions": versions,
                "previous": self.standby(),
                "auto_rollback": None if self.auto is None else {k: v for k, v in self.auto.items() if k != "start"},
                "robots": {robot: self.model_for(robot) for robot in robots},
                "models": self.monitor.get("models", {}),
                "events": list(self.events),
            }

    def _event(self, text: str) -> None:
        log.info("%s", text)
        self.events.append({"sent_ns": p.now_ns(), "message": text})

    # -- queries -----------------------------------------------------------------------------------

    def _answer_assignment(self, query: Any) -> None:
        a = self.assignment
        try:
            if a is not None:
                query.reply(p.MODEL_ASSIGNMENT_KEY, p.encode_assignment(a))
        finally:
            query.drop()

    def _answer_control(self, query: Any) -> None:
        """list/status answered here; deploy/rollback queued for the worker, which answers."""
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            request = p.decode_model_request(payload)
        except p.ProtocolError as err:
            query.reply_err(p.encode_reply_error(err.code, err.reason))
            query.drop()
            return
        if request.op in ("deploy", "rollback"):
            self.ops.put((request, query, "asked"))
            return
        try:
            if request.op == "list":
                served = set(self.running)
                versions = [{**v.as_dict(), "served": str(v.model) in served} for v in scan_repository(self.root)]
                query.reply(p.MODEL_CONTROL_KEY, p.encode_status({"repository": str(self.root), "versions": versions}))
            else:
                query.reply(p.MODEL_CONTROL_KEY, p.encode_status(self.status()))
        finally:
            query.drop()

    def _work(self) -> None:
        while True:
            request, query, why = self.ops.get()
            try:
                if request.op == "deploy":
                    self.deploy(request)
                else:
                    self.rollback(why)
                query.reply(p.MODEL_CONTROL_KEY, p.encode_status(self.status()))
            except RepositoryError as err:
                query.reply_err(p.encode_reply_error("model", str(err)))
            except Exception as err:  # the controller must outlive any one command
                log.exception("model command %s failed", request.op)
                query.reply_err(p.encode_reply_error("internal", f"{type(err).__name__}: {err}"))
            finally:
                query.drop()

    # -- versions ------------------------------------------------------------------------------------

    def ensure_running(self, version: RepoVersion) -> None:
        """Start ``version``'s processes unless they run, and wait until every one is up;
        RepositoryError (its processes stopped again) when one exits or the wait times out."""
        model = str(version.model)
        with self.lock:
            run = self.running.get(model)
            if run is not None:
                run.stop_at = None  # assigned again: it no longer drains
            else:
                commands = self.plan.version_commands(version.model, version.path)
                for name, command in commands.items():
                    self.group.start(name, command)
                self.running[model] = run = Running(version, list(commands))
                self._event(f"started {model}: {', '.join(commands)}")
        deadline = time.monotonic() + WARM_TIMEOUT_S
        while not self.warm(model):
            with self.lock:
                dead = [s for s in self.group.services if s.name in run.processes and not s.running]
            if dead or time.monotonic() > deadline:
                why = f"{dead[0].name} exited (code {dead[0].process.returncode})" if dead else "it did not come up"
                tail = dead[0].log_tail(5) if dead else ""
                self.stop_version(model)
                raise RepositoryError(f"{model} was not deployed: {why} while warming up; no robot moved" +
                                      (f"\n{tail}" if tail else ""))  # fmt: skip
            time.sleep(0.05)

    def stop_version(self, model: str) -> None:
        """Stop ``model``'s processes for good (they leave the group first, so nothing restarts
        them; the wait for them to exit holds no lock)."""
        with self.lock:
            run = self.running.pop(model, None)
            if run is None:
                return
            services = [self.group.detach(name) for name in run.processes if self.group.has(name)]
        for service in services:
            self.group.stop(service)
        self._event(f"stopped {model}")

    def assign(self, rule: p.Rule) -> p.Assignment:
        """Publish ``rule`` for the scans stamped ``ROLLOUT_LEAD_S`` from now, and wait until then;
        versions it leaves without robots drain and stop."""
        with self.lock:
            before = self.assignment
            epoch = 1 if before is None else before.epoch + 1
            since = p.now_ns() + int(ROLLOUT_LEAD_S * 1e9) if before is not None else 0
            self.assignment = p.Assignment(epoch, rule, since, None if before is None else before.rule)
            self._put()
            for model, run in self.running.items():
                if model not in rule.models() and model != self.standby() and run.stop_at is None:
                    run.stop_at = time.monotonic() + ROLLOUT_LEAD_S + DRAIN_S
        time.sleep(max(0.0, (since - p.now_ns()) / 1e9))
        self._event(f"assignment {epoch}: {describe(rule)}")
        return self.assignment

    def standby(self) -> str:
        """The version kept running for a quick ``rollback`` after ``--all`` ("" when none)."""
        return self.history[-1] if self.history else ""

    def _put(self) -> None:
        self.publisher.put(p.encode_assignment(self.assignment))
        self.last_put = time.monotonic()

    # -- commands ------------------------------------------------------------------------------------

    def serve_first(self, version: RepoVersion) -> None:
        """The stack's first version: every robot on it."""
        self.ensure_running(version)
        self.assign(p.Rule(str(version.model)))

    def deploy(self, request: p.ModelRequest) -> None:
        try:
            model = p.ModelRef.parse(request.model)
            rule = self.assignment.rule if self.assignment is not None else None
            robots = frozenset(p.check_robot_id(r) for r in request.robots)
            if not request.all and not robots and not request.fraction:
                raise RepositoryError("deploy to which robots? give --robots, --fraction or --all")
            if request.all and (robots or request.fraction):
                raise RepositoryError("--all moves every robot; it takes no --robots or --fraction")
        except (ValueError, p.ProtocolError) as err:
            raise RepositoryError(str(err)) from None
        if rule is None:
            raise RepositoryError("the stack is still starting its first version")
        if str(model) == rule.stable:
            raise RepositoryError(f"{model} is already the stable version")
        version = checked_version(scan_repository(self.root), model)
        self.ensure_running(version)
        if request.all:
            self.auto = None
            self.history.append(rule.stable)
            self.assign(p.Rule(str(model)))
        else:
            canary = p.Rule(rule.stable, str(model), robots, request.fraction)
            self.assign(canary)
            self.auto = self._arm(canary) if request.auto_rollback else None

    def rollback(self, why: str) -> None:
        """The canary's robots back to the stable version; without a canary, every robot back to
        the version stable before the current one."""
        rule = self.assignment.rule if self.assignment is not None else None
        if rule is None:
            raise RepositoryError("nothing is served yet")
        self.auto = None
        if rule.canary:
            self.assign(p.Rule(rule.stable))
            self._event(f"rolled back canary {rule.canary} ({why})")
            return
        if not self.history:
            raise RepositoryError(f"{rule.stable} is the first version served: there is nothing to roll back to")
        previous = p.ModelRef.parse(self.history[-1])
        self.ensure_running(checked_version(scan_repository(self.root), previous))
        self.history.pop()
        self.assign(p.Rule(str(previous)))
        self._event(f"rolled back {rule.stable} to {previous} ({why})")

    # -- auto-rollback -------------------------------------------------------------------------------

    def _counts(self, model: str) -> dict[str, Any]:
        stats = self.monitor.get("models", {}).get(model, {})
        p99 = stats.get("e2e_policy", {}).get("p99")
        return {"actions": stats.get("actions", 0), "bad": stats.get("misses", 0) + stats.get("errors", 0), "p99": p99}

    def _arm(self, rule: p.Rule) -> dict[str, Any]:
        start = {model: self._counts(model) for model in (rule.stable, rule.canary)}
        return {"canary": rule.canary, "stable": rule.stable, "start": start, "check": dataclasses.asdict(self.check)}

    def _canary_verdict(self) -> str | None:
        auto = self.auto
        if auto is None:
            return None
        with self.lock:
            run = self.running.get(auto["canary"])
            names = run.processes if run is not None else []
            dead = [s.name for s in self.group.services if s.name in names and not s.running]
        if dead:
            return f"{dead[0]} died"
        since = {}
        for model in (auto["canary"], auto["stable"]):
            now, start = self._counts(model), auto["start"][model]
            since[model] = {**now, "actions": now["actions"] - start["actions"], "bad": now["bad"] - start["bad"]}
        return self.check.verdict(since[auto["canary"]], since[auto["stable"]])

    # -- the loop ------------------------------------------------------------------------------------

    def tick(self) -> None:
        """Every 0.2 s from the supervising loop: stop drained versions, put the assignment
        again now and then, and roll a failing canary back (on the worker thread)."""
        now = time.monotonic()
        with self.lock:
            drained = [m for m, run in self.running.items() if run.stop_at is not None and now >= run.stop_at]
            if self.assignment is not None and now - self.last_put >= REPUBLISH_S:
                self._put()
        for model in drained:
            threading.Thread(target=self.stop_version, args=(model,), name=f"stop {model}", daemon=True).start()
        why = self._canary_verdict()
        if why is not None:
            self.auto = None
            self._event(f"canary failing: {why}; rolling it back")
            self.ops.put((p.ModelRequest("rollback"), _NoReply(), f"automatic: {why}"))


class _NoReply:
    """The query object of a command the controller gives itself (an automatic rollback)."""

    def reply(self, *args: Any) -> None:
        pass

    reply_err = reply

    def drop(self) -> None:
        pass


def describe(rule: p.Rule) -> str:
    """One line for a log or a terminal: which robots each version serves."""
    if not rule.canary:
        return f"every robot on {rule.stable}"
    picked = [f"robots {', '.join(sorted(rule.robots))}"] if rule.robots else []
    picked += [f"{100 * rule.fraction:g} % of robots"] if rule.fraction else []
    return f"{' and '.join(picked)} on canary {rule.canary}, the rest on {rule.stable}"


def controller_options(plan: StackPlan) -> Any:
    """The controller's Zenoh session: the stack's hub (listening on the endpoint) without a
    router; a client of the router with the controller's identity when secure."""
    from server.security.layout import SecurityDir
    from server.transport import ZenohOptions

    if plan.security is not None:
        identity = SecurityDir(plan.security).config("controller")
        return ZenohOptions(mode="client", connect=[plan.endpoint], config_file=identity)
    return ZenohOptions(mode="peer", listen=[plan.endpoint], config_file=plan.zenoh_config)


def run_models_up(
    plan: StackPlan,
    serve: p.ModelRef | None,
    stop: threading.Event,
    policy: RestartPolicy = RestartPolicy(),
    check: CanaryCheck = CanaryCheck(),
) -> int:
    """`pact up --models`: the controller (the hub), monitor and gateway, then the first version;
    supervise until ``stop``. Returns 0 on a requested stop, 1 when a server exited for good."""
    from server.transport import open_session

    first = first_version(plan.models, serve)
    with ServiceGroup(None, grace_s=10.0) as group:
        names = plan.names()
        if names and names[0] == "router":
            group.start("router", plan.command("router"))
            time.sleep(0.5)  # let the router bind before the others connect
        session = open_session(controller_options(plan))
        try:
            controller = ModelController(plan, group, session, check)
            for name in names:
                if name != "router":
                    log.info("started %s (pid %d)", name, group.start(name, plan.command(name)).process.pid)
            controller.serve_first(first)
            restarts = Restarts(policy)
            while not stop.wait(0.2):
                with controller.lock:
                    if not restarts.tick(group):
                        return 1
                controller.tick()
            return 0
        finally:
            session.close()
