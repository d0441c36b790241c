"""The certificate authority of one deployment and the certificates it signs (``cryptography``).

One CA signs one certificate per identity: a server role (``backbone``, ``head``, ``monitor``,
``gateway``, ``router``) or a robot id. The common name is the identity, which is what the
router's access control matches (``cert_common_names``), and the subject alternative names are
the host names a peer dials, because Zenoh's TLS link checks the name it connected to.
Private keys are written with mode 0600: they are the identities.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from collections.abc import Sequence
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from server.security.layout import KeyPair

CA_NAME = "pact-ca"
CA_VALID_DAYS = 3650  # the CA outlives many renewals; its key stays offline between them
# Identities are short-lived: a stolen key is good for weeks, not years. `pact security renew`
# re-signs those that end within RENEW_WITHIN_DAYS (keeping their keys).
VALID_DAYS = 90
RENEW_WITHIN_DAYS = 30
# The router's names: loopback here, the compose service there (`--host` adds the LAN's).
ROUTER_HOSTS = ("localhost", "127.0.0.1", "router")


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _write_key(key: ec.EllipticCurvePrivateKey, path: Path) -> None:
    """PEM private key, created 0600 (never world-readable, not even for a moment)."""
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)


def _load_key(path: Path) -> ec.EllipticCurvePrivateKey:
    key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ValueError(f"{path} is not an EC private key")
    return key


def _validity(
    builder: x509.CertificateBuilder, valid_for: dt.timedelta, ca: x509.Certificate | None = None
) -> x509.CertificateBuilder:
    """From now (less 5 minutes of clock skew) for ``valid_for``, but never past ``ca``'s end: a
    leaf outliving its CA would only fail later, and less clearly."""
    now = dt.datetime.now(dt.UTC)
    end = now + valid_for
    if ca is not None:
        end = min(end, ca.not_valid_after_utc)
    return builder.not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(end)


def load_certificate(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def expires(path: Path) -> dt.datetime:
    """When the certificate at ``path`` stops being valid (UTC)."""
    return load_certificate(path).not_valid_after_utc


def check_ca_key(ca: KeyPair) -> None:
    """ValueError unless ``ca.private_key`` is the key of ``ca.certificate``."""
    if not ca.private_key.is_file():
        raise ValueError(f"no CA key at {ca.private_key}")
    public = (
        _load_key(ca.private_key)
        .public_key()
        .public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    )
    cert = load_certificate(ca.certificate).public_key()
    if public != cert.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo):
        raise ValueError(f"{ca.private_key} is not the key of {ca.certificate}")


def create_ca(pair: KeyPair, days: int = CA_VALID_DAYS) -> None:
    """A self-signed CA that may sign leaf certificates only (path length 0)."""
    pair.certificate.parent.mkdir(parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    builder = x509.CertificateBuilder().subject_name(_name(CA_NAME)).issuer_name(_name(CA_NAME))
    builder = builder.public_key(key.public_key()).serial_number(x509.random_serial_number())
    builder = _validity(builder, dt.timedelta(days=days))
    builder = builder.add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
    usage = dict.fromkeys(("content_commitment", "key_encipherment", "data_encipherment", "key_agreement"), False)
    builder = builder.add_extension(
        x509.KeyUsage(digital_signature=False, key_cert_sign=True, crl_sign=True, encipher_only=False,
                      decipher_only=False, **usage),
        critical=True,
    )  # fmt: skip
    pair.certificate.write_bytes(builder.sign(key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM))
    _write_key(key, pair.private_key)


def _alt_name(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def issue(
    ca: KeyPair,
    common_name: str,
    pair: KeyPair,
    hosts: Sequence[str] = (),
    valid_for: dt.timedelta = dt.timedelta(days=VALID_DAYS),
    keep_key: bool = False,
) -> None:
    """A certificate for ``common_name`` signed by ``ca``, usable as TLS server and client, with a
    fresh key (``keep_key``: the key already at ``pair``, a renewal); ``hosts`` (the router's)
    are the names a client may dial it by, which Zenoh checks (``verify_name_on_connect``)."""
    ca_cert = load_certificate(ca.certificate)
    pair.certificate.parent.mkdir(parents=True, exist_ok=True)
    key = _load_key(pair.private_key) if keep_key else ec.generate_private_key(ec.SECP256R1())
    builder = x509.CertificateBuilder().subject_name(_name(common_name)).issuer_name(ca_cert.subject)
    builder = builder.public_key(key.public_key()).serial_number(x509.random_serial_number())
    builder = _validity(builder, valid_for, ca_cert)
    builder = builder.add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
    builder = builder.add_extension(
        x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
    )
    if hosts:
        builder = builder.add_extension(x509.SubjectAlternativeName([_alt_name(h) for h in hosts]), critical=False)
    cert = builder.sign(_load_key(ca.private_key), hashes.SHA256())
    _write_atomically(pair.certificate, cert.public_bytes(serialization.Encoding.PEM))
    if not keep_key:
        _write_key(key, pair.private_key)


def renew(ca: KeyPair, pair: KeyPair, valid_for: dt.timedelta = dt.timedelta(days=VALID_DAYS)) -> None:
    """The certificate at ``pair`` signed again for ``valid_for`` from now: same key, name and
    host names (a process picks it up when it next opens its links)."""
    old = load_certificate(pair.certificate)
    common_name = old.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
    try:
        names = old.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        hosts = [str(n.value) for n in names]
    except x509.ExtensionNotFound:
        hosts = []
    issue(ca, str(common_name), pair, hosts, valid_for, keep_key=True)


def _write_atomically(path: Path, data: bytes) -> None:
    """A reader (a process opening a link) sees the old file or the new one, never half of one."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
