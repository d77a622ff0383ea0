#!/usr/bin/env bash
# Model-checks rt-core's lock-free buffers (slot.rs, spsc.rs) with loom.
#
# Under `--cfg loom` those modules are built on loom's atomics and cells
# (rt-core/src/sync.rs), and rt-core/tests/loom_slot.rs explores their thread
# interleavings. The models are small: about a second at the default bound,
# plus the one-off build of rt-core and its dev-dependencies with the cfg.
#
# Env: LOOM_MAX_PREEMPTIONS (default 5), CARGO_TARGET_DIR (default
# target/loom, kept apart so the cfg does not invalidate the normal build);
# extra arguments go to the test binary (e.g. a test-name filter).
set -euo pipefail
cd "$(dirname "$0")/.."

export RUSTFLAGS="${RUSTFLAGS:-} --cfg loom"
export LOOM_MAX_PREEMPTIONS="${LOOM_MAX_PREEMPTIONS:-5}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target/loom}"

exec cargo test -p rt-core --test loom_slot -- "$@"
