# distmocap over several machines, as containers on one compose network (README, "Several
# machines: docker-compose"):
#
#   capture      generates the demo capture into the named volume `capture` (once; kept after)
#   worker1..3   `distmocap worker`: each hosts its share of the reconstruction tree's nodes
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

  worker1:
    <<: *distmocap
    command: ["worker", "--listen", "tcp://0.0.0.0:7100"]
    expose:
      - "7100"

  worker2:
    <<: *distmocap
    command: ["worker", "--listen", "tcp://0.0.0.0:7100"]
    expose:
      - "7100"

  worker3:
    <<: *distmocap
    command: ["worker", "--listen", "tcp://0.0.0.0:7100"]
    expose:
      - "7100"

  coordinator:
    <<: *distmocap
    command: ["run", "--config", "configs/compose.toml"]
    # the results land in ./results on the host, owned by this user id
    user: "${DISTMOCAP_UID:-1000}:${DISTMOCAP_GID:-1000}"
    depends_on:
      capture:
        condition: service_completed_successfully
      worker1:
        condition: service_started
      worker2:
        condition: service_started
      worker3:
        condition: service_started
    volumes:
      - capture:/data:ro
      - ./results:/results

networks:
  mocap: {}

volumes:
  capture: {}
