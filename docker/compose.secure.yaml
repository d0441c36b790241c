# The secure variant of compose.yaml (docs/security.md): every Zenoh link is mTLS, each process
# has its own certificate, and the router enforces the access control (default deny; a robot
# may use only its own keys). Used on top of compose.yaml:
#
#   sudo pact security init --robots robot1,robot2 --out docker/security --mount /security \
#       --host <this host's LAN name> --chown         # then move docker/security/ca/ca.key offline
#   PACT_GATEWAY_TOKEN=$(openssl rand -hex 24) docker compose -f docker/compose.yaml \
#       -f docker/compose.secure.yaml up -d
#
# PACT_SECURITY_DIR names another deployment directory than docker/security. Each healthcheck
# test is tagged !override (Compose's merge tag): podman-compose would append it to compose.yaml's.
# Robots on the LAN connect to tls/<this host>:7447 with their own directory's zenoh.json5.
# Each service reads its identity's config from $ZENOH_CONFIG; the commands only say where.
# Each service mounts the CA certificate and its own identity's directory, nothing else (never
# the CA key), and runs as its identity's user (server/security/layout.py CONTAINER_UIDS, which
# `--chown` gives the directory to): a compromised gateway cannot read the backbone's key or sign one.

services:
  router:
    user: "10010:10001"
    volumes: ["${PACT_SECURITY_DIR:-./security}/ca/ca.pem:/security/ca/ca.pem:ro", "${PACT_SECURITY_DIR:-./security}/router:/security/router:ro"]
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/router/zenoh.json5 }
    command: ["serve", "router", "--listen", "tls/0.0.0.0:7447"]
    healthcheck:
      test: !override ["CMD", "pact", "serve", "health", "router", "--connect", "tls/localhost:7447",
             "--zenoh-config", "/security/router/probe.json5"]

  backbone:
    user: "10011:10001"
    volumes: ["${PACT_SECURITY_DIR:-./security}/ca/ca.pem:/security/ca/ca.pem:ro", "${PACT_SECURITY_DIR:-./security}/backbone:/security/backbone:ro"]
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/backbone/zenoh.json5 }
    command: ["serve", "backbone", "--bundle", "/bundle", "--mode", "client", "--connect", "tls/router:7447",
              "--threads", "2"]
    healthcheck:
      test: !override ["CMD", "pact", "serve", "health", "backbone", "--connect", "tls/router:7447"]

  head-policy:
    user: "10012:10001"
    volumes: ["${PACT_SECURITY_DIR:-./security}/ca/ca.pem:/security/ca/ca.pem:ro", "${PACT_SECURITY_DIR:-./security}/head:/security/head:ro"]
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/head/zenoh.json5 }
    command: ["serve", "head", "policy", "--bundle", "/bundle", "--mode", "client", "--connect", "tls/router:7447"]
    healthcheck:
      test: !override ["CMD", "pact", "serve", "health", "head/policy", "--connect", "tls/router:7447"]

  head-odometry:
    user: "10012:10001"
    volumes: ["${PACT_SECURITY_DIR:-./security}/ca/ca.pem:/security/ca/ca.pem:ro", "${PACT_SECURITY_DIR:-./security}/head:/security/head:ro"]
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/head/zenoh.json5 }
    command: ["serve", "head", "odometry", "--bundle", "/bundle", "--mode", "client", "--connect", "tls/router:7447"]
    healthcheck:
      test: !override ["CMD", "pact", "serve", "health", "head/odometry", "--connect", "tls/router:7447"]

  head-mapping:
    user: "10012:10001"
    volumes: ["${PACT_SECURITY_DIR:-./security}/ca/ca.pem:/security/ca/ca.pem:ro", "${PACT_SECURITY_DIR:-./security}/head:/security/head:ro"]
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/head/zenoh.json5 }
    command: ["serve", "head", "mapping", "--bundle", "/bundle", "--mode", "client", "--connect", "tls/router:7447"]
    healthcheck:
      test: !override ["CMD", "pact", "serve", "health", "head/mapping", "--connect", "tls/router:7447"]

  monitor:
    user: "10013:10001"
    volumes: ["${PACT_SECURITY_DIR:-./security}/ca/ca.pem:/security/ca/ca.pem:ro", "${PACT_SECURITY_DIR:-./security}/monitor:/security/monitor:ro"]
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/monitor/zenoh.json5 }
    command: ["serve", "monitor", "--mode", "client", "--connect", "tls/router:7447",
              "--metrics-host", "0.0.0.0", "--metrics-port", "9464"]
    healthcheck:
      test: !override ["CMD", "pact", "serve", "health", "monitor", "--connect", "tls/router:7447"]

  gateway:
    user: "10014:10001"
    volumes: ["${PACT_SECURITY_DIR:-./security}/ca/ca.pem:/security/ca/ca.pem:ro", "${PACT_SECURITY_DIR:-./security}/gateway:/security/gateway:ro"]
    environment:
      PYTHONUNBUFFERED: "1"
      ZENOH_CONFIG: /security/gateway/zenoh.json5
      PACT_GATEWAY_TOKEN: ${PACT_GATEWAY_TOKEN:?the gateway binds beyond loopback in its container; set a token}
    command: ["serve", "gateway", "--host", "0.0.0.0", "--port", "8000", "--mode", "client",
              "--connect", "tls/router:7447"]
    healthcheck:
      test: !override ["CMD", "pact", "serve", "health", "gateway", "--connect", "tls/router:7447"]

  robot:
    user: "10020:10001"
    volumes: ["${PACT_SECURITY_DIR:-./security}/ca/ca.pem:/security/ca/ca.pem:ro", "${PACT_SECURITY_DIR:-./security}/robot1:/security/robot1:ro"]
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/robot1/zenoh.json5 }
    command: ["robot", "sim", "--map", "procedural", "--duration", "30", "--robot-id", "robot1", "--mode", "client",
              "--connect", "tls/router:7447"]
