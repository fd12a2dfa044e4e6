# The whole system on one machine or a cluster head node:
#   docker compose up --build --exit-code-from trainer    # router, one worker, the demo; stops when it ends
#   docker compose up --build --scale simworker=4          # more worker containers (each one process per CPU)
# Results (checkpoints, metrics.json, pictures) land in ./out/compose beside this file (/checkpoints inside).
# Workers on other machines: see deploy/README.md. Secure variant (user/password, access control, TLS):
#   docker compose -f docker-compose.yml -f deploy/compose.secure.yml up --build
# A training run on the GPU besides (profile gpu; needs the NVIDIA container toolkit; the workers stay on CPUs):
#   docker compose --profile gpu up --build          # or: ... up --build trainer-gpu (router, worker, GPU run)
# Format 2.4: understood by both `docker compose` and the older `docker-compose` (health conditions
# need 2.x). The project name defaults to this folder's name; set COMPOSE_PROJECT_NAME to change it.
version: "2.4"

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--config", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      # Reachable from this machine only. For workers on other machines (a cluster), publish it on every
      # interface instead: "7447:7447" (then use the secure override, deploy/compose.secure.yml).
      - "127.0.0.1:7447:7447"
    restart: unless-stopped

  simworker:
    build:
      context: .
      dockerfile: deploy/worker.Dockerfile
    image: deepsimho/simworker:0.1.0
    command: ["simworker", "serve", "--connect", "tcp/router:7447", "--procs", "0", "--connect-timeout", "300"]
    environment:
      DEEPSIMHO_CACHE_DIR: /cache
    volumes:
      - decompositions:/cache
    depends_on:
      - router
    healthcheck:
      test: ["CMD", "simworker", "ping", "--connect", "tcp/router:7447", "--this-host"]
      interval: 30s
      timeout: 10s
      start_period: 30s
      retries: 3
    restart: unless-stopped

  trainer:
    build:
      context: .
      dockerfile: deploy/trainer.Dockerfile
    image: deepsimho/trainer:0.1.0
    command: ["trainer", "demo", "--connect", "tcp/router:7447", "--data", "/data/synth", "--out", "/checkpoints/demo",
              "--label-cache", "/labels/labels.sqlite"]
    environment:
      DEEPSIMHO_CACHE_DIR: /cache
      MUJOCO_GL: egl
    volumes:
      - data:/data
      - ./out/compose:/checkpoints  # a bind mount: the results beside this file
      - labels:/labels
      - decompositions:/cache
    depends_on:
      simworker:
        condition: service_healthy

  trainer-gpu:
    profiles: ["gpu"]
    build:  # the trainer's image (pip resolves torch's CUDA wheels on Linux x86-64)
      context: .
      dockerfile: deploy/trainer.Dockerfile
    image: deepsimho/trainer:0.1.0
    # Its own synthetic data set (resumed if there), then training with the model on the GPU.
    command: ["sh", "-c", "trainer synth --out /data/synth-gpu --num 240 --image-size 96 --connect tcp/router:7447 --quiet
              && exec trainer train --config synthetic-cpu data.root=/data/synth-gpu out_dir=/checkpoints/gpu
              model.image_size=96 pool.connect=tcp/router:7447 pool.label_cache=/labels/gpu.sqlite train.device=cuda"]
    environment:
      DEEPSIMHO_CACHE_DIR: /cache
      MUJOCO_GL: egl
    volumes:
      - data:/data
      - ./out/compose:/checkpoints  # a bind mount: the results beside this file
      - labels:/labels
      - decompositions:/cache
    depends_on:
      simworker:
        condition: service_healthy
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

volumes:
  data:
  labels:
  decompositions:
