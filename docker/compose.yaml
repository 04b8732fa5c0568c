# Two a4a replicas behind nginx (gRPC load balancing per call) and Prometheus scraping each
# replica (docs/deploy.md, "Compose"). From the repository root:
#   docker compose -f docker/compose.yaml up --build
# then gRPC on 127.0.0.1:50051 (through nginx) and Prometheus on 127.0.0.1:9090.
# `--scale a4a=N` changes the replica count; nginx and Prometheus find them by DNS.
name: a4a

services:
  a4a:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: localhost/a4a-server:cpu
    deploy:
      replicas: 2
    # The server drains on SIGTERM for --drain-timeout-secs and exits within one second more;
    # the init forwards the signal and reaps children.
    init: true
    stop_signal: SIGTERM
    stop_grace_period: 15s
    environment:
      A4A_DRAIN_TIMEOUT_SECS: "10"
      RUST_LOG: info
      # Serving checkpoints instead of the embedded tiny models: put them and a models.toml in
      # ./models next to this file, uncomment the volume below, and set
      # A4A_CONFIG: /models/models.toml
    # volumes:
    #   - ./models:/models:ro
    expose:
      - "50051"
      - "9187"

  lb:
    image: nginx:1.28
    depends_on:
      - a4a
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "127.0.0.1:50051:50051"

  prometheus:
    image: prom/prometheus:v3.5.0
    depends_on:
      - a4a
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "127.0.0.1:9090:9090"
