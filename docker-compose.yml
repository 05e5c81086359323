# distmocap over several machines, as containers on one compose network (README, "Several
# machines: docker-compose"):
#
#   capture      generates the demo capture into the named volume `capture` (once; kept after)
#   keys         makes a CURVE key pair for the coordinator and each worker (`distmocap keys`)
#                into the named volume `keys` (once; kept after), the coordinator's public key
#                in keys/authorized; every other service mounts it read-only
#   worker1..3   `distmocap worker`: each hosts its share of the reconstruction tree's nodes,
#                serving only the coordinator's key; every socket between containers is
#                encrypted and authenticated (CURVE)
#   coordinator  `distmocap run --config configs/compose.toml`: reads the capture (read-only),
#                streams it through the workers' nodes, writes the results to ./results/demo/
#
#   docker compose up --build        (or: docker-compose up --build)
#
# The workers' addresses, the capture paths and the results folder are in configs/compose.toml;
# tests/test_compose.py checks that the two files agree.
version: "3.8"

x-distmocap: &distmocap
  build:
    context: .
    dockerfile: Dockerfile
  image: distmocap:local
  init: true
  networks:
    - mocap

services:
  capture:
    <<: *distmocap
    entrypoint: ["sh", "-c"]
    command:
      - >-
        if [ -f /data/demo/calibration.toml ] && [ -f /data/demo/centroids.csv ]
        && [ -f /data/demo/truth.csv ];
        then echo "capture: /data/demo already holds the demo capture; kept";
        else exec distmocap generate --config configs/demo.toml --out /data/demo; fi
    volumes:
      - capture:/data

  # Runs as root only to hand each secret key to the user id that reads it: the coordinator's
  # (DISTMOCAP_UID, as below) and the workers' (the image's user distmocap, 1000). Secret keys
  # are 0600, public keys and the folder readable by all.
  keys:
    <<: *distmocap
    user: "0:0"
    entrypoint: ["sh", "-c"]
    command:
      - >-
        set -e; cd /keys;
        for name in coordinator worker1 worker2 worker3;
        do [ -f "$$name.key_secret" ] || distmocap keys --name "$$name" --out /keys; done;
        mkdir -p authorized; cp coordinator.key authorized/coordinator.key;
        chown "$${DISTMOCAP_UID:-1000}:$${DISTMOCAP_GID:-1000}" coordinator.key_secret;
        chown 1000:1000 worker1.key_secret worker2.key_secret worker3.key_secret;
        chmod 0755 /keys authorized; echo "keys: /keys holds the run's key pairs"
    environment:
      DISTMOCAP_UID: "${DISTMOCAP_UID:-1000}"
      DISTMOCAP_GID: "${DISTMOCAP_GID:-1000}"
    volumes:
      - keys:/keys

  worker1:
    <<: *distmocap
    command: ["worker", "--listen", "tcp://0.0.0.0:7100",
              "--secret-key", "/keys/worker1.key_secret", "--authorized", "/keys/authorized"]
    depends_on:
      keys:
        condition: service_completed_successfully
    expose:
      - "7100"
    volumes:
      - keys:/keys:ro

  worker2:
    <<: *distmocap
    command: ["worker", "--listen", "tcp://0.0.0.0:7100",
              "--secret-key", "/keys/worker2.key_secret", "--authorized", "/keys/authorized"]
    depends_on:
      keys:
        condition: service_completed_successfully
    expose:
      - "7100"
    volumes:
      - keys:/keys:ro

  worker3:
    <<: *distmocap
    command: ["worker", "--listen", "tcp://0.0.0.0:7100",
              "--secret-key", "/keys/worker3.key_secret", "--authorized", "/keys/authorized"]
    depends_on:
      keys:
        condition: service_completed_successfully
    expose:
      - "7100"
    volumes:
      - keys:/keys:ro

  coordinator:
    <<: *distmocap
    command: ["run", "--config", "configs/compose.toml"]
    # the results land in ./results on the host, owned by this user id
    user: "${DISTMOCAP_UID:-1000}:${DISTMOCAP_GID:-1000}"
    depends_on:
      capture:
        condition: service_completed_successfully
      keys:
        condition: service_completed_successfully
      worker1:
        condition: service_started
      worker2:
        condition: service_started
      worker3:
        condition: service_started
    volumes:
      - capture:/data:ro
      - keys:/keys:ro
      - ./results:/results

networks:
  mocap: {}

volumes:
  capture: {}
  keys: {}
