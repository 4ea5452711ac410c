#!/usr/bin/env bash
# The README's test command: sets up what the tests need beyond cargo (a Python venv with
# pymavlink for the real-peer test), then runs the whole workspace's tests.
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
set +e
log=$(mktemp)
cargo test --workspace 2>&1 | tee "$log"
status=${PIPESTATUS[0]}
# One closing line for the whole suite (cargo prints one per test binary, the last for doc-tests).
awk '/^test result:/ { p += $4; f += $6 } END { printf "tests: %d passed, %d failed\n", p, f }' "$log"
rm -f "$log"
exit "$status"
