"""HTTP gateway for tooling: /predict, /healthz, /v2/health/{live,ready}, /metrics, /model(s) (FastAPI under uvicorn).

It holds no model: ``/predict`` asks the running backbone (``pact/service/backbone/predict``)
for the window's embeddings and then every head's queryable for its output, over Zenoh. Bodies
are JSON or msgpack (``Content-Type: application/msgpack``); answers are JSON unless the client
sends ``Accept: application/msgpack``. Bad input answers 4xx with a reason; a backbone or head
that does not answer is a 503 with the reason, never a 500; the OpenAPI schema documents every
status, body model and content type. With a bearer token (required
beyond loopback, :mod:`server.security.token`) every route but the health probes (``/healthz``,
``/v2/health/*``) and the schema (``/openapi.json``) answers 401 without it, and the interactive
docs pages are off. ``/v2/health/ready`` follows KServe/Triton: ready
when the backbone and every head kind are live.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import hmac
import json
import logging
import time
from collections.abc import Sequence
from contextlib import asynccontextmanager
from typing import Annotated, Any, Literal

import msgpack
import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.middleware.trustedhost import TrustedHostMiddleware
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel, Field, ValidationError, WithJsonSchema, field_validator, model_validator

from server import protocol as p
from sim.scanners import SERVED

log = logging.getLogger("pact.server.gateway")

MSGPACK = "application/msgpack"
# Bounds the schema states, so a body is refused before it is read into a model: no model's window
# is near MAX_STEPS long, and no served scanner has more beams than SERVED's.
MAX_STEPS = 64
MAX_ACTION_DIM = 16
MAX_CONCURRENT = 64  # /predict calls in flight; more answer 503 at once (each holds a thread and queries)
# Host names a token-less gateway answers to: it binds loopback, and a browser page on another
# site that resolves its own name to 127.0.0.1 (DNS rebinding) must not reach it.
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")

Beams = Annotated[list[float], Field(min_length=1, max_length=SERVED.max_beams)]
ActionRow = Annotated[list[float], Field(min_length=1, max_length=MAX_ACTION_DIM)]
# JSON carries a frame as base64 (OpenAPI's ``format: byte``); msgpack as bin.
Frame = Annotated[bytes, WithJsonSchema({"type": "string", "format": "byte", "contentEncoding": "base64"})]


class PrometheusText(PlainTextResponse):
    """The Prometheus text format's content type, so the OpenAPI schema names it for /metrics."""

    media_type = CONTENT_TYPE_LATEST


class PredictRequest(BaseModel):
    """A window of T <= K steps, oldest first. ``actions[t]`` is the action applied after scan
    t-1 (as in a scan message; row 0 is ignored), or null when the robot sent no command that
    step (a scan's empty ``action``: commanded otherwise than the model acts, or driven by
    something else). Ranges may hold NaN and +-Infinity (REP 117).

    Across fields (422 otherwise): ``ranges`` and ``actions`` have the same T rows, each field's
    rows one length; T is at most the model's K (``bad_shape``), a ``ranges`` row has the model's
    beam count (``beam_count``) and an ``actions`` row its action size; ``actions`` rows from 1
    on are finite. A body with ``images`` is an ImagePredictRequest instead."""

    ranges: list[Beams] = Field(..., min_length=1, max_length=MAX_STEPS, description="[T][num_beams] metres")
    actions: list[ActionRow | None] = Field(
        ..., min_length=1, max_length=MAX_STEPS, description="[T][action_dim]; a null row: no command sent"
    )

    @model_validator(mode="after")
    def rectangular(self) -> PredictRequest:
        if len(self.ranges) != len(self.actions):
            raise ValueError(f"ranges has {len(self.ranges)} steps but actions has {len(self.actions)}")
        if len({len(row) for row in self.ranges}) != 1:
            raise ValueError("ranges rows must all have the same length")
        if len({len(row) for row in self.actions if row is not None}) > 1:
            raise ValueError("actions rows must all have the same length (or be null)")
        return self

    def action_array(self) -> np.ndarray:
        """[T, action_dim] float32 as the predict request carries it: a null row as NaN (none
        sent), and [T, 0] when no row sent a command."""
        width = next((len(row) for row in self.actions if row is not None), 0)
        rows = [[np.nan] * width if row is None else row for row in self.actions]
        return np.array(rows, np.float32).reshape(len(rows), width)


class ImagePredictRequest(BaseModel):
    """A window of T <= K camera frames, oldest first, for a backbone serving an rgb bundle.
    ``actions[t]`` is the action index applied after frame t-1 (entry 0 is ignored).

    Across fields (422 otherwise): ``images`` and ``actions`` have the same T entries, T at
    most the model's K; ``width`` and ``height`` are the model's image size and every frame's
    (``image_size``); ``actions`` from entry 1 on are indices below the model's action count."""

    images: list[Frame] = Field(
        ...,
        min_length=1,
        max_length=MAX_STEPS,
        description="[T] compressed frames: base64 strings in JSON, bin in msgpack",
    )
    encoding: Literal["png", "jpeg"] = "png"
    width: int = Field(..., ge=1, description="frame width in pixels (the model's image_size)")
    height: int = Field(..., ge=1, description="frame height in pixels (the model's image_size)")
    actions: list[int | None] = Field(
        ..., max_length=MAX_STEPS, description="[T] action index applied after frame t-1; entry 0 ignored"
    )

    @field_validator("images", mode="before")
    @classmethod
    def base64_in_json(cls, images: Any) -> Any:
        """JSON has no bytes: frames arrive base64-encoded there (msgpack sends bin as is)."""
        if isinstance(images, list):
            try:
                return [base64.b64decode(i, validate=True) if isinstance(i, str) else i for i in images]
            except binascii.Error as err:
                raise ValueError(f"images must be base64 strings in JSON: {err}") from None
        return images

    @model_validator(mode="after")
    def one_action_per_frame(self) -> ImagePredictRequest:
        if len(self.images) != len(self.actions):
            raise ValueError(f"images has {len(self.images)} frames but actions has {len(self.actions)}")
        return self

    def to_protocol(self) -> p.ImagePredictRequest:
        frames = [
            p.Image(t, 0, self.encoding, self.width, self.height, data, None if t == 0 else self.actions[t])
            for t, data in enumerate(self.images)
        ]
        return p.ImagePredictRequest(frames)


class Pose(BaseModel):
    x: float
    y: float
    theta: float
    delta: list[float] = Field(..., description="last step's (dx, dy, dtheta) in the previous step's frame")
    steps: int


class OccupancyMap(BaseModel):
    size: int
    extent_m: float
    occupancy: list[list[int]] = Field(..., description="percent 0..100, row-major as the mapping head outputs")
    observed: list[list[bool]] | None = Field(
        None, description="the cells a scan the head holds observed (a head that remembers scans); the rest are guessed"
    )


def map_response(grid: p.MapOut) -> OccupancyMap:
    observed = None if grid.observed is None else grid.observed.tolist()
    return OccupancyMap(
        size=grid.occupancy.shape[0], extent_m=grid.extent_m, occupancy=grid.occupancy.tolist(), observed=observed
    )


class PredictResponse(BaseModel):
    step: int = Field(..., description="index of the last step in the window")
    state_embedding: list[float] = Field(..., description="X(s_t) of the last step")
    action: list[float] | None = Field(None, description="continuous: the action; discrete: the logits")
    action_index: int | None = Field(None, description="discrete bundles: the chosen action (argmax)")
    pose: Pose | None = Field(None, description="integrated over the window from (0, 0, 0)")
    map: OccupancyMap | None = None
    missing_heads: list[str] = Field(default_factory=list, description="heads that did not answer in time")
    latency_ms: float


WINDOW_SCHEMA = {"oneOf": [PredictRequest.model_json_schema(), ImagePredictRequest.model_json_schema()]}


class Health(BaseModel):
    ok: bool
    backbone: list[str]
    heads: dict[str, list[str]]
    monitor: list[str]


class ServedVersion(BaseModel):
    """One model version the stack runs."""

    model: str = Field(..., description='NAME/VERSION ("" for a bundle exported without one)')
    state: str = Field(..., description="stable, canary, draining (no robot left; stopping) or starting")
    trunk: str = Field(..., description="the trunk id its backbone stamps on embeddings")
    content_sha256: str
    processes: list[str]


class ModelAssignment(BaseModel):
    """Which robots each version serves: every robot ``stable``, except the canary's."""

    epoch: int
    stable: str
    canary: str
    robots: list[str] = Field(..., description="canary robots named")
    fraction: float = Field(..., description="canary share of the other robots, picked by hash")
    since_ns: int = Field(..., description="scans stamped from here on follow this assignment")


class ModelsServed(BaseModel):
    """What the stack serves, for which robots (GET /models)."""

    repository: str | None = Field(..., description="`pact up --models DIR`'s DIR; null for a stack of one bundle")
    assignment: ModelAssignment | None
    versions: list[ServedVersion]
    robots: dict[str, str] = Field(..., description="each robot the monitor sees -> the version serving it")
    previous: str = Field(..., description="what `pact model rollback` returns every robot to")


class Liveness(BaseModel):
    live: bool


class Readiness(BaseModel):
    ready: bool


class ErrorBody(BaseModel):
    detail: str = Field(..., description="what was wrong, for a person")


class ValidationIssue(BaseModel):
    """One schema problem: where and what, without the input (a 422 never echoes the body back)."""

    type: str
    loc: list[str | int]
    msg: str


class ValidationErrorBody(BaseModel):
    detail: list[ValidationIssue] | str = Field(
        ..., description="the body's schema problems, or the backbone's ``code: reason`` (e.g. beam_count)"
    )


# JSON whatever the route's own content type (/metrics): ErrorBody's schema is in the document
# through the routes that use it as a model.
UNAUTHORIZED = {
    401: {
        "description": "missing or wrong bearer token (a gateway started with one)",
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}},
    }
}
NO_ANSWER = {
    503: {
        "model": ErrorBody,
        "description": "the backbone or a head did not answer within the timeout, or (/predict) "
        f"{MAX_CONCURRENT} calls are already in flight (Retry-After)",
    }
}
PREDICT_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "JSON, or msgpack with `Accept: application/msgpack`",
        "content": {MSGPACK: {"schema": {"$ref": "#/components/schemas/PredictResponse"}}},
    },
    400: {"model": ErrorBody, "description": "the body is not valid JSON or msgpack"},
    413: {"model": ErrorBody, "description": "the body is over the gateway's limit (4 MiB by default)"},
    415: {"model": ErrorBody, "description": "Content-Type is neither application/json nor application/msgpack"},
    422: {"model": ValidationErrorBody, "description": "the window breaks the schema or a cross-field rule"},
    **NO_ANSWER,
}


def bearer_guard(token: str | None) -> list[Any]:
    """The routes' dependencies: with a token, the request must carry ``Authorization: Bearer
    <token>`` (compared in constant time); without one (loopback only) none, so the schema asks
    for no token either."""
    if token is None:
        return []
    scheme = HTTPBearer(auto_error=False, description="the gateway's token (--token-file or $PACT_GATEWAY_TOKEN)")

    def check(credentials: HTTPAuthorizationCredentials | None = Depends(scheme)) -> None:
        given = credentials.credentials if credentials is not None else ""
        if not hmac.compare_digest(given.encode(), token.encode()):
            raise HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})

    return [Depends(check)]


async def read_limited(request: Request, max_bytes: int) -> bytes:
    """The body, read until ``max_bytes`` and no further (413): a chunked body names no length."""
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > max_bytes:
            raise HTTPException(413, f"body is over the limit of {max_bytes} bytes")
    return bytes(body)


def create_app(
    zenoh_options: Any,
    timeout_s: float = 2.0,
    max_body_bytes: int = p.MAX_PREDICT_BYTES,
    token: str | None = None,
    trusted_hosts: Sequence[str] = LOOPBACK_HOSTS,
    max_concurrent: int = MAX_CONCURRENT,
) -> FastAPI:
    """The gateway app; its Zenoh session opens at start-up (after uvicorn is running).
    ``token``: the bearer token every route but the health probes and the schema requires (None: none required,
    and then only requests to ``trusted_hosts`` are answered)."""
    from prometheus_client import CollectorRegistry, Histogram, generate_latest

    from server import metrics as m
    from server.process import instance_id
    from server.transport import close_within, open_session

    me = instance_id("gateway")
    registry = CollectorRegistry()
    requests = Histogram(m.GATEWAY_REQUESTS, "requests by route and status", ["path", "status"], registry=registry)
    registry.register(m.Collected(lambda: [m.build_info([("gateway", me, m.VERSION, "")])]))
    state: dict[str, Any] = {}

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        session = open_session(zenoh_options)
        state["session"] = session
        state["token"] = session.liveliness().declare_token(p.liveliness_key("gateway", me))
        try:
            yield
        finally:
            state["token"].undeclare()
            close_within(session)

    # With a token (a gateway on the network) no interactive docs pages; the schema stays public.
    pages = {} if token is None else {"docs_url": None, "redoc_url": None}
    app = FastAPI(title="PACT gateway", version=str(p.SCHEMA_VERSION), lifespan=lifespan, **pages)
    guard = bearer_guard(token)
    unauthorized = UNAUTHORIZED if token is not None else {}
    in_flight = asyncio.Semaphore(max_concurrent)

    @app.middleware("http")
    async def limit_and_time(request: Request, call_next):
        start = time.perf_counter()
        length = request.headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > max_body_bytes:
            response: Response = JSONResponse(
                {"detail": f"body is {length} bytes; the limit is {max_body_bytes}"}, status_code=413
            )
        else:
            response = await call_next(request)
        route = request.scope.get("route")  # the route template, so label values stay bounded
        requests.labels(getattr(route, "path", "unmatched"), str(response.status_code)).observe(
            time.perf_counter() - start
        )
        return response

    if token is None:  # added last, so it runs first: a foreign Host header is answered 400
        app.add_middleware(TrustedHostMiddleware, allowed_hosts=list(trusted_hosts))

    def query(key: str, payload: bytes | None = None) -> bytes:
        """The first good reply to a Zenoh query, or an HTTPException saying what went wrong."""
        replies = state["session"].get(key, payload=payload, timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            err = p.decode_reply_error(reply.err.payload.to_bytes())
            if err is None:  # Zenoh's (a timeout), not the server's: no answer
                break
            raise HTTPException(422 if err.code != "garbage" else 400, f"{err.code}: {err.reason}")
        raise HTTPException(503, f"no answer on {key} within {timeout_s:.1f} s (is it running? see /healthz)")

    def predict_window(window: PredictRequest | ImagePredictRequest) -> PredictResponse:
        start = time.perf_counter()
        if isinstance(window, ImagePredictRequest):
            request = p.encode_image_predict_request(window.to_protocol())
        else:
            ranges = np.asarray(window.ranges, np.float32)
            request = p.encode_predict_request(p.PredictRequest(ranges=ranges, actions=window.action_array()))
        embedding_bytes = query(p.BACKBONE_PREDICT_KEY, request)
        embedding = p.decode_embedding(embedding_bytes)
        session = state["session"]
        pending = {
            head: session.get(p.head_predict_key(head), payload=embedding_bytes, timeout=timeout_s)
            for head in p.HEAD_KINDS
        }
        outputs, missing = {}, []
        for head, replies in pending.items():
            reply = next((r for r in replies if r.ok is not None), None)
            if reply is None:
                missing.append(head)
            else:
                outputs[head] = p.DECODERS[head](reply.ok.payload.to_bytes())
        pose = outputs.get("odometry")
        grid = outputs.get("mapping")
        return PredictResponse(
            step=embedding.step,
            state_embedding=embedding.states[-1].tolist(),
            action=outputs["policy"].action.tolist() if "policy" in outputs else None,
            action_index=outputs["policy"].index if "policy" in outputs else None,
            pose=Pose(x=pose.x, y=pose.y, theta=pose.theta, delta=list(pose.delta), steps=pose.steps) if pose else None,
            map=map_response(grid) if grid else None,
            missing_heads=missing,
            latency_ms=(time.perf_counter() - start) * 1e3,
        )

    @app.post(
        "/predict",
        response_model=PredictResponse,
        dependencies=guard,
        responses={**PREDICT_RESPONSES, **unauthorized},
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    "application/json": {"schema": WINDOW_SCHEMA},
                    MSGPACK: {"schema": WINDOW_SCHEMA},
                },
            }
        },
    )
    async def predict(request: Request):
        """Embeddings of the window's last step and every head's output, from the running servers.
        A LaserScan window (``ranges``) or, for an rgb bundle, a window of frames (``images``)."""
        media_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if media_type not in ("application/json", MSGPACK):
            raise HTTPException(415, f"Content-Type {media_type or '(none)'}: send application/json or {MSGPACK}")
        body = await read_limited(request, max_body_bytes)
        is_msgpack = media_type == MSGPACK
        try:
            data = msgpack.unpackb(body, raw=False) if is_msgpack else json.loads(body)
        except Exception as err:  # both parsers raise several types for garbage
            raise HTTPException(400, f"body is not valid {'msgpack' if is_msgpack else 'JSON'}: {err}") from None
        try:
            kind = ImagePredictRequest if isinstance(data, dict) and "images" in data else PredictRequest
            window = kind.model_validate(data)
        except ValidationError as err:
            raise HTTPException(
                422, err.errors(include_url=False, include_context=False, include_input=False)
            ) from None
        if in_flight.locked():
            raise HTTPException(503, f"{max_concurrent} calls in flight; retry", headers={"Retry-After": "1"})
        async with in_flight:
            result = await run_in_threadpool(predict_window, window)
        if MSGPACK in request.headers.get("accept", ""):
            return Response(msgpack.packb(result.model_dump(), use_bin_type=True), media_type=MSGPACK)
        return result

    def stack_health() -> Health:
        """Which backbone, head and monitor processes are alive (their Zenoh liveliness tokens)."""
        alive: dict[str, list[str]] = {}
        for reply in state["session"].liveliness().get(f"{p.LIVELINESS_PREFIX}/**", timeout=timeout_s):
            if reply.ok is not None:
                role, _, instance = str(reply.ok.key_expr)[len(p.LIVELINESS_PREFIX) + 1 :].rpartition("/")
                alive.setdefault(role, []).append(instance)
        health = Health(
            ok=bool(alive.get("backbone")) and all(alive.get(f"head/{h}") for h in p.HEAD_KINDS),
            backbone=sorted(alive.get("backbone", [])),
            heads={h: sorted(alive.get(f"head/{h}", [])) for h in p.HEAD_KINDS},
            monitor=sorted(alive.get("monitor", [])),
        )
        return health

    @app.get("/healthz", response_model=Health, responses={503: {"model": Health}})
    def healthz():
        """Which backbone, head and monitor processes are alive (their Zenoh liveliness tokens);
        503 unless the backbone and every head kind are."""
        health = stack_health()
        return health if health.ok else JSONResponse(health.model_dump(), status_code=503)

    @app.get("/v2/health/live", response_model=Liveness)
    def health_live() -> Liveness:
        """KServe/Triton liveness: this gateway process answers (restart it when it does not)."""
        return Liveness(live=True)

    @app.get("/v2/health/ready", response_model=Readiness, responses={503: {"model": Readiness}})
    def health_ready():
        """KServe/Triton readiness: the backbone and every head kind are live, so /predict can be
        answered; 503 (send no traffic yet) otherwise."""
        ready = Readiness(ready=stack_health().ok)
        return ready if ready.ready else JSONResponse(ready.model_dump(), status_code=503)

    @app.get("/model", dependencies=guard, responses={**unauthorized, **NO_ANSWER})
    def model() -> dict[str, Any]:
        """The manifest of the bundle the running backbone serves."""
        return p.decode_status(query(p.BACKBONE_MODEL_KEY))["manifest"]

    @app.get("/models", response_model=ModelsServed, dependencies=guard, responses={**unauthorized, **NO_ANSWER})
    def models() -> ModelsServed:
        """What is served and for which robots: a model repository's versions and its assignment
        (`pact up --models`, docs/server.md), or the one bundle of a stack of one."""
        from export.identity import content_sha256, model_ref, trunk_id

        request = p.encode_model_request(p.ModelRequest("status"))
        replies = [r for r in state["session"].get(p.MODEL_CONTROL_KEY, payload=request, timeout=timeout_s) if r.ok]
        if replies:
            status = p.decode_status(replies[0].ok.payload.to_bytes())
            return ModelsServed(**{field: status[field] for field in ModelsServed.model_fields})
        manifest = p.decode_status(query(p.BACKBONE_MODEL_KEY))["manifest"]
        only = ServedVersion(model=model_ref(manifest), state="stable", trunk=trunk_id(manifest),
                             content_sha256=content_sha256(manifest), processes=[])  # fmt: skip
        return ModelsServed(repository=None, assignment=None, versions=[only], robots={}, previous="")

    @app.get("/metrics", response_class=PrometheusText, dependencies=guard, responses=unauthorized)
    def metrics() -> PrometheusText:
        """Prometheus metrics of the gateway itself (the monitor serves the serving stages')."""
        return PrometheusText(generate_latest(registry))

    return app


def run_gateway(zenoh_options: Any, host: str, port: int, timeout_s: float, token: str | None = None) -> None:
    """Serve until stopped; says at start-up whether requests need the bearer token."""
    import uvicorn

    from server.transport import end_process

    if token is None:
        log.warning("gateway on %s:%d without a bearer token: anyone on this host may call it", host, port)
    else:
        log.info("gateway on %s:%d: the health probes and the schema are open; the rest requires the bearer token",
                 host, port)  # fmt: skip
    app = create_app(zenoh_options, timeout_s=timeout_s, token=token)
    try:
        uvicorn.run(app, host=host, port=port, log_level="info")
    finally:
        end_process()
