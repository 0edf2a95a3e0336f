# fare + vLLM serving the Robo-Dopamine GRM progress model, on one GPU host.
# Not run on the development machines (no Docker engine); see the README.
#
#   MODELS=/models docker compose -f docker/compose.yaml up
#
# Expects under $MODELS: lingbot-va-posttrain-robotwin/ (transformer/, vae/, text_encoder/,
# tokenizer/) and Robo-Dopamine-GRM-2.0-8B-Preview/ (a Hugging Face model folder).
services:
  grm:
    image: vllm/vllm-openai:latest
    command:
      - --model=/models/Robo-Dopamine-GRM-2.0-8B-Preview
      - --served-model-name=Robo-Dopamine-GRM-2.0-8B-Preview
      - --max-model-len=16384
      - --gpu-memory-utilization=0.35
      - --enable-prefix-caching
      - --limit-mm-per-prompt={"image":8}
    volumes:
      - ${MODELS:-/models}:/models:ro
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]
    healthcheck:
      # GET /v1/models answers once the model is loaded (what fare's probe uses too).
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v1/models', timeout=5)"]
      interval: 20s
      timeout: 10s
      start_period: 600s
      retries: 3

  fare:
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    command: ["serve", "--config", "/etc/fare/lingbot-va-robotwin.toml"]
    environment:
      FARE_MODEL_DIR: /models/lingbot-va-posttrain-robotwin
      FARE_PROGRESS_URL: http://grm:8000/v1
    ports:
      - "127.0.0.1:50051:50051"
    volumes:
      - ${MODELS:-/models}:/models:ro
    depends_on:
      grm:
        condition: service_healthy
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]
    healthcheck:
      test: ["CMD", "fare", "health", "--server", "http://127.0.0.1:50051"]
      interval: 20s
      timeout: 6s
      start_period: 900s
      retries: 3
