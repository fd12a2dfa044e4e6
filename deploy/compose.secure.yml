# Override for docker-compose.yml: user/password authentication, access control by role (worker, trainer,
# observer: deploy/zenoh/router-secure.json5), and TLS. Secrets are files outside the repository, in the
# folder DEEPSIMHO_SECRETS names (default ./deploy/secrets, which git ignores). Before the first start:
#   deploy/make-certs.sh deploy/certs router                 # test CA and a certificate for host "router"
#   deploy/make-secrets.sh deploy/secrets                    # random passwords and the router's credentials file
# Run: docker compose -f docker-compose.yml -f deploy/compose.secure.yml up --build
# Each client gets its user by DEEPSIMHO_ZENOH_USER and its password file by DEEPSIMHO_ZENOH_PASSWORD_FILE.
version: "2.4"

services:
  router:
    command: ["--config", "/etc/zenoh/router-tls.json5"]
    volumes:
      - ./deploy/zenoh/router-tls.json5:/etc/zenoh/router-tls.json5:ro
      - ${DEEPSIMHO_SECRETS:-./deploy/secrets}/zenoh-credentials.txt:/run/secrets/zenoh-credentials.txt:ro
      - ./deploy/certs:/etc/zenoh/certs:ro

  simworker:
    command: ["simworker", "serve", "--connect", "tls/router:7447", "--procs", "0", "--connect-timeout", "300",
              "--zenoh-config", "/etc/zenoh/client-tls.json5"]
    environment:
      DEEPSIMHO_ZENOH_USER: worker
      DEEPSIMHO_ZENOH_PASSWORD_FILE: /run/secrets/worker-password
    volumes:
      - ./deploy/zenoh/client-tls.json5:/etc/zenoh/client-tls.json5:ro
      - ./deploy/certs/ca.pem:/etc/zenoh/certs/ca.pem:ro
      - ${DEEPSIMHO_SECRETS:-./deploy/secrets}/worker-password:/run/secrets/worker-password:ro
    healthcheck:
      test: ["CMD", "simworker", "ping", "--connect", "tls/router:7447", "--this-host",
             "--zenoh-config", "/etc/zenoh/client-tls.json5"]

  trainer:
    command: ["trainer", "demo", "--connect", "tls/router:7447", "--zenoh-config", "/etc/zenoh/client-tls.json5",
              "--data", "/data/synth", "--out", "/checkpoints/demo", "--label-cache", "/labels/labels.sqlite"]
    environment:
      DEEPSIMHO_ZENOH_USER: trainer
      DEEPSIMHO_ZENOH_PASSWORD_FILE: /run/secrets/trainer-password
    volumes:
      - ./deploy/zenoh/client-tls.json5:/etc/zenoh/client-tls.json5:ro
      - ./deploy/certs/ca.pem:/etc/zenoh/certs/ca.pem:ro
      - ${DEEPSIMHO_SECRETS:-./deploy/secrets}/trainer-password:/run/secrets/trainer-password:ro

  trainer-gpu:  # profile gpu (docker-compose.yml)
    command: ["sh", "-c", "trainer synth --out /data/synth-gpu --num 240 --image-size 96 --connect tls/router:7447
              --zenoh-config /etc/zenoh/client-tls.json5 --quiet && exec trainer train --config synthetic-cpu
              data.root=/data/synth-gpu out_dir=/checkpoints/gpu model.image_size=96 pool.connect=tls/router:7447
              pool.zenoh_config=/etc/zenoh/client-tls.json5 pool.label_cache=/labels/gpu.sqlite train.device=cuda"]
    environment:
      DEEPSIMHO_ZENOH_USER: trainer
      DEEPSIMHO_ZENOH_PASSWORD_FILE: /run/secrets/trainer-password
    volumes:
      - ./deploy/zenoh/client-tls.json5:/etc/zenoh/client-tls.json5:ro
      - ./deploy/certs/ca.pem:/etc/zenoh/certs/ca.pem:ro
      - ${DEEPSIMHO_SECRETS:-./deploy/secrets}/trainer-password:/run/secrets/trainer-password:ro
