# A fleet of three mohe replicas on one host: Redis (AOF) holds the shared state (profiles,
# camera leases, events, tickets, track history), nginx spreads requests over the replicas,
# Mosquitto receives each event once, from the camera's owner.
#   docker compose -f deploy/fleet/docker-compose.yml up --build
#   curl -i http://127.0.0.1:8000/cameras      # X-Mohe-Replica names who answered
x-mohe: &mohe
  build:
    context: ../..
  image: mohe:latest
  depends_on:
    redis:
      condition: service_healthy
    mosquitto:
      condition: service_started
  volumes:
    # seeds an empty Redis with these profiles on the first start; Redis is the store after
    - ../../calibrations:/app/calibrations:ro
  restart: unless-stopped
  # SIGTERM releases the camera leases at once; the grace covers in-flight requests.
  stop_grace_period: 20s

x-mohe-env: &mohe-env
  MOHE_REDIS_URL: redis://redis:6379/0
  MOHE_CALIBRATIONS: /app/calibrations
  MOHE_LEASE_TTL_S: "10"
  MOHE_MQTT_URL: mqtt://mosquitto:1883
  MOHE_LOG_LEVEL: info
  # nginx's network (Docker's private pools): the per-address budgets count the client its
  # X-Forwarded-For names, not nginx (the replicas publish no port of their own)
  MOHE_TRUSTED_PROXIES: "172.16.0.0/12,192.168.0.0/16"
  # MOHE_API_KEY: change-me-please   # the same key on every replica
  # MOHE_MAX_CAMERAS: "150"          # what one replica may own

services:
  redis:
    image: redis:7.2
    command:
      - redis-server
      - --appendonly
      - "yes"
      - --appendfsync
      - everysec
      # never evict: a lease or a profile must not vanish under memory pressure
      - --maxmemory-policy
      - noeviction
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 2s
      retries: 10
    restart: unless-stopped

  mohe-1:
    <<: *mohe
    hostname: mohe-1
    environment:
      <<: *mohe-env
      MOHE_REPLICA_ID: mohe-1

  mohe-2:
    <<: *mohe
    hostname: mohe-2
    environment:
      <<: *mohe-env
      MOHE_REPLICA_ID: mohe-2

  mohe-3:
    <<: *mohe
    hostname: mohe-3
    environment:
      <<: *mohe-env
      MOHE_REPLICA_ID: mohe-3

  mosquitto:
    image: eclipse-mosquitto:2
    volumes:
      - ./mosquitto.conf:/mosquitto/config/mosquitto.conf:ro
    ports:
      - "1883:1883"
    restart: unless-stopped

  nginx:
    image: nginx:1.27
    depends_on:
      - mohe-1
      - mohe-2
      - mohe-3
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "8000:80"
    restart: unless-stopped

volumes:
  redis-data:
