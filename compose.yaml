# Brass on Docker Compose: Valkey, the gateway, and the orchestrator, whose Docker backend runs
# each worker as a hardened container of its service's image (no network: Valkey's Unix socket
# only). Build the images on the host first (offline, no registry needed):
#
#   brass images base && brass images build example/Kinematics services/kinematics
#   BRASS_HOME=/var/lib/brass BRASS_VALKEY_PASSWORD=$(openssl rand -hex 16) docker-compose up -d
#   BRASS_DATA_DIR=/var/lib/brass brass images load example/Kinematics <tag printed above>
#
# (`docker compose` works the same.) The gateway answers on 127.0.0.1:8888; the admin key is
# made in $BRASS_HOME/admin.key, where the brass command finds it with BRASS_DATA_DIR set.
# BRASS_HOME is mounted at the same path everywhere, because the orchestrator tells the engine
# which host folders (dataset versions, Valkey's socket) to mount into worker containers.
# `docker-compose down` stops the workers too (the orchestrator drains them); BRASS_HOME keeps
# the data.
version: "3.8"

x-brass: &brass
  image: ${BRASS_IMAGE:-brass/base:latest}
  user: "0"  # writes BRASS_HOME, reaches the Docker socket; the workers run as 10001
  volumes:
    - ${BRASS_HOME:?set BRASS_HOME to a host folder for the data}:${BRASS_HOME}
  restart: unless-stopped

x-env: &env
  BRASS_REDIS_URL: redis://:${BRASS_VALKEY_PASSWORD:?set BRASS_VALKEY_PASSWORD}@valkey:6379/0
  BRASS_DATA_DIR: ${BRASS_HOME}
  BRASS_VALKEY_SOCKET: ${BRASS_HOME}/valkey/socket/valkey.sock

services:
  valkey:
    <<: *brass
    command: ["python", "-m", "orchestrator", "valkey"]
    environment:
      <<: *env

  gateway:
    <<: *brass
    command: ["python", "-m", "brass_server"]
    depends_on: [valkey]
    environment:
      <<: *env
      BRASS_HOST: 0.0.0.0
      BRASS_ALLOWED_HOSTS: 127.0.0.1,localhost
      BRASS_PUBLIC_CALLS: "yes"  # published on loopback only, below
    ports:
      - "127.0.0.1:${BRASS_PORT:-8888}:8888"

  orchestrator:
    <<: *brass
    command: ["python", "-m", "orchestrator", "run"]
    depends_on: [valkey]
    environment:
      <<: *env
      BRASS_BACKEND: docker
    volumes:
      - ${BRASS_HOME}:${BRASS_HOME}
      - /var/run/docker.sock:/var/run/docker.sock
    stop_grace_period: 6m  # workers finish their calls first
