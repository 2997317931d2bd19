#!/usr/bin/env bash
# The main job on a fresh machine: install, build, then evaluate the cpm-greedy yardstick on
# multi-dynamic over 1000 held-out episodes.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
scripts/setup-libtorch.sh
cargo build --release -p auv-cli
AUV=target/release/auv
$AUV eval --scene multi-dynamic --policy cpm-greedy --episodes 1000 --seed 1000000 --json
