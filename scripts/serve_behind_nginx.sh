#!/usr/bin/env bash
# ogm-serve behind its production front: nginx on NGINX_LISTEN, uvicorn on loopback only.
#
#   scripts/serve_behind_nginx.sh [ogm-serve arguments...]
#
# Environment (defaults in brackets): NGINX_LISTEN [127.0.0.1:8080], OGM_PORT [8000] (uvicorn,
# always bound to 127.0.0.1), RUN_DIR [a new temporary directory: config, logs, pid],
# NGINX_HEADER_TIMEOUT [10s], NGINX_BODY_TIMEOUT [10s], NGINX_KEEPALIVE_TIMEOUT [15s],
# NGINX_LIMIT_CONN [64] (requests in progress per client address). The timeouts are nginx
# durations ("500ms", "10s"). Needs Debian's nginx (apt-get install nginx). Stops both on
# SIGTERM/SIGINT, or when either exits.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
NGINX="${NGINX:-$(command -v nginx || echo /usr/sbin/nginx)}"
[ -x "$NGINX" ] || { echo "serve_behind_nginx: nginx not found (apt-get install nginx)" >&2; exit 2; }

listen="${NGINX_LISTEN:-127.0.0.1:8080}"
port="${OGM_PORT:-8000}"
run="${RUN_DIR:-$(mktemp -d -t ogm-nginx.XXXXXX)}"
mkdir -p "$run"

sed -e "s|@LISTEN@|$listen|" -e "s|@UPSTREAM@|127.0.0.1:$port|" \
    -e "s|@HEADER_TIMEOUT@|${NGINX_HEADER_TIMEOUT:-10s}|" \
    -e "s|@BODY_TIMEOUT@|${NGINX_BODY_TIMEOUT:-10s}|" \
    -e "s|@KEEPALIVE_TIMEOUT@|${NGINX_KEEPALIVE_TIMEOUT:-15s}|" \
    -e "s|@LIMIT_CONN@|${NGINX_LIMIT_CONN:-64}|" \
    "$here/deploy/nginx/ogm.conf" > "$run/nginx.conf"
if grep -q "@[A-Z_]*@" "$run/nginx.conf"; then
    echo "serve_behind_nginx: unfilled placeholder in $run/nginx.conf" >&2; exit 2
fi
"$NGINX" -t -q -p "$run" -c "$run/nginx.conf" -e "$run/error.log"

OGM_SERVE="${OGM_SERVE:-ogm-serve}"
# shellcheck disable=SC2086
$OGM_SERVE --host 127.0.0.1 --port "$port" "$@" &
serve=$!
"$NGINX" -p "$run" -c "$run/nginx.conf" -e "$run/error.log" -g "daemon off;" &
front=$!
stop() { kill "$front" "$serve" 2>/dev/null || true; wait "$front" "$serve" 2>/dev/null || true; }
trap 'stop; exit 0' TERM INT
echo "serve_behind_nginx: nginx on $listen -> ogm-serve on 127.0.0.1:$port; files in $run" >&2
# Either one ending ends both.
set +e
wait -n "$front" "$serve"
rc=$?
stop
exit "$rc"
