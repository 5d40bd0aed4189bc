# A service image: the base, the service's own dependencies (requirements.txt, if any), and its
# code in /opt/service. `brass images build NAME DIR` builds it offline (wheels fetched on the
# host into DIR/.wheels, OFFLINE=1); elsewhere `docker build --build-arg BASE_IMAGE=... DIR`.
ARG BASE_IMAGE=brass/base:latest
FROM ${BASE_IMAGE} AS deps
ARG OFFLINE=
USER root
COPY . /tmp/context
RUN set -e; \
    if [ -f /tmp/context/requirements.txt ]; then \
        if [ -n "$OFFLINE" ]; then set -- --no-index; fi; \
        pip install --no-cache-dir --disable-pip-version-check "$@" \
            --find-links /tmp/context/.wheels -r /tmp/context/requirements.txt; \
    fi; \
    rm -rf /tmp/context/.wheels /tmp/context/Dockerfile

FROM ${BASE_IMAGE}
COPY --from=deps /opt/brass /opt/brass
# Docker 20.10's classic builder fails on two COPY --from in a row ("layer does not exist").
RUN true
COPY --from=deps /tmp/context /opt/service
USER 10001
