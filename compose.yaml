# lipsdf: the query service, a fit worker and Redis, sharing one store volume.
#   docker compose up --build            (then: curl http://127.0.0.1:8000/healthz)
#   docker compose up --scale worker=3   (more fit workers on the same queue; each job runs once)
# Configuration is only through LIPSDF_ variables (docs/deploy.md). Put API keys in .env next to this
# file (LIPSDF_API_KEYS=key1,key2) rather than here.
#
# Redis holds the job queue (LIPSDF_QUEUE_URL); bundles and uploaded meshes stay on the shared store volume.

x-lipsdf-environment: &lipsdf-environment
  LIPSDF_STORE: /data/store
  LIPSDF_QUEUE_URL: redis://redis:6379/0
  LIPSDF_API_KEYS: ${LIPSDF_API_KEYS:-}

services:
  service:
    build: {context: ., target: service}
    image: lipsdf-service
    environment:
      <<: *lipsdf-environment
      LIPSDF_WORKERS: "0"            # fits run in the worker service, not inside the API container
      LIPSDF_METRICS_PUBLIC: "false"
    ports: ["8000:8000"]
    volumes: [store:/data/store]
    depends_on:
      redis: {condition: service_healthy}
    stop_grace_period: 40s           # > LIPSDF_GRACEFUL_SHUTDOWN_S (30): in-flight queries finish
    cpus: 2                          # query threads follow this quota (LIPSDF_QUERY_THREADS default)
    restart: unless-stopped

  worker:
    build: {context: ., target: worker}
    image: lipsdf-worker
    environment:
      <<: *lipsdf-environment
      LIPSDF_WORKER_CONCURRENCY: "1"
    volumes: [store:/data/store]
    depends_on:
      redis: {condition: service_healthy}
    stop_grace_period: 60s           # SIGTERM: running fits stop and go back to the queue
    restart: unless-stopped

  redis:
    image: redis:7-bookworm
    command: ["redis-server", "--appendonly", "yes"]   # jobs survive a Redis restart
    volumes: [redis:/data]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

volumes:
  store:
  redis:
