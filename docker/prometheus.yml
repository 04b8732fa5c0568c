# Prometheus for compose.yaml: every a4a replica's metrics listener, found by DNS.
global:
  scrape_interval: 5s

scrape_configs:
  - job_name: a4a
    dns_sd_configs:
      - names: [a4a]
        type: A
        port: 9187
        refresh_interval: 10s
