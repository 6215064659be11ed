# syntax=docker/dockerfile:1
#
# CPU image for the bevvlm gRPC planner.
#
# The build context is the REPOSITORY ROOT:
#   docker build -f deploy/Dockerfile -t bevvlm:0.1.0 .
# BuildKit reads deploy/Dockerfile.dockerignore (next to this file) for the context filter.

ARG RUST_VERSION=1.95
ARG DEBIAN_RELEASE=bookworm

# ---- build -------------------------------------------------------------------------------------
FROM rust:${RUST_VERSION}-${DEBIAN_RELEASE} AS builder
WORKDIR /src

# Only the build inputs (the model is copied into the runtime stage, so changing it does not
# invalidate the compile). Add any new top-level build input (e.g. a directory read by
# include_str!) here and to Dockerfile.dockerignore.
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto ./proto
COPY src ./src

# protox compiles the .proto files in build.rs: no system protoc is needed.
# target/ lives in a cache mount, so the binary is copied out of it in the same RUN.
RUN --mount=type=cache,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,target=/usr/local/cargo/git,sharing=locked \
    --mount=type=cache,target=/src/target,sharing=locked \
    cargo build --release --locked --bin bevvlm \
 && install -D -m 0755 target/release/bevvlm /out/bevvlm

# ---- runtime -----------------------------------------------------------------------------------
FROM debian:${DEBIAN_RELEASE}-slim

RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 bevvlm \
 && useradd --system --uid 10001 --gid 10001 --no-create-home --home-dir /nonexistent \
      --shell /usr/sbin/nologin bevvlm

COPY --from=builder /out/bevvlm /usr/local/bin/bevvlm
# The embedded default model (the server's default --model / BEVVLM_MODEL).
COPY models/default /opt/bevvlm/model

# Mount point for your own model directory; select it with BEVVLM_MODEL=/models/<dir>.
VOLUME ["/models"]

# 50051: gRPC (bevvlm.v1.Planner, grpc.health.v1.Health, reflection); 9090: GET /metrics.
EXPOSE 50051 9090

LABEL org.opencontainers.image.title="bevvlm" \
      org.opencontainers.image.description="BEV-VLM trajectory planning gRPC server (CPU)"

USER 10001:10001
ENTRYPOINT ["bevvlm"]
CMD ["serve"]
