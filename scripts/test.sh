#!/usr/bin/env bash
# Runs every test of the workspace, in release (the profile the project builds and ships).
# Installs what the tests need first: the CPU libtorch and the Python peers' packages.
# The unit/integration tests and the doc tests both run, whatever the first gives; the script
# fails at the end if either failed.
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

scripts/setup-libtorch.sh || exit 1
scripts/setup-python.sh || exit 1

status=0
if cargo nextest --version >/dev/null 2>&1; then
    cargo nextest run --workspace --release --no-fail-fast "$@" || status=1
else
    cargo test --workspace --release --no-fail-fast "$@" || status=1
fi
# nextest does not run doc tests.
cargo test --workspace --release --doc || status=1
if [ "$status" -ne 0 ]; then
    echo "scripts/test.sh: some tests failed (see above)" >&2
fi
exit "$status"
