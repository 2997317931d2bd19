#!/usr/bin/env bash
# Runs every test of the workspace, in release (the profile the project builds and ships).
# Installs what the tests need first: the CPU libtorch and the Python peers' packages.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

scripts/setup-libtorch.sh
scripts/setup-python.sh

if cargo nextest --version >/dev/null 2>&1; then
    cargo nextest run --workspace --release --no-fail-fast "$@"
else
    cargo test --workspace --release --no-fail-fast "$@"
fi
# nextest does not run doc tests.
cargo test --workspace --release --doc
