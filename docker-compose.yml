# roved as a deployment: each service in its own container, all of them
# Zenoh clients of one zenohd router, Prometheus scraping every /metrics.
#
#   deploy/docker/build.sh                 # images, built on this machine
#   docker-compose up                      # trains the quick-start run
#   docker-compose up --scale labeller=3   # three labeller replicas
#
# The run directory is the named volume `runs` (checkpoints, ledger, label
# journal, decision log, metrics.csv, success.png): `down` then `up` again
# resumes from the last checkpoint. ROVED_CONFIG picks the run config from
# the image's deploy/ (default the quick start), ROVED_RUN its name, which
# must be the config's run.name. The Gemini key is passed through from the
# environment (GEMINI_API_KEY), never written here.
version: "2.4"

x-roved: &roved
  image: roved:latest
  restart: on-failure
  volumes:
    - runs:/runs
  environment: &env
    ROVED_CONFIG: ${ROVED_CONFIG:-deploy/quickstart.toml}
    ROVED_RUN_DIR: /runs/${ROVED_RUN:-quickstart}
    ROVED_ZENOH_MODE: client
    ROVED_ZENOH_CONNECT: tcp/zenohd:7447
    ROVED_METRICS_ADDR: 0.0.0.0:9100
  depends_on: [zenohd]

services:
  zenohd:
    image: roved-zenohd:latest
    restart: unless-stopped
    ports: ["${ROVED_ZENOHD_PORT:-7447}:7447"]

  oracle:
    <<: *roved
    command: roved-oracle
    environment:
      <<: *env
      ROVED_INSTANCE: oracle
      GEMINI_API_KEY: ${GEMINI_API_KEY:-}

  router:
    <<: *roved
    command: roved-router
    environment:
      <<: *env
      ROVED_INSTANCE: router

  labeller:
    <<: *roved
    command: roved-labeller
    environment:
      <<: *env
      # Each replica is named by its container's hostname.
      RAYON_NUM_THREADS: "1"

  learner:
    <<: *roved
    command: roved-learner
    environment:
      <<: *env
      ROVED_INSTANCE: learner
      ROVED_RESUME_IF_SAVED: "true"

  actor:
    <<: *roved
    command: roved-actor
    environment:
      <<: *env
      ROVED_INSTANCE: actor

  monitor:
    <<: *roved
    restart: "no"
    command: roved monitor
    environment:
      <<: *env
      ROVED_INSTANCE: monitor

  prometheus:
    image: roved-prometheus:latest
    restart: unless-stopped
    ports: ["${ROVED_PROMETHEUS_PORT:-9090}:9090"]

  # For users who have Grafana (`docker-compose --profile grafana up`): the
  # roved dashboard and its data source, provisioned from deploy/grafana/.
  # No image can be built here; ROVED_GRAFANA_IMAGE names the one you have.
  grafana:
    image: ${ROVED_GRAFANA_IMAGE:-grafana/grafana-oss:10.4.2}
    profiles: [grafana]
    restart: unless-stopped
    depends_on: [prometheus]
    ports: ["${ROVED_GRAFANA_PORT:-3000}:3000"]
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro

volumes:
  runs:
