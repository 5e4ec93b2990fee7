# The field configuration, composed over docker-compose.yml (docs/security.md):
#
#   docker compose -f docker-compose.yml -f docker-compose.field.yml up -d
#
# Every zenoh link is mutual TLS with the mission's CA, and every node enforces one ACL
# (configs/zenoh/field.json5: only the planner may publish segments, only the gateway nav
# and DVL, ...). Each service presents the certificate of its own role. The router is the
# one endpoint meant to be reached from off the board (ISOBATH_ROUTER_LISTEN, default every
# interface); services still link to it on loopback (ISOBATH_ROUTER; tcp/ is taken as tls/).
# The gateway's TCP link to the vehicle computer is mutual TLS with the same CA too
# (ISOBATH_VEHICLE_TLS over [vehicle] tls; the gateway presents gateway.pem, the vehicle
# vehicle.pem from /etc/isobath/pki, [vehicle] pki's default).
#
#   ISOBATH_PKI   host folder with ca.pem and <role>.pem/.key for the roles the board runs
#                 (default /etc/isobath/pki; make it with `python -m common.security pki`)

x-field-env: &field-env
  ISOBATH_CONFIG: /config/${ISOBATH_MISSION:-claytor.toml}
  ISOBATH_CONNECT: ${ISOBATH_ROUTER:-tcp/127.0.0.1:7447}
  ISOBATH_LOG_LEVEL: ${ISOBATH_LOG_LEVEL:-INFO}
  ISOBATH_WATCHDOG_S: ${ISOBATH_WATCHDOG_S:-60}
  ISOBATH_HEALTH_FILE: /tmp/isobath.health
  ISOBATH_ZENOH_CONFIG: /app/configs/zenoh/field.json5
  ISOBATH_ZENOH_PKI: /etc/isobath/pki

x-field-volumes: &field-volumes
  - ${ISOBATH_MISSION_DIR:-./configs}:/config:ro
  - ${ISOBATH_DATA:-./data}:/data
  - ${ISOBATH_PKI:-/etc/isobath/pki}:/etc/isobath/pki:ro

services:
  router:
    command: ["python", "-m", "common.router", "--listen",
              "${ISOBATH_ROUTER_LISTEN:-tcp/0.0.0.0:7447}"]
    volumes: *field-volumes
    environment:
      <<: *field-env
      ISOBATH_CONNECT: ""
      ISOBATH_ZENOH_IDENTITY: router
  logger:
    volumes: *field-volumes
    environment:
      <<: *field-env
      ISOBATH_ZENOH_IDENTITY: logger
  mapping:
    volumes: *field-volumes
    environment:
      <<: *field-env
      ISOBATH_ZENOH_IDENTITY: mapping
  navigation:
    volumes: *field-volumes
    environment:
      <<: *field-env
      ISOBATH_ZENOH_IDENTITY: navigation
  gateway:
    volumes: *field-volumes
    environment:
      <<: *field-env
      ISOBATH_ZENOH_IDENTITY: gateway
      ISOBATH_VEHICLE_TLS: "true"
  planner:
    volumes: *field-volumes
    environment:
      <<: *field-env
      ISOBATH_ZENOH_IDENTITY: planner
      ISOBATH_PLANNER_STATE: /data/planner.state
  sim:
    volumes: *field-volumes
    environment:
      <<: *field-env
      ISOBATH_ZENOH_IDENTITY: sim
      ISOBATH_VEHICLE_TLS: "true"
