#!/usr/bin/env bash
# Offline FCI simulator (franka-sim 1.1.7, PyPI) for HIL tests against 127.0.0.1.
#
#   scripts/fci/franka-sim.sh setup            create/update .venv-fci (idempotent, quiet)
#   scripts/fci/franka-sim.sh start [ARGS...]  setup, start headless server, wait for :1337
#   scripts/fci/franka-sim.sh stop             stop the server started by `start`
#   scripts/fci/franka-sim.sh status           exit 0 when running
#
# Environment: FCI_VENV (default <repo>/.venv-fci), FCI_RUN_DIR (pid + log,
# default /tmp/franka-sim), FR3_MJCF (default hil-tests/assets/fr3/fr3.xml),
# FCI_SIM_PORT (default 1337), FCI_START_TIMEOUT_S (default 60), FCI_SIM_FIFO
# (the simulator's SCHED_FIFO priority, default 40; 0: none). Extra ARGS go
# to franka_sim.run_server (e.g. --no-gripper).
#
# The server runs with --enforce-motion-limits --enforce-comm-constraints and no
# viewer. franka-sim's single-arm server has no --host flag (it binds 0.0.0.0);
# the launcher below only changes FrankaSimServer's default host to 127.0.0.1
# (arm TCP 1337 and gripper 1338), then runs franka_sim.run_server's main().
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
VENV="${FCI_VENV:-$REPO/.venv-fci}"
RUN_DIR="${FCI_RUN_DIR:-/tmp/franka-sim}"
PID_FILE="$RUN_DIR/franka-sim.pid"
LOG_FILE="$RUN_DIR/franka-sim.log"
PORT="${FCI_SIM_PORT:-1337}"
FRANKA_SIM_VERSION=1.1.7
# Pins: what franka-sim 1.1.7 requires (numpy==1.26.4, mujoco>=3.2,<3.3,
# trimesh>=4, robot_descriptions>=1.12), resolved once and frozen here.
PIP_PINS=(
  "franka-sim==$FRANKA_SIM_VERSION" "numpy==1.26.4" "mujoco==3.2.7"
  "trimesh==5.2.5" "robot_descriptions==3.3.0"
)
export FR3_MJCF="${FR3_MJCF:-$REPO/hil-tests/assets/fr3/fr3.xml}"

log() { echo "franka-sim: $*" >&2; }

setup() {
  local stamp="$VENV/.franka-sim-stamp" want
  want="$(printf '%s\n' "${PIP_PINS[@]}")"
  if [[ -x "$VENV/bin/python" && -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
    return 0
  fi
  local py="${PYTHON:-python3}"
  [[ -x "$VENV/bin/python" ]] || "$py" -m venv "$VENV"
  # Self-ignoring venv (what Python >= 3.13's venv does), whatever .gitignore says.
  [[ -f "$VENV/.gitignore" ]] || printf '*\n' >"$VENV/.gitignore"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check "${PIP_PINS[@]}"
  printf '%s' "$want" >"$stamp"
  log "venv ready at $VENV"
}

# True when something LISTENs on 127.0.0.1:$1 (or any address). Uses ss, not a
# probe connect: franka-sim logs a traceback for every connection that closes
# without a handshake. Falls back to a connect where ss is missing.
port_open() {
  if command -v ss >/dev/null 2>&1; then
    [[ -n "$(ss -Hltn "sport = :$1" 2>/dev/null)" ]]
  else
    (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null
  fi
}

running_pid() {
  [[ -f "$PID_FILE" ]] || return 1
  local pid; pid="$(cat "$PID_FILE")"
  [[ -n "$pid" ]] && kill -0 "$pid" 2>/dev/null && echo "$pid"
}

start() {
  setup
  if pid="$(running_pid)"; then
    log "already running (pid $pid)"; echo "$pid"; return 0
  fi
  if port_open "$PORT"; then
    log "127.0.0.1:$PORT is already taken by another process"; return 1
  fi
  [[ -f "$FR3_MJCF" ]] || { log "FR3_MJCF=$FR3_MJCF missing (scripts/fci/gen_fr3_mjcf.py writes it)"; return 1; }
  mkdir -p "$RUN_DIR"
  # The robot's controller runs on its own computer; here the simulator
  # shares the controller's cores, and starved of CPU its physics steps
  # bunch up between states: the measured joint velocity then chatters
  # (joint 3 measured -0.02 to -2.2 rad/s from one state to the next while
  # commanded a steady -1.04 rad/s, scenario C, --horizon 8) and raises
  # joint_velocity_violation. So it runs SCHED_FIFO (FCI_SIM_FIFO, default
  # 40: below the control thread's 80) where the system allows it; 0 turns
  # that off. Measured (`teleop demo --robot-link fci --scenario all
  # --horizon 8`): without it scenario C raised that reflex in each of 2
  # runs and command_success_rate_min was 0.88-0.94; with it, 2 runs, no
  # reflex, 0.99-1.0.
  local prio="${FCI_SIM_FIFO:-40}" rt=()
  if [[ "$prio" != 0 ]] && command -v chrt >/dev/null && chrt -f "$prio" true 2>/dev/null; then
    rt=(chrt -f "$prio")
  elif [[ "$prio" != 0 ]]; then
    log "SCHED_FIFO $prio refused: the simulator runs at normal priority"
  fi
  # setsid: own process group, so `stop` can signal exactly this server.
  PYTHONUNBUFFERED=1 setsid "${rt[@]}" "$VENV/bin/python" -c '
import sys
from franka_sim.franka_sim_server import FrankaSimServer
d = list(FrankaSimServer.__init__.__defaults__); d[0] = "127.0.0.1"
FrankaSimServer.__init__.__defaults__ = tuple(d)
from franka_sim import run_server
sys.argv = ["franka_sim.run_server"] + sys.argv[1:]
run_server.main()
' --enforce-motion-limits --enforce-comm-constraints --port "$PORT" "$@" </dev/null >"$LOG_FILE" 2>&1 &
  local pid=$! deadline=$((SECONDS + ${FCI_START_TIMEOUT_S:-60}))
  echo "$pid" >"$PID_FILE"
  # The listener binds before physics init; ready = physics loop running too.
  until grep -qE "Starting MuJoCo simulation loop|Starting Genesis simulator" "$LOG_FILE" 2>/dev/null \
      && port_open "$PORT"; do
    if ! kill -0 "$pid" 2>/dev/null; then
      log "server exited during startup; log $LOG_FILE:"; tail -20 "$LOG_FILE" >&2
      rm -f "$PID_FILE"; return 1
    fi
    if ((SECONDS > deadline)); then
      log "no listener on 127.0.0.1:$PORT after ${FCI_START_TIMEOUT_S:-60}s"; stop; return 1
    fi
    sleep 0.2
  done
  log "listening on 127.0.0.1:$PORT (log $LOG_FILE)"
  echo "$pid"
}

stop() {
  local pid
  if ! pid="$(running_pid)"; then rm -f "$PID_FILE"; return 0; fi
  kill -INT "$pid" 2>/dev/null || true   # run_server shuts down cleanly on SIGINT
  for _ in $(seq 1 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
  if kill -0 "$pid" 2>/dev/null; then kill -TERM "$pid" 2>/dev/null || true; sleep 1; fi
  if kill -0 "$pid" 2>/dev/null; then kill -KILL "$pid" 2>/dev/null || true; fi
  rm -f "$PID_FILE"
  log "stopped (pid $pid)"
}

case "${1:-}" in
  setup) setup ;;
  start) shift; start "$@" ;;
  stop) stop ;;
  status) if pid="$(running_pid)"; then echo "$pid"; else exit 1; fi ;;
  *) echo "usage: $0 {setup|start [ARGS...]|stop|status}" >&2; exit 2 ;;
esac
