# The secure variant of compose.yaml (docs/security.md): every Zenoh link is mTLS, each process
# has its own certificate, and the router enforces the access control (default deny; a robot
# may use only its own keys). Used on top of compose.yaml:
#
#   pact security init --robots robot1,robot2 --out docker/security --mount /security \
#       --host <this host's LAN name>                 # then: chown -R 10001 docker/security
#   PACT_GATEWAY_TOKEN=$(openssl rand -hex 24) docker compose -f docker/compose.yaml \
#       -f docker/compose.secure.yaml up -d
#
# Robots on the LAN connect to tls/<this host>:7447 with their own directory's zenoh.json5.
# Each service reads its identity's config from $ZENOH_CONFIG; the commands only say where.

x-secure: &secure
  volumes: ["./security:/security:ro"]

services:
  router:
    <<: *secure
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/router/zenoh.json5 }
    command: ["serve", "router", "--listen", "tls/0.0.0.0:7447"]
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "router", "--connect", "tls/localhost:7447",
             "--zenoh-config", "/security/router/probe.json5"]

  backbone:
    <<: *secure
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/backbone/zenoh.json5 }
    command: ["serve", "backbone", "--bundle", "/bundle", "--mode", "client", "--connect", "tls/router:7447",
              "--threads", "2"]
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "backbone", "--connect", "tls/router:7447"]

  head-policy:
    <<: *secure
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/head/zenoh.json5 }
    command: ["serve", "head", "policy", "--bundle", "/bundle", "--mode", "client", "--connect", "tls/router:7447"]
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "head/policy", "--connect", "tls/router:7447"]

  head-odometry:
    <<: *secure
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/head/zenoh.json5 }
    command: ["serve", "head", "odometry", "--bundle", "/bundle", "--mode", "client", "--connect", "tls/router:7447"]
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "head/odometry", "--connect", "tls/router:7447"]

  head-mapping:
    <<: *secure
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/head/zenoh.json5 }
    command: ["serve", "head", "mapping", "--bundle", "/bundle", "--mode", "client", "--connect", "tls/router:7447"]
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "head/mapping", "--connect", "tls/router:7447"]

  monitor:
    <<: *secure
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/monitor/zenoh.json5 }
    command: ["serve", "monitor", "--mode", "client", "--connect", "tls/router:7447",
              "--metrics-host", "0.0.0.0", "--metrics-port", "9464"]
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "monitor", "--connect", "tls/router:7447"]

  gateway:
    <<: *secure
    environment:
      PYTHONUNBUFFERED: "1"
      ZENOH_CONFIG: /security/gateway/zenoh.json5
      PACT_GATEWAY_TOKEN: ${PACT_GATEWAY_TOKEN:?the gateway binds beyond loopback in its container; set a token}
    command: ["serve", "gateway", "--host", "0.0.0.0", "--port", "8000", "--mode", "client",
              "--connect", "tls/router:7447"]
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "gateway", "--connect", "tls/router:7447"]

  robot:
    <<: *secure
    environment: { PYTHONUNBUFFERED: "1", ZENOH_CONFIG: /security/robot1/zenoh.json5 }
    command: ["robot", "sim", "--map", "procedural", "--duration", "30", "--robot-id", "robot1", "--mode", "client",
              "--connect", "tls/router:7447"]
