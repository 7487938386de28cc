# syntax=docker/dockerfile:1
# GMFlow pose refiner: the torch-free gRPC service, with the shipped model and the demo objects.
#
#   docker build -t gmflow-refiner:0.1.0 .
#   docker run --rm -p 50051:50051 -p 9090:9090 gmflow-refiner:0.1.0
#   # your own objects and model (BOP models/ folder; exported model folder):
#   docker run --rm -p 50051:50051 -v "$PWD/my-objects:/data/objects:ro" -v "$PWD/my-model:/data/model:ro" \
#     -e GMFLOW_OBJECTS=/data/objects -e GMFLOW_MODEL=/data/model gmflow-refiner:0.1.0
#
# Configuration is by GMFLOW_* environment variables (every `gmflow serve --flag` has one, see
# service/config.py) or by flags appended to `docker run ... gmflow-refiner:0.1.0 --workers 4`.
# Every RUN below is a subcommand of scripts/install_runtime.sh, which also runs without Docker
# (tests/test_deploy.py checks it).  BuildKit is needed for the wheel bind mount (Docker >= 23
# uses it by default).

# Bookworm pinned: the Debian release decides the Mesa (OSMesa) build the renderer runs on.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# ---- builder: the project and its runtime dependencies as wheels (no torch, no build tools
# left behind: this stage is thrown away) ---------------------------------------------------
FROM ${PYTHON_IMAGE} AS builder
WORKDIR /src
COPY --chmod=0755 scripts/install_runtime.sh scripts/install_runtime.sh
COPY pyproject.toml README.md ./
COPY proto proto
COPY service service
COPY model_export model_export
RUN scripts/install_runtime.sh wheels /src /wheels

# ---- runtime ------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE} AS runtime
COPY --chmod=0755 scripts/install_runtime.sh /usr/local/bin/gmflow-install-runtime
RUN gmflow-install-runtime --clean-apt system-libs
# Bind-mounted, not copied: the wheels never become a layer of the image.
RUN --mount=type=bind,from=builder,source=/wheels,target=/wheels \
    gmflow-install-runtime install /wheels /opt/venv \
 && gmflow-install-runtime verify /opt/venv

# The shipped model (ONNX files + manifest; .dockerignore leaves the torch checkpoint out) and
# the demo objects: the defaults of service/config.py resolve under GMFLOW_HOME.
COPY models/gmflow-small /opt/gmflow/models/gmflow-small
COPY objects/demo /opt/gmflow/objects/demo

# The contour templates' cache (service/template_cache.py) is the one place the server writes:
# a volume there (docker-compose.yml, deploy/k8s) keeps them across restarts and replicas.
RUN useradd --system --uid 10001 --user-group --no-create-home --home-dir /nonexistent \
      --shell /usr/sbin/nologin gmflow \
 && install -d -o 10001 -g 10001 /var/cache/gmflow/templates

ENV PATH=/opt/venv/bin:$PATH \
    GMFLOW_HOME=/opt/gmflow \
    GMFLOW_HOST=0.0.0.0 \
    GMFLOW_PORT=50051 \
    GMFLOW_METRICS_PORT=9090 \
    GMFLOW_HEALTH_PORT=50052 \
    GMFLOW_LOG_JSON=true \
    GMFLOW_TEMPLATE_CACHE=/var/cache/gmflow/templates \
    PYOPENGL_PLATFORM=osmesa \
    MESA_SHADER_CACHE_DISABLE=true \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1

# Numeric, so Kubernetes' runAsNonRoot can check it without reading /etc/passwd.
USER 10001:10001
WORKDIR /opt/gmflow
EXPOSE 50051 9090 50052

# grpc.health.v1 of the refiner service on the health port (GMFLOW_HEALTH_PORT, which answers
# even while a flood fills the main port): NOT_SERVING while the model loads and while draining.
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
  CMD ["python", "-m", "service.healthprobe", "--service", "gmflow.v1.PoseRefiner", "--quiet"]

# SIGTERM drains in-flight calls within GMFLOW_GRACE_S (10 s): give `docker stop -t` more.
STOPSIGNAL SIGTERM
ENTRYPOINT ["gmflow", "serve"]
