# Prometheus in the compose deployment: every roved service serves
# /metrics on port 9100 of its container. Targets are found by DNS on the
# compose service names (Docker's DNS answers one A record per replica), so
# labeller replicas that join or leave are scraped within refresh_interval.
global:
  scrape_interval: 5s
  evaluation_interval: 5s

rule_files:
  - /etc/prometheus/roved-rules.yml

scrape_configs:
  - job_name: roved
    dns_sd_configs:
      - names: [learner, actor, router, oracle, labeller]
        type: A
        port: 9100
        refresh_interval: 5s
    relabel_configs:
      # compose_service="labeller" etc.: the DNS name that found the target
      # (every roved metric also carries its own service label).
      - source_labels: [__meta_dns_name]
        target_label: compose_service
  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
