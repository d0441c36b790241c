"""Authenticated, encrypted serving (docs/security.md): the CA and certificates (``certs``), who
may use which key expression (``acl``), the files and Zenoh configs of one deployment
(``layout``), issuing them (``deployment``, `pact security init` in ``cli``) and the gateway's
bearer token (``token``)."""
