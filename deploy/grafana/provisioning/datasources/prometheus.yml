# Grafana's data source: the Prometheus of docker-compose.yml, which scrapes mohe's /metrics.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: mohe-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
