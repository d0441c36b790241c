"""`pact security init|renew` on a deployment directory (no servers): the CA key is needed only
to sign and is never replaced by a new CA, leaves never outlive their CA, renewal keeps keys,
`--chown` gives each identity to its container user."""

from __future__ import annotations

import datetime as dt
import os
import shutil

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from typer.testing import CliRunner

from pact.cli import build_app
from server.security.certs import create_ca, expires, issue, load_certificate
from server.security.layout import CONTAINER_UIDS, ROBOT_UID, KeyPair, SecurityDir


def security(*args: str):
    return CliRunner().invoke(build_app("security"), ["security", *args])


def signed_by(cert_path, ca_path) -> bool:
    cert, ca = load_certificate(cert_path), load_certificate(ca_path)
    try:
        ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
    except Exception:  # noqa: BLE001 - cryptography's InvalidSignature: not signed by this CA
        return False
    return True


def test_a_ca_whose_key_is_offline_is_used_with_ca_key_and_never_replaced(tmp_path):
    out, offline = tmp_path / "sec", tmp_path / "offline" / "ca.key"
    assert security("init", "--robots", "r1", "--out", str(out)).exit_code == 0
    layout = SecurityDir(out)
    ca_pem = layout.ca.certificate.read_bytes()
    offline.parent.mkdir()
    shutil.move(layout.ca.private_key, offline)  # as docs/security.md advises

    # Nothing to sign: configs are rewritten without the key.
    assert security("init", "--robots", "r1", "--out", str(out)).exit_code == 0
    # A new robot needs a signature: refused in one line, and the CA is untouched.
    refused = security("init", "--robots", "r1,r2", "--out", str(out))
    assert refused.exit_code == 2 and "--ca-key" in refused.output and "Traceback" not in refused.output
    assert layout.ca.certificate.read_bytes() == ca_pem and not layout.ca.private_key.exists()
    assert not layout.identity("r2").certificate.exists()
    # With the offline key it signs r2 with the same CA.
    done = security("init", "--robots", "r1,r2", "--out", str(out), "--ca-key", str(offline))
    assert done.exit_code == 0, done.output
    assert layout.ca.certificate.read_bytes() == ca_pem and signed_by(
        layout.identity("r2").certificate, layout.ca.certificate
    )
    # A key that is not the CA's is refused.
    wrong = tmp_path / "wrong.key"
    shutil.copy(layout.identity("r1").private_key, wrong)
    bad = security("init", "--robots", "r1,r2,r3", "--out", str(out), "--ca-key", str(wrong))
    assert bad.exit_code == 2 and "is not the key of" in bad.output


def test_a_leaf_never_outlives_its_ca(tmp_path):
    layout = SecurityDir(tmp_path)
    create_ca(layout.ca, days=10)
    issue(layout.ca, "r1", layout.identity("r1"), valid_for=dt.timedelta(days=400))
    assert expires(layout.identity("r1").certificate) == expires(layout.ca.certificate)


def test_renew_re_signs_what_ends_soon_and_keeps_keys(tmp_path):
    out = tmp_path / "sec"
    assert security("init", "--robots", "r1,r2", "--out", str(out)).exit_code == 0
    layout = SecurityDir(out)
    short = KeyPair(layout.identity("r1").certificate, layout.identity("r1").private_key)
    issue(layout.ca, "r1", short, valid_for=dt.timedelta(days=2))  # r1: two days left
    key, r2_before = short.private_key.read_bytes(), layout.identity("r2").certificate.read_bytes()

    result = security("renew", "--out", str(out), "--within", "7", "--days", "30")
    assert result.exit_code == 0 and "renewed r1" in result.output and "renewed r2" not in result.output
    assert short.private_key.read_bytes() == key  # the same key, re-signed
    left = expires(short.certificate) - dt.datetime.now(dt.UTC)
    assert dt.timedelta(days=29) < left <= dt.timedelta(days=30)
    name = load_certificate(short.certificate).subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value
    assert name == "r1" and signed_by(short.certificate, layout.ca.certificate)
    assert layout.identity("r2").certificate.read_bytes() == r2_before
    assert "nothing ends within" in security("renew", "--out", str(out), "--within", "7").output


@pytest.mark.skipif(os.geteuid() != 0, reason="chown to other users needs root")
def test_chown_gives_each_identity_to_its_container_user(tmp_path):
    out = tmp_path / "sec"
    assert security("init", "--robots", "r1", "--out", str(out), "--chown").exit_code == 0
    layout = SecurityDir(out)
    for name, uid in (*CONTAINER_UIDS.items(), ("r1", ROBOT_UID)):
        pair = layout.identity(name)
        assert pair.private_key.stat().st_uid == uid and pair.private_key.stat().st_mode & 0o077 == 0, name
    assert layout.ca.private_key.stat().st_uid == os.geteuid()  # the CA key stays with its owner


def test_the_routers_rate_limit_is_opt_in_and_kept_by_later_runs(tmp_path):
    import json

    out = tmp_path / "sec"
    router = lambda: json.loads((out / "router" / "zenoh.json5").read_text())  # noqa: E731
    assert security("init", "--robots", "r1", "--out", str(out)).exit_code == 0
    assert router()["downsampling"] == [] and router()["low_pass_filter"]  # sizes always, rates not
    assert security("init", "--robots", "r1", "--out", str(out), "--router-rate-limit", "160").exit_code == 0
    assert security("init", "--robots", "r1,r2", "--out", str(out)).exit_code == 0  # a later run keeps it
    (rule,) = router()["downsampling"]
    assert {(r["key_expr"], r["freq"]) for r in rule["rules"]} >= {("pact/r1/scan", 160.0), ("pact/r2/scan", 160.0)}
    assert security("init", "--robots", "r1,r2", "--out", str(out), "--router-rate-limit", "0").exit_code == 0
    assert router()["downsampling"] == []


def test_the_routers_certificate_names_the_host_its_endpoint_dials(tmp_path):
    from server.security.deployment import init_deployment

    layout = init_deployment(tmp_path / "sec", ["r1"], "tls/pact-router:7447", hosts=["10.1.2.3"])
    san = load_certificate(layout.identity("router").certificate).extensions.get_extension_for_class(
        x509.SubjectAlternativeName
    )
    names = set(san.value.get_values_for_type(x509.DNSName))
    assert {"pact-router", "localhost", "router"} <= names
    assert "10.1.2.3" in {str(ip) for ip in san.value.get_values_for_type(x509.IPAddress)}
