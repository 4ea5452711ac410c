#!/usr/bin/env bash
# The README's test command: sets up what the tests need beyond cargo (a Python venv with
# pymavlink for the real-peer test, Gymnasium, pytest and Ray for the Python package), checks
# formatting and lints, builds the Python package into the venv, then runs the whole
# workspace's tests and the package's pytest suite. Everything builds in the release
# profile, so after the quick start's `cargo build --release` the tests and the package
# reuse every compiled dependency instead of building them again.
set -euo pipefail
cd "$(dirname "$0")/.."
PYMAVLINK_VERSION=2.4.49
GYMNASIUM_VERSION=1.4.0
PYTEST_VERSION=8.3.5
RAY_VERSION=2.61.0
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
if ! .venv/bin/python -c "import pymavlink, gymnasium, pytest, ray" 2>/dev/null; then
    .venv/bin/pip install -q "pymavlink==${PYMAVLINK_VERSION}" "gymnasium==${GYMNASIUM_VERSION}" \
        "pytest==${PYTEST_VERSION}" "ray==${RAY_VERSION}"
fi
export SKYDROP_PYTHON="$PWD/.venv/bin/python"
export SKYDROP_BIN_DIR="$PWD/target/release"
cargo fmt --all --check
cargo clippy --release --workspace --all-targets -- -D warnings
# The Python package (PyO3 + maturin, abi3): built from python/ as a user's `pip install
# ./python` builds it, into the workspace's target/.
.venv/bin/pip install -q ./python
set +e
log=$(mktemp)
cargo test --release --workspace 2>&1 | tee "$log"
status=${PIPESTATUS[0]}
# From the repository root: python/skydrop (the sources, without the native module) must not
# shadow the installed package.
"$SKYDROP_PYTHON" -m pytest -q -p no:cacheprovider python/tests 2>&1 | tee -a "$log"
py_status=${PIPESTATUS[0]}
# One closing line for the whole suite (cargo prints one per test binary, the last for
# doc-tests; pytest one line "N passed[, M failed]").
awk '/^test result:/ { p += $4; f += $6 }
     / passed/ && !/^test result:/ { for (i = 1; i < NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^(failed|errors?)/) f += $i } }
     END { printf "tests: %d passed, %d failed\n", p, f }' "$log"
rm -f "$log"
[ "$status" -eq 0 ] && [ "$py_status" -eq 0 ]
