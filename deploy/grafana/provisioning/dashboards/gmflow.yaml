# Grafana dashboard provisioning: load the JSON dashboards compose mounts at this path.
apiVersion: 1
providers:
  - name: gmflow
    folder: GMFlow
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
