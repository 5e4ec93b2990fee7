#!/bin/sh
# Make this machine able to run `make compose-test` (CI runs it as root on a clean machine):
# a docker engine (Debian's docker.io), started if none answers; `docker-compose` (Debian's,
# v1) and, when `docker compose` (v2+) is missing and Go is there, the compose CLI plugin
# built from the Go module proxy; debootstrap for the base image. Idempotent.
set -eu
need=""
command -v dockerd >/dev/null || need="$need docker.io"
command -v docker-compose >/dev/null || need="$need docker-compose"
command -v debootstrap >/dev/null || need="$need debootstrap"
if [ -n "$need" ]; then
    echo "installing$need (Debian packages)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $need >/dev/null
fi
if ! docker info >/dev/null 2>&1; then
    echo "starting dockerd (log: /tmp/dockerd.log)"
    nohup dockerd >/tmp/dockerd.log 2>&1 &
    i=0
    until docker info >/dev/null 2>&1; do
        i=$((i + 1))
        [ $i -gt 60 ] && { echo "error: dockerd did not start" >&2; tail -20 /tmp/dockerd.log >&2; exit 1; }
        sleep 1
    done
fi
COMPOSE_VERSION="${COMPOSE_VERSION:-v5.6.0}"
PLUGIN_DIR=/usr/local/lib/docker/cli-plugins
if ! docker compose version >/dev/null 2>&1; then
    if command -v go >/dev/null; then
        echo "building the docker compose plugin $COMPOSE_VERSION from the Go module proxy"
        dir=$(go mod download -json "github.com/docker/compose/v5@$COMPOSE_VERSION" |
              python3 -c 'import json, sys; print(json.load(sys.stdin)["Dir"])')
        mkdir -p "$PLUGIN_DIR"
        (cd "$dir" && CGO_ENABLED=0 go build -trimpath -ldflags "-s -w \
            -X github.com/docker/compose/v5/internal.Version=$COMPOSE_VERSION" \
            -o "$PLUGIN_DIR/docker-compose" ./cmd) ||
            echo "warning: could not build the compose plugin; only docker-compose will be tested"
    else
        echo "warning: no Go toolchain: only docker-compose will be tested"
    fi
fi
docker version --format 'docker engine {{.Server.Version}}'
docker compose version 2>/dev/null || true
docker-compose version --short 2>/dev/null | sed 's/^/docker-compose /' || true
