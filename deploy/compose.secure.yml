# Override for docker-compose.yml: user/password authentication, access control limited to the
# deepsimho/default/** namespace, and TLS. Before the first start:
#   deploy/make-certs.sh deploy/certs router                 # test CA and a certificate for host "router"
#   cp deploy/zenoh/credentials.example.txt deploy/credentials.txt   # then change the passwords, here and in
#   deploy/zenoh/client-tls.json5 (workers) / a copy with user "trainer" (trainer)
# Run: docker compose -f docker-compose.yml -f deploy/compose.secure.yml up --build
version: "2.4"

services:
  router:
    command: ["--config", "/etc/zenoh/router-tls.json5"]
    volumes:
      - ./deploy/zenoh/router-tls.json5:/etc/zenoh/router-tls.json5:ro
      - ./deploy/credentials.txt:/etc/zenoh/credentials.txt:ro
      - ./deploy/certs:/etc/zenoh/certs:ro

  simworker:
    command: ["simworker", "serve", "--connect", "tls/router:7447", "--procs", "0", "--connect-timeout", "300",
              "--zenoh-config", "/etc/zenoh/client-tls.json5"]
    volumes:
      - ./deploy/zenoh/client-tls.json5:/etc/zenoh/client-tls.json5:ro
      - ./deploy/certs/ca.pem:/etc/zenoh/certs/ca.pem:ro
    healthcheck:
      test: ["CMD", "simworker", "ping", "--connect", "tls/router:7447", "--this-host",
             "--zenoh-config", "/etc/zenoh/client-tls.json5"]

  trainer:
    command: ["trainer", "demo", "--connect", "tls/router:7447", "--zenoh-config", "/etc/zenoh/client-tls.json5",
              "--data", "/data/synth", "--out", "/checkpoints/demo", "--label-cache", "/labels/labels.sqlite"]
    volumes:
      - ./deploy/zenoh/client-tls.json5:/etc/zenoh/client-tls.json5:ro
      - ./deploy/certs/ca.pem:/etc/zenoh/certs/ca.pem:ro

  trainer-gpu:  # profile gpu (docker-compose.yml)
    command: ["sh", "-c", "trainer synth --out /data/synth-gpu --num 240 --image-size 96 --connect tls/router:7447
              --zenoh-config /etc/zenoh/client-tls.json5 --quiet && exec trainer train --config synthetic-cpu
              data.root=/data/synth-gpu out_dir=/checkpoints/gpu model.image_size=96 pool.connect=tls/router:7447
              pool.zenoh_config=/etc/zenoh/client-tls.json5 pool.label_cache=/labels/gpu.sqlite train.device=cuda"]
    volumes:
      - ./deploy/zenoh/client-tls.json5:/etc/zenoh/client-tls.json5:ro
      - ./deploy/certs/ca.pem:/etc/zenoh/certs/ca.pem:ro
