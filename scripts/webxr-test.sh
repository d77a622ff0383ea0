#!/usr/bin/env bash
# The WebXR operator page's end-to-end test (docs/webxr.md): does all set-up
# on a fresh Debian machine (Chromium from apt, web/'s npm packages, the
# teleop binary), starts `teleop serve --config web/tests/serve-webxr.toml`,
# runs web/tests/webxr.test.mjs against it (headless Chromium, an iwer
# emulated headset, playwright-core), always stops the service, and exits with
# the test's status. The screenshot lands in out/webxr.png, the service's log
# in out/webxr-serve.log.
#
# WEBXR_EXTERNAL_SERVER=1: build and start nothing; test the service that
# already answers on http://127.0.0.1:18787/ (while developing the page).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)

URL=http://127.0.0.1:18787/
CONFIG=web/tests/serve-webxr.toml
say() { echo "webxr-test: $*"; }

# --- Chromium (Debian's package; Playwright's own browser download does not work here)
if [ ! -x /usr/bin/chromium ]; then
  SUDO=""
  if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
  say "installing chromium"
  export DEBIAN_FRONTEND=noninteractive
  if ! $SUDO apt-get install -y --no-install-recommends chromium; then
    $SUDO apt-get update
    $SUDO apt-get install -y --no-install-recommends chromium
  fi
fi

# --- npm packages (exact versions from web/package-lock.json)
LOCK_SUM=$(sha256sum web/package-lock.json | cut -d' ' -f1)
STAMP=web/node_modules/.webxr-test-lock.sha256
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$LOCK_SUM" ]; then
  say "npm ci in web/"
  (cd web && npm ci --no-audit --no-fund)
  echo "$LOCK_SUM" > "$STAMP"
fi

probe() {
  node -e "fetch(process.argv[1]).then(r => process.exit(r.ok ? 0 : 1), () => process.exit(1))" "$URL"
}

if [ "${WEBXR_EXTERNAL_SERVER:-0}" = 1 ]; then
  probe || { say "WEBXR_EXTERNAL_SERVER=1 but nothing answers on $URL"; exit 1; }
  exec node web/tests/webxr.test.mjs
fi

# --- the teleop binary (debug; the caller's CARGO_TARGET_DIR if set)
cargo build -p teleop --bin teleop
TARGET_DIR=${CARGO_TARGET_DIR:-target}
case "$TARGET_DIR" in /*) ;; *) TARGET_DIR="$ROOT/$TARGET_DIR" ;; esac
BIN="$TARGET_DIR/debug/teleop"
[ -x "$BIN" ] || { say "no binary at $BIN"; exit 1; }

if probe; then
  say "something already answers on $URL; stop it first (another teleop serve?)"
  exit 1
fi

# --- the service
mkdir -p out
LOG=out/webxr-serve.log
"$BIN" serve --config "$CONFIG" > "$LOG" 2>&1 &
SERVER_PID=$!
stop_server() {
  if kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -TERM "$SERVER_PID" 2>/dev/null || true
    # a clean stop brings the arm to rest (at most 5 s)
    for _ in $(seq 1 100); do
      kill -0 "$SERVER_PID" 2>/dev/null || break
      sleep 0.1
    done
    kill -KILL "$SERVER_PID" 2>/dev/null || true
  fi
  wait "$SERVER_PID" 2>/dev/null || true
}
trap stop_server EXIT
trap 'exit 130' INT TERM

say "waiting for $URL (pid $SERVER_PID)"
deadline=$((SECONDS + 60))
until probe; do
  if ! kill -0 "$SERVER_PID" 2>/dev/null; then
    say "teleop serve exited before answering; its log ($LOG):"
    cat "$LOG"
    exit 1
  fi
  if [ "$SECONDS" -ge "$deadline" ]; then
    say "teleop serve did not answer on $URL within 60 s; its log ($LOG):"
    tail -n 50 "$LOG"
    exit 1
  fi
  sleep 0.25
done

# --- the test
status=0
node web/tests/webxr.test.mjs || status=$?
if [ "$status" != 0 ]; then
  say "FAILED (status $status); the service's log ($LOG), last lines:"
  tail -n 40 "$LOG"
else
  say "passed; screenshot out/webxr.png"
fi
exit "$status"
