# One image for every role (router, server, rollout shard): `dynamem <verb>` picks the role.
# CPU build; for a GPU server base it on an nvidia/cuda runtime image and install the CUDA torch wheel.
FROM python:3.11-slim

RUN apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libglvnd0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/dynamem
COPY pyproject.toml README.md ./
COPY dynamem ./dynamem
COPY protocol ./protocol
COPY client ./client
COPY server ./server
COPY memory ./memory
COPY sim_eval ./sim_eval
COPY configs ./configs
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu \
    && pip install --no-cache-dir '.[sim,torch]'

ENV MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
# The server listens on loopback unless told otherwise; in a container network the compose file says otherwise.
ENTRYPOINT ["dynamem"]
CMD ["--help"]
