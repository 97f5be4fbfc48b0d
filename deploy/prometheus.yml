global:
  scrape_interval: 15s
scrape_configs:
  - job_name: mohe
    metrics_path: /metrics
    static_configs:
      - targets: ["mohe:8000"]
    # With MOHE_API_KEY set, add:
    # authorization:
    #   credentials: change-me-please
