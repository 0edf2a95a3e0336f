# fare on CPU: multi-stage release build, non-root runtime, gRPC health check.
# Not built on the development machines (no Docker engine there); see the README.
#
#   docker build -f docker/Dockerfile -t fare .
#   docker run --rm -p 50051:50051 fare                 # embedded default (small preset)
#   docker run --rm -p 50051:50051 -v /models:/models:ro fare serve \
#       --config /etc/fare/lingbot-va-robotwin.toml --device cpu

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p fare-cli && cp target/release/fare /usr/local/bin/fare

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /var/lib/fare --create-home fare
COPY --from=build /usr/local/bin/fare /usr/local/bin/fare
COPY config/ /etc/fare/
USER fare
WORKDIR /var/lib/fare
# Inside the container listen on all interfaces; publish the port deliberately.
ENV FARE_BIND=0.0.0.0:50051
EXPOSE 50051
# SERVING only once the model is warm (the small preset is generated at start-up).
HEALTHCHECK --interval=15s --timeout=6s --start-period=300s --retries=3 \
    CMD ["fare", "health", "--server", "http://127.0.0.1:50051"]
ENTRYPOINT ["fare"]
CMD ["serve"]
