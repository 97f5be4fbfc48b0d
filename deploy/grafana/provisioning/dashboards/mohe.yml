# Load the dashboards in deploy/grafana/dashboards (mounted at /var/lib/grafana/dashboards).
apiVersion: 1
providers:
  - name: mohe
    folder: mohe
    type: file
    disableDeletion: true
    options:
      path: /var/lib/grafana/dashboards
