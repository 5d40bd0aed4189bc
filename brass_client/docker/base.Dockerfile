# The base of every Brass service image: Python 3.11, Brass and its dependencies in the venv
# /opt/brass, and a non-root user (10001). `brass images base` builds it with no registry:
# FROM a Debian bookworm made by debootstrap (brass/rootfs:bookworm), with wheels built on the
# host in ./wheels (OFFLINE=1: pip looks nowhere else). Where a registry is reachable:
#   docker build --build-arg BASE_IMAGE=python:3.11-slim -f base.Dockerfile CONTEXT
# with the Brass wheel (pip wheel --no-deps PROJECT) in CONTEXT/wheels.
ARG BASE_IMAGE=brass/rootfs:bookworm-2
FROM ${BASE_IMAGE}
ARG OFFLINE=
COPY wheels /tmp/wheels
RUN set -e; \
    if [ -z "$OFFLINE" ] && ! dpkg -s libgomp1 >/dev/null 2>&1; then \
        apt-get update && apt-get install -y --no-install-recommends libgomp1 \
        && rm -rf /var/lib/apt/lists/*; \
    fi; \
    if [ -n "$OFFLINE" ]; then set -- --no-index; fi; \
    python3 -m venv /opt/brass; \
    /opt/brass/bin/pip install --no-cache-dir --disable-pip-version-check "$@" \
        --find-links /tmp/wheels "brass[docker]"; \
    rm -rf /tmp/wheels; \
    getent passwd 10001 >/dev/null || useradd --uid 10001 --no-create-home \
        --home-dir /nonexistent --shell /usr/sbin/nologin brass
ENV PATH=/opt/brass/bin:$PATH PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 HOME=/tmp
WORKDIR /opt/service
USER 10001
