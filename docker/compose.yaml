# PACT serving as containers next to the robots: one Zenoh router (the project's own router
# mode, no zenohd binary), one backbone, the three head workers, the monitor and the gateway,
# each a `pact serve ...` process connecting to the router in client mode.
#
#   docker compose -f docker/compose.yaml up -d                  # the server
#   docker compose -f docker/compose.yaml --profile smoke up     # + a simulated robot
#   docker compose -f docker/compose.yaml up -d --scale head-policy=2
#   ... -f docker/compose.secure.yaml           # mTLS + access control (docs/security.md)
#
# The gateway requires a bearer token (PACT_GATEWAY_TOKEN) since it binds beyond loopback.
#
# Plain Zenoh has no authentication: the router's port is published on this host's loopback
# only (PACT_ROUTER_BIND=0.0.0.0 opens it to the LAN, on a network you trust); for robots on a
# LAN, use compose.secure.yaml (docs/security.md). The image serves the
# bundle exported from the checked-in default model; to serve your own, give the backbone and
# the heads a bind mount, e.g. `volumes: ["./my-bundle:/bundle:ro"]`.

x-pact: &pact
  image: ${PACT_IMAGE:-pact-serving:latest}
  build:
    context: ..
    dockerfile: docker/Dockerfile
  restart: unless-stopped
  init: true
  stop_grace_period: 10s
  depends_on:
    router:
      condition: service_healthy
  environment:
    PYTHONUNBUFFERED: "1"
  logging:
    driver: json-file
    options: { max-size: "10m", max-file: "3" }

services:
  router:
    <<: *pact
    depends_on: []
    # --insecure: inside its container the router listens on every interface, so that the port
    # mapping below reaches it; which hosts reach that port is the mapping's choice.
    command: ["serve", "router", "--listen", "tcp/0.0.0.0:7447", "--insecure"]
    ports:
      - "${PACT_ROUTER_BIND:-127.0.0.1}:${PACT_ROUTER_PORT:-7447}:7447"
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "router", "--connect", "tcp/127.0.0.1:7447"]
    deploy:
      resources:
        limits: { cpus: "0.5", memory: 256M }

  backbone:
    <<: *pact
    command: ["serve", "backbone", "--bundle", "/bundle", "--mode", "client", "--connect", "tcp/router:7447",
              "--threads", "2"]
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "backbone", "--connect", "tcp/router:7447"]
    deploy:
      resources:
        limits: { cpus: "2.0", memory: 2G }

  head-policy:
    <<: *pact
    command: ["serve", "head", "policy", "--bundle", "/bundle", "--mode", "client", "--connect", "tcp/router:7447"]
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "head/policy", "--connect", "tcp/router:7447"]
    deploy:
      resources:
        limits: { cpus: "0.5", memory: 512M }

  head-odometry:
    <<: *pact
    command: ["serve", "head", "odometry", "--bundle", "/bundle", "--mode", "client", "--connect", "tcp/router:7447"]
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "head/odometry", "--connect", "tcp/router:7447"]
    deploy:
      resources:
        limits: { cpus: "0.5", memory: 512M }

  head-mapping:
    <<: *pact
    command: ["serve", "head", "mapping", "--bundle", "/bundle", "--mode", "client", "--connect", "tcp/router:7447"]
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "head/mapping", "--connect", "tcp/router:7447"]
    deploy:
      resources:
        limits: { cpus: "0.5", memory: 512M }

  monitor:
    <<: *pact
    command: ["serve", "monitor", "--mode", "client", "--connect", "tcp/router:7447",
              "--metrics-host", "0.0.0.0", "--metrics-port", "9464"]
    ports:
      - "127.0.0.1:${PACT_METRICS_PORT:-9464}:9464"
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "monitor", "--connect", "tcp/router:7447"]
    deploy:
      resources:
        limits: { cpus: "0.25", memory: 256M }

  gateway:
    <<: *pact
    environment:  # it binds beyond loopback in its container, so it requires a bearer token
      PYTHONUNBUFFERED: "1"
      PACT_GATEWAY_TOKEN: ${PACT_GATEWAY_TOKEN:?the gateway binds beyond loopback in its container; set a token}
    command: ["serve", "gateway", "--host", "0.0.0.0", "--port", "8000", "--mode", "client",
              "--connect", "tcp/router:7447"]
    ports:
      - "127.0.0.1:${PACT_GATEWAY_PORT:-8000}:8000"
    healthcheck:
      test: ["CMD", "pact", "serve", "health", "gateway", "--connect", "tcp/router:7447"]
    deploy:
      resources:
        limits: { cpus: "0.5", memory: 512M }

  robot:
    <<: *pact
    profiles: ["smoke"]
    restart: "no"
    depends_on:
      backbone: { condition: service_healthy }
      head-policy: { condition: service_healthy }
    command: ["robot", "sim", "--map", "procedural", "--duration", "30", "--mode", "client",
              "--connect", "tcp/router:7447"]
    healthcheck:
      disable: true
