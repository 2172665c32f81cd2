# syntax=docker/dockerfile:1
# reachcast service image: CPU torch, non-root, healthcheck on /readyz, clean stop on SIGTERM.
#
#   docker build -t reachcast .                      # elsewhere: python:3.11-slim-bookworm from a registry
#   scripts/docker_smoke.sh                          # here: podman, a local Debian base, the on-disk torch wheel
#   docker build --build-arg EXTRAS=cluster -t reachcast:cluster .   # with Ray Serve: deploy/README.md
#
# Local wheels (such as the CPU torch wheel) may be put in .whl/ of the build context; pip then takes
# them from there instead of downloading.
ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS build
ARG TORCH_SPEC="torch==2.13.0"
ARG EXTRAS=""
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# A bare Debian base has no Python; the python image has one, and this step then does nothing.
RUN if ! command -v python3 >/dev/null; then \
      apt-get update && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
      && rm -rf /var/lib/apt/lists/*; \
    fi
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# pyproject.toml always matches, so the glob does not fail when .whl/ is absent.
COPY pyproject.toml .whl* /tmp/wheels/
# The CA bundle comes in as a build secret (for TLS-intercepting proxies) and stays out of the image.
RUN --mount=type=secret,id=pipca \
    if [ -s /run/secrets/pipca ]; then export PIP_CERT=/run/secrets/pipca; fi; \
    pip install --find-links /tmp/wheels "${TORCH_SPEC}"
WORKDIR /src
COPY pyproject.toml README.md* ./
COPY model ./model
COPY service ./service
COPY clients ./clients
# pyproject.toml names README.md as the long description; a checkout without one still builds.
RUN --mount=type=secret,id=pipca \
    if [ -s /run/secrets/pipca ]; then export PIP_CERT=/run/secrets/pipca; fi; \
    [ -f README.md ] || echo "# reachcast" > README.md; \
    pip install --find-links /tmp/wheels ".${EXTRAS:+[$EXTRAS]}" && python -c "import service.app, clients, model.forecaster"

FROM ${BASE_IMAGE} AS runtime
ARG EXTRAS=""
# KubeRay's default pod probes run wget, which slim images lack: only the cluster image needs it.
RUN if ! command -v python3 >/dev/null; then \
      apt-get update && apt-get install -y --no-install-recommends python3 \
      && rm -rf /var/lib/apt/lists/*; \
    fi \
    && case ",$EXTRAS," in *,cluster,*) apt-get update && apt-get install -y --no-install-recommends wget \
         && rm -rf /var/lib/apt/lists/* ;; esac \
    && useradd --system --uid 10001 --home-dir /nonexistent --shell /usr/sbin/nologin reachcast
COPY --from=build /opt/venv /opt/venv
# numba (the representatives' compiled kernels) keeps its machine code where the service user can write: the
# warm-up compiles it once per container, before /readyz turns ready.
ENV PATH=/opt/venv/bin:$PATH PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 NUMBA_CACHE_DIR=/tmp/numba-cache
USER 10001:10001
WORKDIR /tmp
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request as u; sys.exit(u.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status != 200)"]
# Exec form: python is PID 1 and gets SIGTERM itself; uvicorn handles it, finishes the requests in flight
# and exits. Run with --init as well where available, so that a stray child is reaped.
STOPSIGNAL SIGTERM
CMD ["python", "-m", "service.cli", "serve", "--host", "0.0.0.0", "--port", "8000"]
