#!/usr/bin/env bash
# The main job on a fresh machine: install, build, train cpm-lstm-ppo+ on multi-dynamic, then
# evaluate it on 1000 held-out episodes beside the cpm-greedy and cpm-lookahead yardsticks and
# the oracle bound.
# OUT=dir to choose the run folder (an existing complete run is re-evaluated, not retrained).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
scripts/setup-libtorch.sh
# auv, and auv-train beside it for the training (the one that links libtorch).
cargo build --release -p auv-cli -p auv-train-cli
AUV=target/release/auv
OUT="${OUT:-runs/main}"
STEPS="${STEPS:-4000000}"
# The short-path overrides of the shipped model (configs/short-paths.toml); CONFIG= for the plain
# preset (2 M steps of it give efficiency about 1.36).
CONFIG="${CONFIG-configs/short-paths.toml}"

if [[ ! -f "$OUT/final/meta.json" ]]; then
    if [[ -d "$OUT" ]]; then
        $AUV train --resume "$OUT"
    else
        $AUV train --algo cpm-lstm-ppo+ --scene multi-dynamic --seed 1 --steps "$STEPS" \
            ${CONFIG:+--config "$CONFIG"} --out "$OUT"
    fi
fi
echo "== cpm-lstm-ppo+ ($OUT)"
$AUV eval --checkpoint "$OUT" --scene multi-dynamic --episodes 1000 --seed 1000003 --json
echo "== cpm-greedy (yardstick)"
$AUV eval --policy cpm-greedy --scene multi-dynamic --episodes 1000 --seed 1000003 --json
echo "== cpm-lookahead (A* on the CPM's predictions: the stronger scripted yardstick)"
$AUV eval --policy cpm-lookahead --scene multi-dynamic --episodes 200 --seed 1000003 --json
echo "== oracle (ground-truth A*, a lower bound on path length)"
$AUV eval --policy oracle --scene multi-dynamic --episodes 200 --seed 1000003 --json
echo "== figures: training curves and the path of held-out episode 0, in $OUT/plots"
$AUV plot "$OUT" --out "$OUT/plots"
$AUV plot path --checkpoint "$OUT" --seed 1000003 --episode 0 --out "$OUT/plots" --name path
ls "$OUT/plots"
