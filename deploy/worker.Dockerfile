# The simulation worker image: MuJoCo, Zenoh, CoACD, libigl; no torch.
#   docker build -f deploy/worker.Dockerfile -t deepsimho/simworker:0.1.0 .
FROM python:3.11.7-slim-bookworm
ENV PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1 DEEPSIMHO_CACHE_DIR=/cache
WORKDIR /app
# Dependencies first, from pyproject.toml alone: a change to the code does not reinstall them. The base
# dependencies are the worker's (pinned in pyproject.toml); torch is only in the trainer's extra.
COPY pyproject.toml ./
COPY deploy/requirements.py deploy/requirements.py
RUN python deploy/requirements.py > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt && rm /tmp/requirements.txt
# Then the source, installed without touching the dependencies.
COPY README.md ./
COPY protocol protocol
COPY simworker simworker
COPY trainer/__init__.py trainer/__init__.py
RUN pip install --no-deps --no-build-isolation . \
 && python -c "import sys, simworker.engine, simworker.serve; assert 'torch' not in sys.modules"
VOLUME ["/cache"]
# One worker process per CPU the container may use (its CPU set, within its --cpus quota) by default;
# override with SIMWORKER_PROCS.
ENV SIMWORKER_PROCS=0
CMD ["sh", "-c", "exec simworker serve --connect ${ZENOH_CONNECT:-tcp/router:7447} --procs ${SIMWORKER_PROCS:-0}"]
