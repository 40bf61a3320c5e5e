#!/usr/bin/env bash
# The test suite: the Python MCAP clients it validates recordings with (tools/setup-python.sh,
# a no-op once installed), then every crate's tests in release (numerics are ~30× slower
# unoptimised). Extra arguments go to cargo test.
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup-python.sh
# --no-fail-fast: one failing test binary must not hide the results of the others.
cargo test --workspace --release --no-fail-fast "$@"
