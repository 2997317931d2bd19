#!/usr/bin/env bash
# Runs every test of the workspace, in release (the profile the project builds and ships).
# Installs what the tests need first: the CPU libtorch (for auv-agents and auv-train) and the
# Python peers' packages.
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
# The everyday binaries need no libtorch: none among their libraries, and auv's commands run
# with it out of reach (cli/tests/without_libtorch.rs checks more of them).
bin="${CARGO_TARGET_DIR:-target}/release"
for b in auv auv-agent; do
    if ! libs=$(ldd "$bin/$b") || grep -E 'libtorch|libc10' <<<"$libs"; then
        echo "scripts/test.sh: $bin/$b is missing or links libtorch" >&2
        status=1
    fi
done
no_torch() { env -u LD_LIBRARY_PATH -u LIBTORCH -u LIBTORCH_LIB "$bin/auv" "$@" >/dev/null; }
if ! { no_torch --version && no_torch scene list && no_torch eval --checkpoint \
    models/cpm-lstm-ppo-plus_multi-dynamic --episodes 3 --seed 1000003 --json; }; then
    echo "scripts/test.sh: auv failed without libtorch" >&2
    status=1
fi
if [ "$status" -ne 0 ]; then
    echo "scripts/test.sh: some tests failed (see above)" >&2
fi
exit "$status"
