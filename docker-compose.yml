# The service with the calibrations folder mounted, and a Prometheus scraping /metrics.
services:
  mohe:
    build: .
    image: mohe:latest
    ports:
      - "8000:8000"
    environment:
      MOHE_CALIBRATIONS: /app/calibrations
      MOHE_LOG_LEVEL: info
      # MOHE_API_KEY: change-me-please   # set to require X-API-Key on every route but health
    volumes:
      - ./calibrations:/app/calibrations:ro
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.0
    depends_on:
      - mohe
    ports:
      - "9090:9090"
    volumes:
      - ./deploy/prometheus.yml:/etc/prometheus/prometheus.yml:ro

  # Grafana with the Prometheus data source and the mohe fleet dashboard provisioned
  # (deploy/grafana); http://127.0.0.1:3000, admin / admin on first login.
  grafana:
    image: grafana/grafana:11.1.0
    depends_on:
      - prometheus
    ports:
      - "3000:3000"
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "false"
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
