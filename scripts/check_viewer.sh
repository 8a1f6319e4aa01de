#!/usr/bin/env bash
# Open a sweep recording in rerun's own web viewer, as a user would, and fail on viewer errors.
#
#   bash scripts/check_viewer.sh [RECORDING.rrd] [OUT_DIR]
#
# Serves the recording with the project's rerun (web viewer and gRPC on 127.0.0.1 only), loads
# it in headless Debian Chromium (software WebGL) driven by npm's playwright-core, waits until
# the page stops changing, saves screenshots and the browser console under OUT_DIR (default:
# beside the recording), and exits non-zero on any viewer warning or error: in the console, or
# a view's red error badge in the screenshots (scripts/viewer_error_badges.py). Not part of the
# test suite: a software-rendered load takes a minute or more. Make a small recording first:
#
#   waldo-bench sweep --methods waldo,sam6d --deciles 2,5,8 --per-decile 1 --pick --rerun --out runs/viewer_check
#
# Installs what is missing: chromium, nodejs and npm (apt-get, as root) and playwright-core
# (into scripts/.viewer, git-ignored). Environment: CHECK_VIEWER_TIMEOUT_S (600),
# CHECK_VIEWER_WEB_PORT (9091), CHECK_VIEWER_GRPC_PORT (9877).
set -euo pipefail
cd "$(dirname "$0")/.."

RRD=${1:-runs/viewer_check/sweep.rrd}
OUT=${2:-$(dirname "$RRD")/viewer_screenshots}
TIMEOUT_S=${CHECK_VIEWER_TIMEOUT_S:-600}
WEB_PORT=${CHECK_VIEWER_WEB_PORT:-9091}
GRPC_PORT=${CHECK_VIEWER_GRPC_PORT:-9877}
PYTHON=${PYTHON:-.venv/bin/python}

[ -f "$RRD" ] || { echo "check_viewer: no recording at $RRD (make one with waldo-bench sweep ... --rerun)" >&2; exit 2; }
# the rerun binary itself, not the .venv/bin/rerun wrapper: killing the wrapper would leave the server running
RERUN=$("$PYTHON" -c 'import os, rerun_cli; print(os.path.join(os.path.dirname(rerun_cli.__file__), "rerun"))') \
    || { echo "check_viewer: no rerun-sdk in $PYTHON (bash scripts/setup.sh installs the venv)" >&2; exit 2; }
for port in "$WEB_PORT" "$GRPC_PORT"; do
    if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then
        echo "check_viewer: port $port is in use (another viewer?); set CHECK_VIEWER_WEB_PORT / CHECK_VIEWER_GRPC_PORT" >&2
        exit 2
    fi
done

apt_install() {
    if [ "$(id -u)" != 0 ]; then
        echo "check_viewer: needs the Debian packages $* (run as root, or install them)" >&2
        exit 2
    fi
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
}
command -v chromium >/dev/null || apt_install chromium
command -v node >/dev/null && command -v npm >/dev/null || apt_install nodejs npm
if [ ! -d scripts/.viewer/node_modules/playwright-core ]; then
    mkdir -p scripts/.viewer
    npm install --prefix scripts/.viewer playwright-core --no-audit --no-fund >/dev/null
fi

mkdir -p "$OUT"
"$RERUN" --serve-web --bind 127.0.0.1 --web-viewer-port "$WEB_PORT" --port "$GRPC_PORT" "$RRD" >"$OUT/rerun_server.log" 2>&1 &
SERVER_PID=$!
trap 'kill "$SERVER_PID" 2>/dev/null || true; wait "$SERVER_PID" 2>/dev/null || true' EXIT

for _ in $(seq 1 60); do  # wait for the web viewer's HTTP port
    if (exec 3<>"/dev/tcp/127.0.0.1/$WEB_PORT") 2>/dev/null; then break; fi
    kill -0 "$SERVER_PID" 2>/dev/null || { echo "check_viewer: rerun server exited:" >&2; cat "$OUT/rerun_server.log" >&2; exit 2; }
    sleep 1
done

URL="http://127.0.0.1:${WEB_PORT}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A${GRPC_PORT}%2Fproxy&renderer=webgl"
echo "check_viewer: $RRD ($(du -h "$RRD" | cut -f1)) -> $URL"
rc=0
NODE_PATH="$PWD/scripts/.viewer/node_modules" node scripts/check_viewer.cjs "$URL" "$OUT" "$TIMEOUT_S" || rc=$?
# view errors (the red "!" badge) are drawn on the canvas and never reach the console
shots=("$OUT"/viewer_*.png)
if [ -e "${shots[0]}" ]; then
    "$PYTHON" scripts/viewer_error_badges.py "${shots[@]}" || rc=1
else
    rc=1
fi
if [ "$rc" = 0 ]; then echo "check_viewer: ok ($OUT)"; else echo "check_viewer: FAILED ($OUT)" >&2; fi
exit "$rc"
