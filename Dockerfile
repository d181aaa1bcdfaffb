# microswim service image.
# (No "# syntax=" line on purpose: it would make BuildKit pull a frontend image from a registry; the
# built-in frontend of Docker >= 23 and buildah/podman >= 1.24/4.0 support RUN --mount and COPY --chmod.)
#
#   docker build -t microswim .                       # BuildKit (Docker >= 23 default)
#   podman build --format docker -t microswim .       # podman >= 4.3; --format docker keeps HEALTHCHECK
#
# Stages:
#   build             rust:1.95-slim-bookworm; `cargo build --release --locked`. The cargo registry and
#                     target/ are BuildKit/buildah cache mounts, so a source-only change recompiles only
#                     the microswim crate, never the dependency graph (and no dummy-src trick is needed,
#                     which would break whenever a bench/test/build.rs target is added to Cargo.toml).
#   runtime-base      debian:bookworm-slim + non-root user 10001 + data dir + env/healthcheck/entrypoint.
#   runtime-prebuilt  runtime-base + a binary built on the host (`--target runtime-prebuilt`, context
#                     must contain target/release/microswim; see deploy/container-smoke.sh --prebuilt).
#   runtime           runtime-base + the binary from `build` (the default, last stage).
#
# The runtime image needs no apt packages: the service makes no outbound TLS connections (so no
# ca-certificates) and SQLite is expected to be linked in (rusqlite "bundled").

############################################################################################
FROM rust:1.95-slim-bookworm AS build

# CARGO_HOME is /usr/local/cargo in the official image already; pin it so the cache mount below
# also matches locally-made builder images.
ENV CARGO_HOME=/usr/local/cargo \
    CARGO_TERM_COLOR=never \
    CARGO_NET_RETRY=5 \
    CARGO_INCREMENTAL=0

WORKDIR /src
COPY . .

RUN --mount=type=cache,id=microswim-cargo-registry,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,id=microswim-target,target=/src/target,sharing=locked \
    cargo build --release --locked --bin microswim \
 && install -D -m 0755 target/release/microswim /out/microswim

############################################################################################
FROM debian:bookworm-slim AS runtime-base

LABEL org.opencontainers.image.title="microswim" \
      org.opencontainers.image.description="State estimation service for an acoustic bubble-powered micro-swimmer (HTTP + WebSocket)" \
      org.opencontainers.image.licenses="MIT OR Apache-2.0"

# Fixed uid/gid 10001 so Kubernetes runAsUser/fsGroup and volume ownership line up.
# /var/lib/microswim holds the SQLite store; /etc/microswim is where the config file is mounted.
RUN groupadd --gid 10001 microswim \
 && useradd --uid 10001 --gid 10001 --home-dir /var/lib/microswim --no-create-home \
            --no-log-init --shell /usr/sbin/nologin microswim \
 && install -d -o 10001 -g 10001 -m 0750 /var/lib/microswim \
 && install -d -m 0755 /etc/microswim

ENV MICROSWIM_LISTEN=0.0.0.0:8080 \
    MICROSWIM_DB_PATH=/var/lib/microswim/microswim.db \
    MICROSWIM_LOG_FORMAT=json

WORKDIR /var/lib/microswim
USER 10001:10001
EXPOSE 8080

# No curl in the image: the binary probes itself (`microswim healthcheck` exits 0 on HTTP 200, else 1).
# The URL assumes the default port; change it together with MICROSWIM_LISTEN.
HEALTHCHECK --interval=15s --timeout=3s --start-period=10s --retries=3 \
    CMD ["microswim", "healthcheck", "--url", "http://127.0.0.1:8080/healthz"]

# The service handles SIGTERM itself (readiness -> 503, WebSockets closed with 1001, then exit).
STOPSIGNAL SIGTERM
# Effective command: `microswim serve`. ENTRYPOINT is the binary so that
# `podman run IMAGE healthcheck --url ...` or `IMAGE --help` work without --entrypoint.
ENTRYPOINT ["microswim"]
CMD ["serve"]

############################################################################################
FROM runtime-base AS runtime-prebuilt
COPY --chmod=0755 target/release/microswim /usr/local/bin/microswim

############################################################################################
FROM runtime-base AS runtime
COPY --from=build /out/microswim /usr/local/bin/microswim
