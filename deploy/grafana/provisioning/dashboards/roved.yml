# Grafana provisioning: loads deploy/grafana/dashboards/*.json (mounted at
# /var/lib/grafana/dashboards) into a "roved" folder.
apiVersion: 1
providers:
  - name: roved
    folder: roved
    type: file
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
