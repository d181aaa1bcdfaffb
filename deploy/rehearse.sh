#!/usr/bin/env bash
# Failover rehearsal on one machine with real parts: a PostgreSQL server (Debian package,
# started here in a temporary directory on a loopback port), three microswim replicas on
# loopback sharing it, nginx (deploy/nginx/microswim.conf) in front. The client
# (examples/rehearse.rs) streams circle_default through nginx, submits a ρ-fitting job to the
# replica serving the session, kill -9s that replica at frame 300, reconnects through nginx and
# resumes; it exits non-zero when an acknowledged frame is missing, an estimate differs from the
# uninterrupted run, or the job is not finished by another replica.
#
#   deploy/rehearse.sh                # the failover rehearsal (about a minute after the build)
#   deploy/rehearse.sh --throughput   # then ws_load through nginx: 3 replicas, then 1
#
# Needs: cargo, python3, curl, PostgreSQL server binaries (/usr/lib/postgresql/*/bin or
# MICROSWIM_PG_BIN), nginx (.ci/tools.sh installs postgresql and nginx-light). LEASE_SECS
# (default 2, the shipped lease_secs) sets the replicas' leases. KEEP=1 keeps the work directory.
set -euo pipefail

ROOT="$(cd "$(dirname "$0")/.." && pwd)"
LEASE="${LEASE_SECS:-2}"
THROUGHPUT=0
[[ "${1:-}" == "--throughput" ]] && THROUGHPUT=1
WORK="$(mktemp -d /tmp/microswim-rehearsal.XXXXXX)"
chmod 755 "$WORK"
log() { printf '[rehearse] %s\n' "$*" >&2; }

replica_pids=()
nginx_started=0
PG_BIN="${MICROSWIM_PG_BIN:-}"
cleanup() {
  for p in "${replica_pids[@]}"; do kill "$p" 2>/dev/null || true; done
  if [[ $nginx_started == 1 ]]; then nginx -p "$WORK/nginx/" -c "$WORK/nginx/nginx.conf" -s stop 2>/dev/null || true; fi
  if [[ -n "$PG_BIN" && -d "$WORK/pg" ]]; then as_pg "$PG_BIN/pg_ctl" -D "$WORK/pg" -m fast -w stop >/dev/null 2>&1 || true; fi
  if [[ "${KEEP:-0}" == 1 ]]; then log "work directory kept: $WORK"; else rm -rf "$WORK"; fi
}
trap cleanup EXIT

free_port() {
  python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}
wait_http() { # URL: until it answers 200 (30 s)
  for _ in $(seq 300); do
    curl -fsS -o /dev/null "$1" 2>/dev/null && return 0
    sleep 0.1
  done
  log "no answer from $1"; return 1
}

# ---- build -----------------------------------------------------------------------------------
log "building (release)"
(cd "$ROOT" && cargo build --release --quiet --bin microswim --example rehearse --example ws_load)
BIN="$ROOT/target/release/microswim"
CLIENT="$ROOT/target/release/examples/rehearse"
LOAD="$ROOT/target/release/examples/ws_load"

# ---- PostgreSQL ------------------------------------------------------------------------------
if [[ -z "$PG_BIN" ]]; then
  for d in /usr/lib/postgresql/*/bin; do [[ -x "$d/initdb" ]] && PG_BIN="$d"; done
fi
[[ -n "$PG_BIN" && -x "$PG_BIN/initdb" ]] || { log "no PostgreSQL server binaries (apt install postgresql, or MICROSWIM_PG_BIN)"; exit 2; }
command -v nginx >/dev/null || { log "no nginx (apt install nginx-light)"; exit 2; }
if [[ $(id -u) -eq 0 ]]; then
  # PostgreSQL refuses to run as root.
  id microswim-pg >/dev/null 2>&1 || useradd --system --no-create-home --shell /usr/sbin/nologin microswim-pg
  as_pg() { runuser -u microswim-pg -- "$@"; }
else
  as_pg() { "$@"; }
fi
mkdir -p "$WORK/pg"
[[ $(id -u) -eq 0 ]] && chown microswim-pg "$WORK/pg"
PG_PORT="$(free_port)"
as_pg "$PG_BIN/initdb" -D "$WORK/pg" -U postgres -A trust --no-sync >/dev/null
as_pg "$PG_BIN/pg_ctl" -D "$WORK/pg" -l "$WORK/pg/server.log" -w \
  -o "-p $PG_PORT -c listen_addresses=127.0.0.1 -k $WORK/pg" start >/dev/null
"$PG_BIN/psql" -qX -h 127.0.0.1 -p "$PG_PORT" -U postgres -c 'CREATE DATABASE microswim' >/dev/null
DB_URL="postgres://postgres@127.0.0.1:$PG_PORT/microswim"
log "PostgreSQL $("$PG_BIN/postgres" --version | awk '{print $3}') on 127.0.0.1:$PG_PORT"

# ---- replicas --------------------------------------------------------------------------------
ports=()
start_replica() { # NAME PORT
  MICROSWIM_DB_URL="$DB_URL" "$BIN" serve --listen "127.0.0.1:$2" --replica-id "$1" \
    --lease-secs "$LEASE" --log-format json 2>>"$WORK/$1.log" &
  replica_pids+=($!)
  disown # its kill -9 is the point, not news
  wait_http "http://127.0.0.1:$2/readyz"
}
pid_list=""
addr_list=""
for i in 1 2 3; do
  port="$(free_port)"
  ports+=("$port")
  start_replica "r$i" "$port"
  pid_list+="${pid_list:+,}r$i=${replica_pids[-1]}"
  addr_list+="${addr_list:+,}r$i=127.0.0.1:$port"
done
log "replicas r1 r2 r3 on ports ${ports[*]} (lease_secs $LEASE)"

# ---- nginx -----------------------------------------------------------------------------------
NGINX_PORT="$(free_port)"
mkdir -p "$WORK/nginx"
write_nginx() { # PORT...: deploy/nginx/microswim.conf with these upstreams
  local servers=""
  for p in "$@"; do servers+="    server 127.0.0.1:$p max_fails=1 fail_timeout=10s;\n"; done
  cp "$ROOT/deploy/nginx/nginx.conf" "$WORK/nginx/nginx.conf"
  sed -e '/^    server 127\.0\.0\.1:808[0-9] /d' \
      -e "s|^    keepalive 32;|$servers    keepalive 32;|" \
      -e "s|listen 127\.0\.0\.1:8080;|listen 127.0.0.1:$NGINX_PORT;|" \
      "$ROOT/deploy/nginx/microswim.conf" >"$WORK/nginx/microswim.conf"
}
write_nginx "${ports[@]}"
nginx -p "$WORK/nginx/" -c "$WORK/nginx/nginx.conf" -g 'daemon off;' &
nginx_started=1
wait_http "http://127.0.0.1:$NGINX_PORT/readyz"
log "nginx $(nginx -v 2>&1 | sed 's|.*/||') on 127.0.0.1:$NGINX_PORT"

# ---- the rehearsal ---------------------------------------------------------------------------
set +e
"$CLIENT" --proxy "http://127.0.0.1:$NGINX_PORT" --pids "$pid_list" --addrs "$addr_list" \
  --kill-at 300 | tee "$WORK/client.out"
rc=${PIPESTATUS[0]}
set -e
if [[ $rc -ne 0 ]]; then
  log "FAILED (client exit $rc); replica logs in $WORK (kept)"; KEEP=1; exit 1
fi

if [[ $THROUGHPUT == 1 ]]; then
  # The killed replica comes back on its port (same replica id).
  killed="$(sed -n 's/^kill -9 \(r[0-9]\) .*/\1/p' "$WORK/client.out")"
  k="${killed#r}"
  start_replica "$killed" "${ports[$((k - 1))]}"
  load() { "$LOAD" --url "http://127.0.0.1:$NGINX_PORT" --sessions 24 --flood --window 8 \
             --duration 15 --warmup 3 --idle-sessions 0 2>/dev/null | grep -E '^(throughput|round trip)' || true; }
  write_nginx "${ports[@]}"; nginx -p "$WORK/nginx/" -c "$WORK/nginx/nginx.conf" -s reload 2>/dev/null; sleep 1
  log "ws_load through nginx, 3 replicas"
  load | sed 's/^/3 replicas: /'
  write_nginx "${ports[0]}"; nginx -p "$WORK/nginx/" -c "$WORK/nginx/nginx.conf" -s reload 2>/dev/null; sleep 1
  log "ws_load through nginx, 1 replica"
  load | sed 's/^/1 replica:  /'
  tail -1 "$WORK/client.out"
fi
