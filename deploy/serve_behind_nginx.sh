#!/usr/bin/env bash
# ogm-serve behind its production front: nginx on NGINX_LISTEN, uvicorn on loopback only; one
# replica, or OGM_REPLICAS of them with each stream routed to one (hash on the stream id).
#
#   deploy/serve_behind_nginx.sh [ogm-serve arguments...]
#   OGM_REPLICAS=2 deploy/serve_behind_nginx.sh [ogm-serve arguments...]
#
# Environment (defaults in brackets): NGINX_LISTEN [127.0.0.1:8080], OGM_PORT [8000] (uvicorn,
# always bound to 127.0.0.1; replica i listens on OGM_PORT + i), OGM_REPLICAS [1],
# RUN_DIR [a new temporary directory: config, logs, pid], NGINX_HEADER_TIMEOUT [10s],
# NGINX_BODY_TIMEOUT [10s], NGINX_KEEPALIVE_TIMEOUT [15s], NGINX_LIMIT_CONN [64] (requests in
# progress per principal: its bearer token, or its address without one), NGINX_LIMIT_CONN_ADDR
# [128] (requests in progress per address in all), NGINX_FAIL_TIMEOUT [10s] (a replica that
# refused a connection is skipped this long before it is tried again). The timeouts are nginx
# durations ("500ms", "10s"). Needs Debian's nginx (apt-get install nginx).
#
# Stops everything on SIGTERM/SIGINT, or when nginx exits, or when every replica has exited. A
# replica that exits while others run is left down (its streams go to the next replica in the
# ring, and come back when something starts a replica on its port again): restarting it is the
# supervisor's job (systemd, Kubernetes), not this script's.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
NGINX="${NGINX:-$(command -v nginx || echo /usr/sbin/nginx)}"
[ -x "$NGINX" ] || { echo "serve_behind_nginx: nginx not found (apt-get install nginx)" >&2; exit 2; }

listen="${NGINX_LISTEN:-127.0.0.1:8080}"
port="${OGM_PORT:-8000}"
replicas="${OGM_REPLICAS:-1}"
[[ "$replicas" =~ ^[1-9][0-9]?$ ]] || { echo "serve_behind_nginx: OGM_REPLICAS must be 1-99" >&2; exit 2; }
run="${RUN_DIR:-$(mktemp -d -t ogm-nginx.XXXXXX)}"
mkdir -p "$run"

servers=""
for ((i = 0; i < replicas; i++)); do
    servers+="server 127.0.0.1:$((port + i)) max_fails=1 fail_timeout=${NGINX_FAIL_TIMEOUT:-10s}; "
done
fleet=$([ "$replicas" -gt 1 ] && echo 1 || echo 0)
sed -e "s|@LISTEN@|$listen|" -e "s|@SERVERS@|$servers|" -e "s|@FLEET@|$fleet|" \
    -e "s|@HEADER_TIMEOUT@|${NGINX_HEADER_TIMEOUT:-10s}|" \
    -e "s|@BODY_TIMEOUT@|${NGINX_BODY_TIMEOUT:-10s}|" \
    -e "s|@KEEPALIVE_TIMEOUT@|${NGINX_KEEPALIVE_TIMEOUT:-15s}|" \
    -e "s|@LIMIT_CONN@|${NGINX_LIMIT_CONN:-64}|" \
    -e "s|@LIMIT_CONN_ADDR@|${NGINX_LIMIT_CONN_ADDR:-128}|" \
    "$here/deploy/nginx/ogm.conf" > "$run/nginx.conf"
if grep -q "@[A-Z_]*@" "$run/nginx.conf"; then
    echo "serve_behind_nginx: unfilled placeholder in $run/nginx.conf" >&2; exit 2
fi
"$NGINX" -t -q -p "$run" -c "$run/nginx.conf" -e "$run/error.log"

OGM_SERVE="${OGM_SERVE:-ogm-serve}"
serve=()
for ((i = 0; i < replicas; i++)); do
    # shellcheck disable=SC2086
    $OGM_SERVE --host 127.0.0.1 --port "$((port + i))" "$@" &
    serve+=("$!")
done
"$NGINX" -p "$run" -c "$run/nginx.conf" -e "$run/error.log" -g "daemon off;" &
front=$!
stop() { kill "$front" "${serve[@]}" 2>/dev/null || true; wait "$front" "${serve[@]}" 2>/dev/null || true; }
trap 'stop; exit 0' TERM INT
echo "serve_behind_nginx: nginx on $listen -> $replicas ogm-serve on 127.0.0.1:$port.." \
     "$((port + replicas - 1)); files in $run" >&2
set +e
running=("${serve[@]}")
while true; do
    # Only the live ones: wait -n returns at once for a child it has already reaped.
    wait -n "$front" "${running[@]}"
    rc=$?
    kill -0 "$front" 2>/dev/null || break
    live=()
    for pid in "${running[@]}"; do kill -0 "$pid" 2>/dev/null && live+=("$pid"); done
    running=("${live[@]}")
    [ "${#running[@]}" -gt 0 ] || break
    echo "serve_behind_nginx: a replica exited ($rc); ${#running[@]} of $replicas still serve" >&2
done
stop
exit "$rc"
