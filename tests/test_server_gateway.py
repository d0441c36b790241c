"""The gateway's HTTP surface with FastAPI's TestClient: request validation (400/413/415/422),
the OpenAPI schema that documents every answer, and the health routes, on the real app with a
real Zenoh session (on a loopback port of its own, nothing else on it). What needs the model's
answer (a window of the wrong beam count, a 200) is tested against a running stack in
test_server_integration.py."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient

from server import gateway
from server import protocol as p
from server.transport import ZenohOptions
from sim.scanners import SERVED

ALONE = ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=[])  # a session with no stack to ask


@pytest.fixture(scope="module")
def client():
    app = gateway.create_app(ALONE, timeout_s=0.2)
    with TestClient(app, base_url="http://127.0.0.1") as c:  # runs the lifespan: the session opens and closes
        yield c


@pytest.fixture(scope="module")
def guarded():
    """A gateway with a bearer token (what binding beyond loopback requires)."""
    with TestClient(gateway.create_app(ALONE, timeout_s=0.2, token="t" * 24), base_url="http://10.0.0.5") as c:
        yield c


@pytest.fixture(scope="module")
def openapi(client) -> dict:
    return client.get("/openapi.json").json()


def assert_documented(openapi: dict, path: str, method: str, r) -> None:
    """``r``'s status is in the schema for the route, and its JSON body is the model named there."""
    documented = openapi["paths"][path][method]["responses"]
    assert str(r.status_code) in documented, f"{method} {path} answered {r.status_code}, not documented"
    assert r.headers["content-type"] == "application/json"
    model = documented[str(r.status_code)]["content"]["application/json"]["schema"]["$ref"].rsplit("/", 1)[-1]
    getattr(gateway, model).model_validate(r.json())


@pytest.mark.parametrize(
    "body, content_type, status",
    [
        (b"{not json", "application/json", 400),
        (b"\xc1", "application/msgpack", 400),
        (b'{"ranges": "x", "actions": [[0]]}', "application/json", 422),
        (b'{"ranges": [[1, 2], [1]], "actions": [[0], [0]]}', "application/json", 422),  # ragged
        (b'{"ranges": [[1], [1], [1]], "actions": [null, [0], [0, 1]]}', "application/json", 422),  # ragged
        (b"0" * (p.MAX_PREDICT_BYTES + 1), "application/json", 413),
        (b'{"ranges": [[1]], "actions": [[0]]}', "text/plain", 415),
        (b'{"ranges": [[1]], "actions": [[0]]}', "application/x-www-form-urlencoded", 415),  # curl -d
    ],
)
def test_predict_answers_4xx_with_a_reason(client, openapi, body, content_type, status):
    r = client.post("/predict", content=body, headers={"content-type": content_type})
    assert r.status_code == status, r.text
    assert r.json()["detail"]
    assert_documented(openapi, "/predict", "post", r)


def test_a_valid_window_with_no_backbone_running_is_a_documented_503(client, openapi):
    r = client.post("/predict", json={"ranges": [[1.0] * 720], "actions": [[0.0]]})
    assert r.status_code == 503 and r.json()["detail"]
    assert_documented(openapi, "/predict", "post", r)
    assert client.get("/v2/health/live").json() == {"live": True}
    ready = client.get("/v2/health/ready")
    assert ready.status_code == 503 and "503" in openapi["paths"]["/v2/health/ready"]["get"]["responses"]
    served = client.get("/models")  # neither a model controller nor a backbone answers
    assert served.status_code == 503 and served.json()["detail"]
    assert_documented(openapi, "/models", "get", served)


def test_the_openapi_schema_names_every_status_and_content_type(client, openapi):
    predict = openapi["paths"]["/predict"]["post"]
    assert {"200", "400", "413", "415", "422", "503"} <= set(predict["responses"])
    kinds = {"application/json", gateway.MSGPACK}
    assert set(predict["requestBody"]["content"]) == kinds == set(predict["responses"]["200"]["content"])
    assert str(predict["requestBody"]).count("Across fields") == 4  # the rules of both window kinds, twice
    metrics = openapi["paths"]["/metrics"]["get"]["responses"]["200"]["content"]
    assert set(metrics) == {client.get("/metrics").headers["content-type"]}
    assert "503" in openapi["paths"]["/model"]["get"]["responses"]


def test_a_token_less_gateway_asks_for_no_token_and_a_guarded_one_documents_it(client, openapi, guarded):
    """The schema says what the gateway does: no bearer scheme and no 401 without a token (the
    loopback gateway serves /model and /metrics to anyone on the host), both with one."""
    for path, method in (("/model", "get"), ("/metrics", "get"), ("/predict", "post")):
        assert (
            "security" not in openapi["paths"][path][method]
            and "401" not in openapi["paths"][path][method]["responses"]
        )
    schema = guarded.get("/openapi.json").json()
    for path, method in (("/model", "get"), ("/models", "get"), ("/metrics", "get"), ("/predict", "post")):
        assert schema["paths"][path][method]["security"] == [{"HTTPBearer": []}]
        assert "401" in schema["paths"][path][method]["responses"]
    assert guarded.get("/metrics").status_code == 401
    assert client.get("/metrics").status_code == 200


def test_a_chunked_body_over_the_limit_is_cut_at_the_limit(client, openapi):
    """No Content-Length to check first: the body is read until the limit and refused there."""

    def chunks():
        for _ in range(p.MAX_PREDICT_BYTES // 65536 + 2):
            yield b"0" * 65536

    r = client.post("/predict", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and "limit" in r.json()["detail"]
    assert_documented(openapi, "/predict", "post", r)


@pytest.mark.parametrize(
    "body",
    [
        {"ranges": [[1.0] * (SERVED.max_beams + 1)], "actions": [[0.0]]},  # more beams than any served scanner
        {"ranges": [[1.0]] * (gateway.MAX_STEPS + 1), "actions": [[0.0]] * (gateway.MAX_STEPS + 1)},
        {"ranges": [[1.0]], "actions": [[0.0] * (gateway.MAX_ACTION_DIM + 1)]},
    ],
)
def test_lists_have_a_maximum_length_and_a_422_never_echoes_the_input(client, openapi, body):
    r = client.post("/predict", json=body)
    assert r.status_code == 422, r.text
    assert_documented(openapi, "/predict", "post", r)
    assert all("input" not in issue for issue in r.json()["detail"]) and len(r.content) < 2000


def test_a_token_less_gateway_answers_only_to_loopback_host_names(client):
    """DNS rebinding: a page whose own name resolves to 127.0.0.1 sends its own Host header."""
    assert client.get("/v2/health/live", headers={"host": "evil.example:8000"}).status_code == 400
    assert client.get("/v2/health/live", headers={"host": "localhost:8000"}).status_code == 200


def test_calls_beyond_the_concurrency_limit_are_a_503_at_once():
    """A backbone that holds a query (never answers): the one call allowed waits its timeout, the
    next is refused at once rather than queued behind it."""
    from concurrent.futures import ThreadPoolExecutor

    import zenoh
    from server_fixtures import free_port, wait_until

    from server.transport import zenoh_config

    port = free_port()
    holder = zenoh.open(zenoh_config("peer", listen=[f"tcp/127.0.0.1:{port}"]))
    held = []
    holder.declare_queryable(p.BACKBONE_PREDICT_KEY, held.append)  # kept, never answered
    options = ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"])
    app = gateway.create_app(options, timeout_s=1.0, max_concurrent=1)
    window = {"ranges": [[1.0] * 720], "actions": [[0.0]]}
    try:
        with TestClient(app, base_url="http://127.0.0.1") as c, ThreadPoolExecutor(1) as pool:
            wait_until(lambda: list(holder.info.peers_zid()), 10, "the gateway's link to the held backbone")
            slow = pool.submit(c.post, "/predict", json=window)
            wait_until(lambda: held, 10, "the first call's query to reach the backbone")
            started = time.monotonic()
            busy = c.post("/predict", json=window)
            assert time.monotonic() - started < 0.5  # refused, not queued behind the first
            assert busy.status_code == 503 and "in flight" in busy.json()["detail"]
            assert busy.headers["retry-after"] == "1"
            assert slow.result().status_code == 503 and "no answer" in slow.result().json()["detail"]
    finally:
        held.clear()
        holder.close()


def test_the_image_schema_says_frames_are_base64_in_json(openapi):
    body = openapi["paths"]["/predict"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    (image,) = (kind["properties"]["images"]["items"] for kind in body["oneOf"] if "images" in kind["properties"])
    assert image["format"] == "byte" and image["contentEncoding"] == "base64"
