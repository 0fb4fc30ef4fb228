# syntax=docker/dockerfile:1
# One image for every propwatch service: the command picks the service
# (docker run propwatch:0.1.0 estimator --zenoh-config /etc/propwatch/zenoh/shore.json5).
# Build from the repository root: docker build -f deploy/Dockerfile -t propwatch:0.1.0 .

FROM python:3.11-slim-bookworm AS build
# every dependency ships manylinux wheels (numpy, msgspec, eclipse-zenoh, rerun-sdk), so no
# compiler is needed even here; pip and setuptools stay behind in this stage
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/propwatch
WORKDIR /src
COPY pyproject.toml README.md ./
COPY schemas schemas
COPY services services
RUN /opt/propwatch/bin/pip install . \
    && /opt/propwatch/bin/pip uninstall --yes pip setuptools

FROM python:3.11-slim-bookworm
COPY --from=build /opt/propwatch /opt/propwatch
# the Zenoh configs (compose and k8s mount the same directory over it, so edits need no rebuild);
# each container's certificates are mounted at /etc/propwatch/tls, never baked in
COPY deploy/zenoh /etc/propwatch/zenoh
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/propwatch --create-home propwatch \
    && install -d -o propwatch -g propwatch /var/lib/propwatch/journal /var/lib/propwatch/recordings \
        /opt/propwatch/cache
# the twin's compiled loops (services/twin/compiled.py: generated kernels, numba's machine code)
ENV PATH=/opt/propwatch/bin:$PATH PYTHONUNBUFFERED=1 PROPWATCH_CACHE=/opt/propwatch/cache
USER 10001:10001
WORKDIR /var/lib/propwatch
# compile them now, as the user the services run as and into the PROPWATCH_CACHE above, so that
# a container's first start reads them (~0.3 s) instead of compiling (~17 s of CPU). The cache
# stays owned by propwatch: numba uses a cache directory only when it can write to it (else it
# falls back to another, empty one), and a new tuning adds a kernel. numba keys its machine code
# by the CPU (model and features): an image built on one CPU model and run on another compiles
# again on first start (numba checks this; nothing stale runs), into the same directory.
RUN python -c "from services.twin.fleet import warm_up; warm_up()"
# volumes: the aggregator's alert journal, the tracer's recordings (named volumes copy this
# ownership when they are first created)
VOLUME ["/var/lib/propwatch/journal", "/var/lib/propwatch/recordings"]
# healthy while the aggregator answers fleet/status through the router with this container's
# certificate: router, TLS identity, ACL and aggregator all work from here (a vessel's
# certificate may not ask: compose disables the check for vessel agents)
HEALTHCHECK --interval=30s --timeout=10s --start-period=30s --retries=3 \
    CMD ["propwatch", "status", "--json", "--timeout", "3", "--zenoh-config", "/etc/propwatch/zenoh/shore.json5"]
ENTRYPOINT ["propwatch"]
CMD ["--help"]
