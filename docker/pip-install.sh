#!/bin/sh
# pip install inside an image build: trusts the CA bundle handed in as the build secret `ca`
# (a TLS-inspecting proxy), and installs from /wheels (docker/wheels/) first when it has wheels.
set -eu
[ -s /run/secrets/ca ] && export PIP_CERT=/run/secrets/ca
if ls /wheels/*.whl >/dev/null 2>&1; then export PIP_FIND_LINKS=/wheels; fi
exec pip install --no-cache-dir --disable-pip-version-check "$@"
