#!/usr/bin/env bash
# Build the microswim image with podman, fully offline, run it, and check /healthz.
#
# usage: deploy/container-smoke.sh [options]
#   (default)          build through the real Dockerfile (rust builder stage -> runtime stage)
#   --prebuilt         build the binary on the host (cargo build --release --locked) and package it with
#                      the Dockerfile's `runtime-prebuilt` stage (skips the builder image; faster)
#   --context DIR      build context / cargo project (default: the repository root)
#   --port N           host port published on 127.0.0.1 (default 18080)
#   --wait SECS        how long to wait for /healthz to answer 200 (default 90)
#   --images-only      only make the local base images (debian:bookworm-slim, rust:1.95-slim-bookworm)
#   --build-only       make the images and build localhost/microswim:smoke, but do not run it
#   --keep             leave the container running at the end (it is removed on the next run)
#   --reset-storage    wipe this script's private podman storage ($STATE) and exit
#
# Why all this: no image registry is reachable here, so the FROM images are made locally
# (debootstrap from the apt mirror; the host's Rust toolchain copied in with buildah), and podman
# needs runc + lowered ulimits in this sandbox. See shared/notes/offline-tooling.md.
#
# Everything podman stores goes to a private state dir ($MICROSWIM_SMOKE_STATE, default
# /var/tmp/microswim-smoke): its own storage.conf/containers.conf, graphroot, runroot, tmp and
# network config. The machine's default podman storage is never touched, and --reset-storage
# only resets that private storage. Base images are kept there between runs (idempotent, fast reruns).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
CONTEXT="$ROOT"
MODE=dockerfile
PORT=18080
WAIT_SECS=90
IMAGES_ONLY=0
BUILD_ONLY=0
KEEP=0
RESET=0
STATE="${MICROSWIM_SMOKE_STATE:-/var/tmp/microswim-smoke}"
DRIVER="${MICROSWIM_SMOKE_DRIVER:-overlay}"
IMAGE=localhost/microswim:smoke
CTR=microswim-smoke
VOL=microswim-smoke-data
BASE_IMAGE=docker.io/library/debian:bookworm-slim
RUST_IMAGE=docker.io/library/rust:1.95-slim-bookworm
CA_BUNDLE=/etc/ssl/certs/ca-certificates.crt

while (($#)); do
  case "$1" in
    --prebuilt) MODE=prebuilt ;;
    --context) CONTEXT="$(cd "$2" && pwd)"; shift ;;
    --port) PORT="$2"; shift ;;
    --wait) WAIT_SECS="$2"; shift ;;
    --images-only) IMAGES_ONLY=1 ;;
    --build-only) BUILD_ONLY=1 ;;
    --keep) KEEP=1 ;;
    --reset-storage) RESET=1 ;;
    -h|--help) sed -n '2,23p' "$0"; exit 0 ;;
    *) echo "container-smoke: unknown argument: $1 (try --help)" >&2; exit 2 ;;
  esac
  shift
done

T0=$SECONDS
STEP_T=$SECONDS
TMP_ROOTFS=""      # debootstrap dir being built (removed on exit)
TMP_BUILDAH=""     # buildah working container being built (removed on exit)
RUN_STARTED=0      # container/volume to remove on exit
log()  { printf '[smoke %4ds] %s\n' "$((SECONDS - T0))" "$*"; }
step() { STEP_T=$SECONDS; log "== $*"; }
done_step() { log "   done in $((SECONDS - STEP_T)) s"; }
die()  { log "FAIL: $*"; exit 1; }

# ---- tools ----------------------------------------------------------------------------------
need_tools() {
  local missing=()
  for t in podman buildah runc debootstrap curl; do command -v "$t" >/dev/null || missing+=("$t"); done
  if ((${#missing[@]})); then
    step "installing container tools (missing: ${missing[*]})"
    bash "$ROOT/.ci/tools.sh" --containers
    done_step
  fi
  [[ $(id -u) -eq 0 ]] || die "run as root (rootless podman is not set up on these machines)"
}

# ---- private podman configuration -----------------------------------------------------------
setup_conf() {
  mkdir -p "$STATE"/{storage,run,tmp,networks,libpod-tmp}
  cat >"$STATE/storage.conf" <<EOF
[storage]
driver = "$DRIVER"
graphroot = "$STATE/storage"
runroot = "$STATE/run"
EOF
  # runc: crun fails here with "cgroups in hybrid mode not supported".
  # ulimits: the sandbox lacks CAP_SYS_RESOURCE, so podman's default rlimits cannot be applied.
  cat >"$STATE/containers.conf" <<EOF
[containers]
default_ulimits = ["nofile=1024:1024", "nproc=1024:1024"]

[engine]
runtime = "runc"
tmp_dir = "$STATE/libpod-tmp"

[network]
network_config_dir = "$STATE/networks"
EOF
  export CONTAINERS_STORAGE_CONF="$STATE/storage.conf"
  export CONTAINERS_CONF="$STATE/containers.conf"
  # buildah keeps RUN --mount=type=cache dirs and layer temp files under TMPDIR.
  export TMPDIR="$STATE/tmp"
  # A stale lock/rootless env from another tool must not redirect us.
  unset CONTAINER_HOST
}

reset_storage() {
  step "resetting private podman storage in $STATE"
  if [[ -f "$STATE/storage.conf" ]]; then
    setup_conf
    podman system reset -f || true
  fi
  rm -rf "$STATE"
  done_step
}

# ---- base images ----------------------------------------------------------------------------
debian_mirror() {
  if [[ -n "${MICROSWIM_DEBIAN_MIRROR:-}" ]]; then echo "$MICROSWIM_DEBIAN_MIRROR"; return; fi
  local m=""
  if [[ -f /etc/apt/sources.list.d/debian.sources ]]; then
    m="$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources)"
  fi
  if [[ -z "$m" && -f /etc/apt/sources.list ]]; then
    m="$(awk '$1 == "deb" && $3 == "bookworm" {print $2; exit}' /etc/apt/sources.list)"
  fi
  echo "${m:-http://deb.debian.org/debian}"
}

ensure_base_image() {
  if podman image exists "$BASE_IMAGE"; then
    log "base image $BASE_IMAGE already present"
    return
  fi
  local mirror rootfs
  mirror="$(debian_mirror)"
  rootfs="$STATE/rootfs.$$"
  TMP_ROOTFS="$rootfs"
  step "making $BASE_IMAGE with debootstrap --variant=minbase from $mirror"
  rm -rf "$rootfs"
  debootstrap --variant=minbase bookworm "$rootfs" "$mirror" >"$STATE/debootstrap.log" 2>&1 \
    || { tail -20 "$STATE/debootstrap.log"; die "debootstrap failed (log: $STATE/debootstrap.log)"; }
  # Trim like the official slim image: no apt lists, no caches.
  rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/*.bin "$rootfs"/var/cache/apt/archives/*.deb
  tar -C "$rootfs" -c . | podman import --quiet \
    --change 'CMD ["bash"]' \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    - "$BASE_IMAGE" >/dev/null
  rm -rf "$rootfs"
  TMP_ROOTFS=""
  done_step
}

ensure_rust_image() {
  if podman image exists "$RUST_IMAGE"; then
    log "builder image $RUST_IMAGE already present"
    return
  fi
  local sysroot ver c
  sysroot="$(rustc --print sysroot)"
  ver="$(rustc --version | awk '{print $2}')"
  [[ $ver == 1.95.* ]] || log "WARNING: host rustc is $ver, the image is tagged rust:1.95 anyway"
  step "making $RUST_IMAGE from $BASE_IMAGE + host toolchain $ver ($sysroot, without share/doc)"
  c="$(buildah from --pull-never "$BASE_IMAGE")"
  TMP_BUILDAH="$c"
  # Same packages as the official rust:*-slim image's build deps.
  buildah run --network host "$c" -- sh -c \
    'apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends gcc libc6-dev ca-certificates >/dev/null && rm -rf /var/lib/apt/lists/*'
  for d in bin lib libexec etc; do
    [[ -d "$sysroot/$d" ]] && buildah copy --quiet "$c" "$sysroot/$d" "/usr/local/rust/$d" >/dev/null
  done
  buildah run "$c" -- mkdir -p /usr/local/cargo/bin
  buildah config \
    --env RUSTUP_HOME=/usr/local/rustup \
    --env CARGO_HOME=/usr/local/cargo \
    --env RUST_VERSION="$ver" \
    --env PATH=/usr/local/cargo/bin:/usr/local/rust/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    "$c"
  buildah run "$c" -- cargo --version
  buildah commit --quiet --rm "$c" "$RUST_IMAGE" >/dev/null
  TMP_BUILDAH=""
  done_step
}

# ---- build ----------------------------------------------------------------------------------
build_image() {
  [[ -f "$CONTEXT/Cargo.toml" ]] || die "no Cargo.toml in build context $CONTEXT"
  # HEALTHCHECK is only kept in the docker manifest format (podman's default, OCI, drops it).
  local common=(--pull=never --network host --format docker --layers
                -v "$CA_BUNDLE:$CA_BUNDLE:ro" -f "$ROOT/Dockerfile" -t "$IMAGE")
  if [[ $MODE == prebuilt ]]; then
    step "cargo build --release --locked on the host ($CONTEXT)"
    (cd "$CONTEXT" && cargo build --release --locked --bin microswim)
    done_step
    local ctx="$STATE/prebuilt-context"
    rm -rf "$ctx"; mkdir -p "$ctx/target/release"
    cp "$CONTEXT/target/release/microswim" "$ctx/target/release/microswim"
    step "podman build --target runtime-prebuilt"
    podman build "${common[@]}" --target runtime-prebuilt "$ctx"
  else
    step "podman build (full Dockerfile: builder stage + runtime stage) of $CONTEXT"
    # The CA bundle mount is required: crates.io is reached through a TLS-intercepting proxy whose
    # CA is only in the host's bundle.
    podman build "${common[@]}" "$CONTEXT"
  fi
  done_step
  podman image ls --format '{{.Repository}}:{{.Tag}} {{.Size}}' "$IMAGE" | sed 's/^/    /'
}

# ---- run and probe --------------------------------------------------------------------------
# podman schedules HEALTHCHECK with systemd timers; there is no systemd here, so run/stop log
# harmless "unable to get systemd connection" errors (even with --health-interval disable, in 4.3).
# Drop those lines; the healthcheck is run by hand below.
podman_quiet() {
  local rc=0
  podman "$@" 2>"$STATE/podman.err" || rc=$?
  grep -v 'systemd connection' "$STATE/podman.err" >&2 || true
  return "$rc"
}

on_exit() {
  local rc=$?
  [[ -n $TMP_BUILDAH ]] && { buildah rm "$TMP_BUILDAH" >/dev/null 2>&1 || true; }
  [[ -n $TMP_ROOTFS ]] && rm -rf "$TMP_ROOTFS"
  if [[ $RUN_STARTED == 1 ]]; then
    if [[ $KEEP == 1 && $rc == 0 ]]; then
      log "--keep: container $CTR left running on 127.0.0.1:$PORT (use podman with CONTAINERS_CONF=$CONTAINERS_CONF CONTAINERS_STORAGE_CONF=$CONTAINERS_STORAGE_CONF)"
    else
      podman rm -f -t 0 "$CTR" >/dev/null 2>&1 || true
      podman volume rm -f "$VOL" >/dev/null 2>&1 || true
    fi
  fi
  if [[ $rc == 0 ]]; then log "OK (total $((SECONDS - T0)) s)"; else log "FAILED with exit code $rc (total $((SECONDS - T0)) s)"; fi
}
trap on_exit EXIT

run_and_probe() {
  podman rm -f -t 0 "$CTR" >/dev/null 2>&1 || true
  podman volume rm -f "$VOL" >/dev/null 2>&1 || true
  RUN_STARTED=1

  step "podman run -d -p 127.0.0.1:$PORT:8080 (read-only rootfs, data volume at /var/lib/microswim)"
  # The container listens on 0.0.0.0: with no key it would refuse to start (auth = auto), so
  # it gets a throw-away bootstrap key (random hex in the token format).
  local boot
  boot="msk_$(od -An -N8 -tx1 /dev/urandom | tr -d ' \n')_$(od -An -N32 -tx1 /dev/urandom | tr -d ' \n')"
  podman_quiet run -d --name "$CTR" \
    -p "127.0.0.1:$PORT:8080" \
    -e MICROSWIM_BOOTSTRAP_KEY="$boot" \
    --read-only --tmpfs /tmp \
    -v "$VOL:/var/lib/microswim" \
    "$IMAGE" >/dev/null

  local url="http://127.0.0.1:$PORT/healthz" code="" deadline=$((SECONDS + WAIT_SECS))
  while :; do
    code="$(curl -s -o "$STATE/healthz.body" -w '%{http_code}' --max-time 2 "$url" || true)"
    [[ $code == 200 ]] && break
    if [[ "$(podman inspect -f '{{.State.Running}}' "$CTR" 2>/dev/null)" != "true" ]]; then
      podman logs "$CTR" 2>&1 | tail -40
      die "container exited before /healthz answered (exit code $(podman inspect -f '{{.State.ExitCode}}' "$CTR"))"
    fi
    if ((SECONDS >= deadline)); then
      podman logs "$CTR" 2>&1 | tail -40
      die "GET $url did not return 200 within ${WAIT_SECS}s (last code: ${code:-none})"
    fi
    sleep 0.5
  done
  done_step
  log "GET /healthz -> $code $(cat "$STATE/healthz.body")"
  log "GET /readyz  -> $(curl -s -o /dev/null -w '%{http_code}' --max-time 2 "http://127.0.0.1:$PORT/readyz" || true)"
  log "GET /metrics -> $(curl -s --max-time 2 "http://127.0.0.1:$PORT/metrics" | grep -c '^microswim_' || true) microswim_* sample lines"
  log "user in container: $(podman exec "$CTR" id 2>/dev/null || podman inspect -f '{{.Config.User}}' "$CTR")"

  # Without systemd, podman cannot schedule HEALTHCHECK itself; run it once by hand.
  step "podman healthcheck run (the image's HEALTHCHECK: microswim healthcheck --url ...)"
  if podman healthcheck run "$CTR"; then log "   healthcheck: healthy"; else die "HEALTHCHECK reported unhealthy"; fi
  log "   image HEALTHCHECK: $(podman image inspect -f '{{json .Config.Healthcheck}}' "$IMAGE")"
  log "   podman inspect .State.Health: $(podman inspect -f '{{json .State.Health}}' "$CTR")"

  # The durable store on the data volume: a session and one frame survive kill -9.
  step "durable store: create a session, post a frame, podman kill -s KILL, start, read it back"
  local api="http://127.0.0.1:$PORT" id frames
  id="$(curl -s --max-time 5 -XPOST "$api/v1/sessions" -H 'content-type: application/json' -d '{}' \
    | sed -n 's/.*"id":"\([0-9a-f-]*\)".*/\1/p')"
  [[ -n $id ]] || die "POST /v1/sessions gave no id"
  code="$(curl -s -o /dev/null -w '%{http_code}' --max-time 5 -XPOST "$api/v1/sessions/$id/measurements" \
    -H 'content-type: application/json' -d '{"t": 0.0, "x": 0.003645, "y": 0.001645}')"
  [[ $code == 200 ]] || die "POST measurements -> $code"
  podman_quiet kill -s KILL "$CTR" >/dev/null
  podman wait "$CTR" >/dev/null 2>&1 || true
  podman_quiet start "$CTR" >/dev/null
  deadline=$((SECONDS + WAIT_SECS))
  until [[ "$(curl -s -o /dev/null -w '%{http_code}' --max-time 2 "$api/readyz" || true)" == 200 ]]; do
    ((SECONDS < deadline)) || die "no /readyz after the restart"
    sleep 0.5
  done
  frames="$(curl -s --max-time 5 "$api/v1/sessions/$id" | sed -n 's/.*"frames":\([0-9]*\).*/\1/p' | head -1)"
  done_step
  log "   session $id after kill -9 + start: frames = ${frames:-none}"
  log "   GET /v1/recordings/$id/export.csv -> $(curl -s --max-time 5 "$api/v1/recordings/$id/export.csv" | wc -l) lines (header, columns, 1 frame)"
  [[ $frames == 1 ]] || die "the session did not survive kill -9 (frames = ${frames:-none})"

  [[ $KEEP == 1 ]] && return 0

  step "podman stop (SIGTERM; graceful shutdown expected well under 15 s)"
  podman_quiet stop -t 15 "$CTR" >/dev/null
  local ec
  ec="$(podman inspect -f '{{.State.ExitCode}}' "$CTR")"
  done_step
  log "   exit code after SIGTERM: $ec"
  podman logs "$CTR" 2>&1 | tail -5 | sed 's/^/    | /'
  ((SECONDS - STEP_T < 15)) || die "container did not exit on SIGTERM within 15 s (was killed)"
  [[ $ec == 0 ]] || die "container exited with $ec after SIGTERM (expected 0)"
}

# ---- main -----------------------------------------------------------------------------------
need_tools
if [[ $RESET == 1 ]]; then reset_storage; exit 0; fi
setup_conf
log "state dir $STATE (storage driver $DRIVER), context $CONTEXT, mode $MODE"
ensure_base_image
[[ $MODE == dockerfile || $IMAGES_ONLY == 1 ]] && ensure_rust_image
if [[ $IMAGES_ONLY == 1 ]]; then
  podman image ls | sed 's/^/    /'
  exit 0
fi
build_image
if [[ $BUILD_ONLY == 1 ]]; then
  log "built $IMAGE"
  exit 0
fi
run_and_probe
