# classmap on the CPU: router, context-map, policy and sim-worker all run from this image
# (the command picks the service). Build from the repository root:
#   docker build -f docker/Dockerfile -t classmap:latest .
FROM python:3.11-slim

# MuJoCo's wheel bundles its libraries; physics needs no GL (workers do not render).
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
COPY pyproject.toml README.md ./
COPY core core
COPY schemas schemas
COPY services services
COPY sim_worker sim_worker
COPY bench bench
RUN pip install . && rm -rf /src/build

# Checkpoints of the map and the policy (a named volume in compose.yaml).
RUN mkdir -p /var/lib/classmap/checkpoints && useradd --system --home /var/lib/classmap classmap \
    && chown -R classmap /var/lib/classmap
USER classmap
WORKDIR /var/lib/classmap
VOLUME ["/var/lib/classmap"]

# Router port (only the router listens; every other service is a zenoh client).
EXPOSE 7447
ENTRYPOINT []
CMD ["classmap", "--help"]
