# One image for every role (router, server, rollout shard, Ray worker): `dynamem <verb>` picks the role.
#
#   docker build -f docker/Dockerfile --target runtime -t dynamem .          # users: python:3.11-slim base
#   docker build -f docker/Dockerfile --target smoke .                       # + the checks below, run in the build
#   bash scripts/build_images.sh                                             # here: podman, a debootstrap base
#
# Stages: `runtime` (the project installed in /opt/venv; ENTRYPOINT dynamem) and `smoke` (runtime plus RUN steps
# that run `dynamem --help`, import dynamem.client and a `dynamem serve builtin` + client round trip inside the
# build; a build that gets past them has a working image). The last stage is `smoke`: name --target runtime for
# the image to ship.
#
# Build arguments:
#   BASE_IMAGE       any Debian-based image with python3 >= 3.11 and python3 -m venv (default python:3.11-slim;
#                    scripts/build_images.sh passes a bookworm rootfs made by debootstrap and `podman import`)
#   EXTRAS           dynamem extras to install (default sim,torch; `sim,torch,ray` for Ray workers; empty: the
#                    serving core only)
#   TORCH_INDEX_URL  where the torch wheel comes from when EXTRAS has torch (default: the CPU wheels; for a GPU
#                    server base the image on an nvidia/cuda runtime image and use a CUDA wheel index)
#   APT_PACKAGES     system libraries (EGL/Mesa for headless MuJoCo rendering, what robosuite's wheels link)
#   BUILD_PACKAGES   what the pip step needs to compile source-only dependencies (removed after it)
#   EXTRA_CA_CERT    a CA bundle for pip inside the build, for networks behind a TLS-inspecting proxy (mount it
#                    for the build only: podman/buildah build -v /etc/ssl/certs/ca-certificates.crt:/run/ca.crt:ro
#                    --build-arg EXTRA_CA_CERT=/run/ca.crt; nothing of it stays in the image)
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE} AS runtime
ARG EXTRAS=sim,torch
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# libglib2.0-0: opencv (robosuite's) needs libgthread-2.0 to import; libgomp1: numba's OpenMP pool
ARG APT_PACKAGES="libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libglvnd0 libglib2.0-0 libgomp1"
ARG EXTRA_CA_CERT=
ARG BUILD_PACKAGES="gcc libc6-dev linux-libc-dev"

RUN apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends ${APT_PACKAGES} \
    && rm -rf /var/lib/apt/lists/*
# A virtual environment works the same on python:3.11-slim and on Debian's own python3 (which refuses a
# system-wide pip install: PEP 668).
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1

# The sources go to /tmp/src and are removed once installed: a source tree left in the working directory
# would shadow the installed package for `python -c` (its dynamem/ holds only the CLI; the other packages map
# into the dynamem namespace at install time), as the smoke stage's import check found.
COPY pyproject.toml README.md /tmp/src/
COPY dynamem /tmp/src/dynamem
COPY protocol /tmp/src/protocol
COPY client /tmp/src/client
COPY server /tmp/src/server
COPY memory /tmp/src/memory
COPY memvla /tmp/src/memvla
COPY sim_eval /tmp/src/sim_eval
# The sim extra pulls evdev (robosuite -> pynput), which PyPI has only as source: a compiler, the kernel's input
# headers and Python's headers (python:3.11-slim has them; Debian's python3 needs python3-dev) are installed for
# this step and purged after it.
RUN build="${BUILD_PACKAGES}"; \
    python3 -c "import os, sys, sysconfig; sys.exit(not os.path.exists(sysconfig.get_paths()['include'] + '/Python.h'))" \
        || build="$build python3-dev"; \
    apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends $build \
    && if [ -n "${EXTRA_CA_CERT}" ]; then export PIP_CERT="${EXTRA_CA_CERT}"; fi \
    && case ",${EXTRAS}," in *,torch,*) pip install torch==2.13.0 --index-url "${TORCH_INDEX_URL}" ;; esac \
    && if [ -n "${EXTRAS}" ]; then pip install "/tmp/src[${EXTRAS}]"; else pip install /tmp/src; fi \
    && apt-get purge -y --auto-remove $build && rm -rf /var/lib/apt/lists/* /tmp/src
WORKDIR /opt/dynamem
COPY configs ./configs

ENV MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
# The server listens on loopback unless told otherwise; in a container network the compose file says otherwise.
ENTRYPOINT ["dynamem"]
CMD ["--help"]

FROM runtime AS smoke
COPY docker/smoke.py /opt/dynamem/smoke.py
RUN dynamem --help > /dev/null && dynamem serve --help > /dev/null && dynamem eval --help > /dev/null \
    && echo "smoke: dynamem --help ok"
RUN python -c "import dynamem.client, dynamem.protocol, dynamem.server; print('smoke: import dynamem.client ok')" \
    && cd / && python -c "import dynamem.client"
RUN python /opt/dynamem/smoke.py && rm -rf /tmp/ray
