#!/usr/bin/env bash
# The README's test command: does all set-up on a fresh machine, then runs
# every test of the workspace and the loom model check of the lock-free slots.
set -euo pipefail
cd "$(dirname "$0")/.."

# A third-party Panda URDF with meshes (example-robot-data, from PyPI) for the
# URDF-compatibility test.
if ! python3 -c "import sysconfig,os,sys; sys.exit(0 if os.path.exists(os.path.join(sysconfig.get_paths()['purelib'],'cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf')) else 1)"; then
  python3 -m pip install --quiet --disable-pip-version-check --no-deps example-robot-data==6.0.0
fi

# The independent MCAP reader used by the recording tests, with the
# decompressors of its zstd and lz4 chunks (recordings are zstd by default).
if ! python3 -c "import mcap.reader" 2>/dev/null; then
  python3 -m pip install --quiet --disable-pip-version-check mcap==1.6.0
fi
if ! python3 -c "import zstandard, lz4.frame" 2>/dev/null; then
  python3 -m pip install --quiet --disable-pip-version-check zstandard==0.26.0 lz4==4.4.5
fi

# pyzmq: the second, independent ZMQ client of the operator-link test.
if ! python3 -c "import zmq" 2>/dev/null; then
  python3 -m pip install --quiet --disable-pip-version-check pyzmq==27.1.0
fi

# eclipse-zenoh: the independent Zenoh peer of the Zenoh link's test
# (scripts/zenoh_peer.py, io-adapters/teleop/tests/zenoh_perception.rs), the
# same version as the Rust crate.
if ! python3 -c "import zenoh" 2>/dev/null; then
  python3 -m pip install --quiet --disable-pip-version-check eclipse-zenoh==1.10.2
fi

# websockets: the independent Foxglove WebSocket protocol client of the live
# view's test (scripts/foxglove_client.py, io-adapters/teleop/tests/foxglove_live.rs).
if ! python3 -c "import websockets" 2>/dev/null; then
  python3 -m pip install --quiet --disable-pip-version-check websockets==15.0.1
fi

# Mesa's lavapipe (a Vulkan driver that runs on the CPU) for the wgpu tests
# of the batched GPU IK (io-adapters/teleop/tests/gpu_ik.rs, cli_gpu_ik.rs); they fail
# without an adapter unless TELEOP_GPU_TESTS=skip.
if command -v dpkg >/dev/null && ! dpkg -s mesa-vulkan-drivers >/dev/null 2>&1; then
  sudo=""
  if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq mesa-vulkan-drivers
elif ! command -v dpkg >/dev/null; then
  echo "scripts/test.sh: not a Debian system; install Mesa's Vulkan drivers (lavapipe) yourself" >&2
fi

# franka-sim 1.1.7 (PyPI), the third-party FCI simulator of the FCI link's
# test (io-adapters/teleop/tests/fci_sim.rs), in its own venv (.venv-fci).
scripts/fci/franka-sim.sh setup

cargo test --workspace --all-targets
cargo test --workspace --doc
scripts/loom.sh

# The WebXR operator page in headless Chromium with an emulated headset
# (installs chromium and web/'s npm packages when missing).
scripts/webxr-test.sh
