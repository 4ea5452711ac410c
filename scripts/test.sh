#!/usr/bin/env bash
# The README's test command: sets up what the tests need beyond cargo (a Python venv with
# pymavlink for the real-peer test), checks formatting and lints, then runs the whole
# workspace's tests. The tests build in the release profile, so after the quick start's
# `cargo build --release` they reuse every compiled dependency instead of building them again.
set -euo pipefail
cd "$(dirname "$0")/.."
PYMAVLINK_VERSION=2.4.49
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
if ! .venv/bin/python -c "import pymavlink" 2>/dev/null; then
    .venv/bin/pip install -q "pymavlink==${PYMAVLINK_VERSION}"
fi
export SKYDROP_PYTHON="$PWD/.venv/bin/python"
cargo fmt --all --check
cargo clippy --release --workspace --all-targets -- -D warnings
set +e
log=$(mktemp)
cargo test --release --workspace 2>&1 | tee "$log"
status=${PIPESTATUS[0]}
# One closing line for the whole suite (cargo prints one per test binary, the last for doc-tests).
awk '/^test result:/ { p += $4; f += $6 } END { printf "tests: %d passed, %d failed\n", p, f }' "$log"
rm -f "$log"
exit "$status"
