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
