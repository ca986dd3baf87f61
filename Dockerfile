# syntax=docker/dockerfile:1
# lipsdf images. Two targets:
#   service  the HTTP query server (onnxruntime, scipy, numba, FastAPI; no torch)
#     docker build --target service -t lipsdf-service .
#   worker   runs fit jobs from the store's queue (adds torch, CPU build, and the mesh stack)
#     docker build --target worker -t lipsdf-worker .
# Both install what the README installs, pinned by requirements/*.txt (used as pip constraints).
# Configuration is only through LIPSDF_ environment variables (docs/api.md); the store is the
# volume /data/store, shared by every service replica and worker.

ARG PYTHON_IMAGE=python:3.11-slim

# ------------------------------------------------------------------ common runtime base
FROM ${PYTHON_IMAGE} AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/lipsdf \
    PATH=/opt/lipsdf/bin:$PATH
# A fixed uid/gid so a host directory mounted as the store can be given to it (chown 10001:10001).
RUN groupadd --system --gid 10001 lipsdf \
 && useradd --system --uid 10001 --gid lipsdf --home-dir /data --shell /usr/sbin/nologin lipsdf \
 && mkdir -p /data/store \
 && chown -R lipsdf:lipsdf /data

# ------------------------------------------------------------------ service dependencies
FROM base AS service-build
WORKDIR /src
RUN python -m venv "$VIRTUAL_ENV"
COPY requirements/ requirements/
# Dependencies first (their layer survives source edits), then the project itself without them.
COPY pyproject.toml README.md ./
RUN pip install -c requirements/service.txt -r requirements/service.txt
COPY service/ service/
COPY worker/ worker/
COPY client/ client/
RUN pip install --no-deps -c requirements/service.txt '.[service]' \
 && python -c "import importlib.util, sys; sys.exit('torch must not be in the service image' if importlib.util.find_spec('torch') else 0)"

# ------------------------------------------------------------------ worker dependencies
FROM service-build AS worker-build
# torch==2.13.0 as the README installs it, but the CPU build: PyPI's Linux wheel pulls several GB
# of CUDA libraries. TORCH_FIND_LINKS names a folder of wheels mounted into the build where the
# CPU index cannot be reached (see tests/test_docker.py).
ARG TORCH_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_FIND_LINKS=
RUN pip install -c requirements/worker.txt \
        ${TORCH_EXTRA_INDEX_URL:+--extra-index-url "$TORCH_EXTRA_INDEX_URL"} \
        ${TORCH_FIND_LINKS:+--find-links "$TORCH_FIND_LINKS"} \
        torch==2.13.0 \
 && python -c "import sys, torch; sys.exit('torch is a CUDA build' if torch.version.cuda else 0)"
RUN pip install -c requirements/worker.txt -r requirements/worker.txt \
 && pip install --no-deps -c requirements/worker.txt '.[worker,service,client]'

# ------------------------------------------------------------------ trimmed environments
# What a running container never loads goes before the final stages copy the environment: the
# packages' own test suites (scipy, numpy, numba, networkx, sympy, ...) and the installers (pip,
# and in the service setuptools and wheel). The build stages keep them: worker-build installs on top
# of service-build.
FROM service-build AS service-trimmed
RUN find "$VIRTUAL_ENV" -depth -type d -name tests -exec rm -rf {} + \
 && python -m pip uninstall -y -q pip setuptools wheel \
 && python -c "import lipsdf.service.api.app, numba, scipy.sparse, onnxruntime, skimage.measure, matplotlib"

FROM worker-build AS worker-trimmed
# setuptools stays: torch's extension and compile paths import it
RUN find "$VIRTUAL_ENV" -depth -type d -name tests -exec rm -rf {} + \
 && python -m pip uninstall -y -q pip wheel \
 && python -c "import lipsdf.worker.fit, torch, trimesh, igl"

# ------------------------------------------------------------------ service image
FROM base AS service
COPY --from=service-trimmed /opt/lipsdf /opt/lipsdf
# One process; LIPSDF_QUERY_THREADS defaults to the CPUs the container may use (its cgroup
# quota, else its affinity) and every other library is held to one thread per query thread,
# so queries x onnxruntime threads never exceed the container's CPUs.
ENV LIPSDF_STORE=/data/store \
    LIPSDF_HOST=0.0.0.0 \
    LIPSDF_PORT=8000 \
    LIPSDF_WORKERS=0 \
    LIPSDF_ONNX_THREADS=1 \
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    NUMBA_NUM_THREADS=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache
USER 10001:10001
WORKDIR /data
VOLUME ["/data/store"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('LIPSDF_PORT', '8000'), timeout=4)"]
# Exec form: lipsdf is PID 1 and gets SIGTERM; uvicorn stops accepting, finishes in-flight requests
# (up to LIPSDF_GRACEFUL_SHUTDOWN_S) and exits.
STOPSIGNAL SIGTERM
ENTRYPOINT ["lipsdf"]
CMD ["serve"]

# ------------------------------------------------------------------ worker image
FROM base AS worker
COPY --from=worker-trimmed /opt/lipsdf /opt/lipsdf
ENV LIPSDF_STORE=/data/store \
    NUMBA_CACHE_DIR=/tmp/numba-cache
USER 10001:10001
WORKDIR /data
VOLUME ["/data/store"]
# No HTTP endpoint: a worker is alive while its process is. On SIGTERM it stops its running fits
# and puts their jobs back in the queue without using up an attempt; give it a grace period
# (docker stop -t, compose stop_grace_period) longer than one progress interval.
HEALTHCHECK NONE
STOPSIGNAL SIGTERM
ENTRYPOINT ["lipsdf"]
CMD ["worker"]
