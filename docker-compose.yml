# N replicas of the depth service behind nginx (official image; config in deploy/nginx/nginx.conf):
#   mrm-export ... --output models/monoresmatch.onnx      # the model the image ships (models/README.md)
#   MRM_REPLICAS=4 docker compose up --build              # then: http://127.0.0.1:8080/v1/depth, /v2/...
# Each replica gets MRM_THREADS cores (cpus = MRM_THREADS): replicas x threads should not exceed the host's cores.
services:
  depth:
    build: .
    image: monoresmatch-serve:0.1.0
    environment:
      MRM_HOST: 0.0.0.0
      MRM_PORT: "8000"
      MRM_MODEL_PATH: /models/monoresmatch.onnx
      MRM_THREADS: ${MRM_THREADS:-2}
      MRM_QUEUE_SIZE: "8"
      MRM_TIMEOUT_S: "30"
      MRM_LOG_FORMAT: json
    expose:
      - "8000"
    user: "10001:10001"
    read_only: true
    tmpfs:
      - /tmp:size=64m
    security_opt:
      - no-new-privileges:true
    cap_drop:
      - ALL
    stop_grace_period: 40s
    deploy:
      replicas: ${MRM_REPLICAS:-2}
      resources:
        limits:
          cpus: ${MRM_THREADS:-2}
          memory: 3g
    healthcheck:
      test: ["CMD", "python", "-m", "service.healthcheck"]
      interval: 10s
      timeout: 5s
      start_period: 120s
      retries: 3
  lb:
    image: nginx:1.27-alpine
    ports:
      - "127.0.0.1:8080:8080"
    volumes:
      - ./deploy/nginx/nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      depth:
        condition: service_healthy
