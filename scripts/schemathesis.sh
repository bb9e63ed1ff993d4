#!/usr/bin/env bash
# Fuzzes the REST API against its own OpenAPI document with schemathesis (PyPI):
#   scripts/schemathesis.sh [max examples per operation]      (default 50)
# Builds the server (release), starts it on free ports with a temporary database, takes the admin
# token it prints on its first start, runs schemathesis with that token, then stops the server.
# The checks (scripts/schemathesis.toml): no 5xx, responses as the document describes them
# (status, content type, headers, schema), bad input rejected, and no response leaking internals
# (scripts/schemathesis_hooks.py).
# The server's log is kept in the report directory and searched for panics too.
set -euo pipefail
cd "$(dirname "$0")/.."

examples="${1:-50}"
venv=.venv
report=target/schemathesis
mkdir -p "$report"

if [ ! -x "$venv/bin/schemathesis" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet schemathesis
fi
"$venv/bin/schemathesis" --version

cargo build --release --locked -p nursebot-server --bin nursebot

data="$(mktemp -d)"
server_pid=
cleanup() {
    if [ -n "$server_pid" ]; then
        kill "$server_pid" 2>/dev/null || true
        wait "$server_pid" 2>/dev/null || true
    fi
    rm -rf "$data"
}
trap cleanup EXIT

# Port 0: the server picks free ports and prints them.
RUST_LOG=info target/release/nursebot serve --db "$data/nursebot.db" \
    --http 127.0.0.1:0 --grpc 127.0.0.1:0 >"$data/stdout" 2>"$report/server.log" &
server_pid=$!
for _ in $(seq 1 100); do
    grep -q '^nursebot listening:' "$data/stdout" 2>/dev/null && break
    sleep 0.1
done
http="$(sed -n 's/^nursebot listening: http=\([^ ]*\) .*/\1/p' "$data/stdout")"
token="$(sed -n 's/^admin token: //p' "$data/stdout")"
if [ -z "$http" ] || [ -z "$token" ]; then
    echo "the server did not start:" >&2
    cat "$data/stdout" "$report/server.log" >&2
    exit 1
fi
echo "server at http://$http"

status=0
SCHEMATHESIS_HOOKS=schemathesis_hooks PYTHONPATH=scripts "$venv/bin/schemathesis" \
    --config-file scripts/schemathesis.toml run \
    "http://$http/api/v1/openapi.json" \
    --header "Authorization: Bearer $token" \
    --max-examples "$examples" --workers 1 --seed 1 \
    --request-timeout 60 \
    --report junit,ndjson --report-dir "$report" \
    --output-truncate false || status=$?

# A panic caught by the server is answered with an opaque 500 (which the run reports); its log
# says where.
if grep -E -n 'panicked|panic' "$report/server.log"; then
    echo "the server logged a panic (see $report/server.log)" >&2
    status=1
fi
exit "$status"
