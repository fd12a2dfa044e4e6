# The trainer image: everything, including torch (CPU or CUDA wheels as pip resolves them).
#   docker build -f deploy/trainer.Dockerfile -t deepsimho/trainer:0.1.0 .
# Its default command is the demo, as docker-compose.yml runs it (a router reachable as "router").
FROM python:3.11.7-slim-bookworm
ENV PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1 MUJOCO_GL=egl DEEPSIMHO_CACHE_DIR=/cache
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libgl1 libgles2 \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
# Dependencies first, from pyproject.toml alone: a change to the code does not reinstall them.
COPY pyproject.toml ./
COPY deploy/requirements.py deploy/requirements.py
RUN python deploy/requirements.py trainer > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt && rm /tmp/requirements.txt
# Then the source, installed without touching the dependencies.
COPY README.md ./
COPY protocol protocol
COPY simworker simworker
COPY trainer trainer
RUN pip install --no-deps --no-build-isolation . \
 && trainer --version
VOLUME ["/data", "/checkpoints", "/labels", "/cache"]
CMD ["trainer", "demo", "--connect", "tcp/router:7447", "--data", "/data/synth", "--out", "/checkpoints/demo", \
     "--label-cache", "/labels/labels.sqlite"]
