# Grafana provisioning: the compose deployment's Prometheus as the data
# source the roved dashboard names (uid roved-prometheus).
apiVersion: 1
datasources:
  - name: roved Prometheus
    uid: roved-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
