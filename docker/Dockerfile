# The pds image: one image for every part of the deployment (the Zenoh router, controllers, the
# API with the dashboard, the visualiser, perturbation clients); docker/docker-compose.yml says
# which part each container runs. Build from the repository's root:
#
#     docker build -f docker/Dockerfile -t pds:local .
#
# The base is pinned by its tag: CPython 3.11.18 on Debian 12 (bookworm). It is not pinned by
# digest: these machines reach no container registry, so no digest could be read and checked
# here. Where one can, read it (`docker buildx imagetools inspect python:3.11.18-slim-bookworm`)
# and add `@sha256:<digest>` to both FROM lines. They name the base literally, not through an
# ARG, so that hadolint sees the tag (it does not resolve ARGs in FROM).

FROM python:3.11.18-slim-bookworm AS builder
# Which extras of pds to install: `server` runs every part; `server,panda` adds the Franka
# Panda's files (a 131 MB wheel) for --robot-model panda.
ARG PDS_EXTRAS=server
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
# A C compiler for the control tick's compiled kernel (server/control/_tick_kernel.c); the
# runtime stage needs none. Pinned to bookworm's versions, as the runtime's libraries are.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        gcc-12=12.2.0-14+deb12u1 \
        libc6-dev=2.36-9+deb12u14 \
    && rm -rf /var/lib/apt/lists/*
ENV CC=gcc-12
RUN python -m venv /opt/venv
# The dependencies first, in a layer of their own that a change to the code does not rebuild.
# requirements.lock pins every version; as constraints (-c) it fixes the versions of what the
# extras ask for without installing the test and lint tools it also names.
COPY pyproject.toml requirements.lock ./
COPY docker/runtime_requirements.py docker/
RUN python docker/runtime_requirements.py pyproject.toml "${PDS_EXTRAS}" > runtime-requirements.txt \
    && /opt/venv/bin/pip install -c requirements.lock -r runtime-requirements.txt
# setup.py builds the tick's compiled kernel (server/control/_tick_kernel.c).
COPY README.md setup.py ./
COPY protocol protocol
COPY server server
COPY sim_backend sim_backend
COPY clients clients
COPY web web
# The kernel is optional for a pip install without a compiler; the image insists on it.
RUN /opt/venv/bin/pip install --no-deps . \
    && /opt/venv/bin/pip check \
    && /opt/venv/bin/python -c "from pds.server.control import tick_kernel; assert tick_kernel.COMPILED"

FROM python:3.11.18-slim-bookworm AS runtime
# The simulation needs no graphics libraries (MuJoCo renders nothing here; matplotlib draws
# with Agg). pinocchio's bundled Boost and OpenMP builds need these two, which slim lacks.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libgomp1=12.2.0-14+deb12u1 \
        libquadmath0=12.2.0-14+deb12u1 \
    && rm -rf /var/lib/apt/lists/*
# A user without a login, in group 0 so that a container run as another uid (compose's
# PDS_UID, to read secrets owned by that uid) can still write the data and run-log folders.
RUN useradd --no-log-init --system --uid 10001 --gid 0 --no-create-home \
        --home-dir /nonexistent --shell /usr/sbin/nologin pds \
    && mkdir -p /data /runs \
    && chown 10001:0 /data /runs \
    && chmod 0770 /data /runs
COPY --from=builder /opt/venv /opt/venv
COPY examples /opt/pds/examples
COPY docker/healthcheck.py /opt/pds/healthcheck.py
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib
WORKDIR /opt/pds
USER 10001:0
# Zenoh (the router), the API and dashboard, the meshcat view. Which one a container serves
# depends on its command; meshcat's command port (6000) stays on the container's loopback.
EXPOSE 7447 8000 7000
# What the probe asks depends on the verb (docker/healthcheck.py): the API's /healthz, the
# viewer's page, a listening router's port; for other verbs only that the process runs.
HEALTHCHECK --interval=30s --timeout=10s --start-period=60s --retries=3 \
    CMD ["python", "/opt/pds/healthcheck.py"]
ENTRYPOINT ["pds"]
CMD ["--help"]
