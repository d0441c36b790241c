"""The gateway's HTTP surface with FastAPI's TestClient: request validation (400/413/415/422),
the OpenAPI schema that documents every answer, and the health routes, on the real app with a
real Zenoh session (on a loopback port of its own, nothing else on it). What needs the model's
answer (a window of the wrong beam count, a 200) is tested against a running stack in
test_server_integration.py."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from server import gateway
from server import protocol as p
from server.transport import ZenohOptions


@pytest.fixture(scope="module")
def client():
    app = gateway.create_app(ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=[]), timeout_s=0.2)
    with TestClient(app) as c:  # runs the lifespan: the Zenoh session opens and closes with it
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


def test_the_openapi_schema_names_every_status_and_content_type(client, openapi):
    predict = openapi["paths"]["/predict"]["post"]
    assert {"200", "400", "401", "413", "415", "422", "503"} <= set(predict["responses"])
    kinds = {"application/json", gateway.MSGPACK}
    assert set(predict["requestBody"]["content"]) == kinds == set(predict["responses"]["200"]["content"])
    assert str(predict["requestBody"]).count("Across fields") == 4  # the rules of both window kinds, twice
    metrics = openapi["paths"]["/metrics"]["get"]["responses"]["200"]["content"]
    assert set(metrics) == {client.get("/metrics").headers["content-type"]}
    assert "503" in openapi["paths"]["/model"]["get"]["responses"]
