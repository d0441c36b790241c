"""Authenticated, encrypted serving (docs/security.md): the CA and certificates (``certs``), who
may use which key expression (``acl``), the Zenoh configs of one deployment (``layout``), the
gateway's bearer token (``token``) and `pact security init` (``cli``)."""
