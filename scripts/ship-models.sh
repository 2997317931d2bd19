#!/usr/bin/env bash
# Copies the final checkpoints of an experiment's training runs into models/ with what was
# published from them, so `auv eval --checkpoint models/NAME ...` re-evaluates any row of the
# experiment's table without training, and agents/tests/models.rs re-checks the first episodes.
#
#   scripts/ship-models.sh runs/experiments/exp2-multi-dynamic [RUN...]
#
# For each RUN (default: every trained run) and seed: models/ALGO_SCENE_seedS/ gets the weights
# and meta.json (not the optimiser state), published.json (the experiment's evaluation of that
# checkpoint, with its command) and published-episodes.jsonl (its first 50 episodes).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
AUV="${AUV:-target/release/auv}"
EXP="${1:?usage: scripts/ship-models.sh EXPERIMENT_DIR [RUN...]}"
shift
[[ -d "$EXP/train" && -d "$EXP/eval" ]] || { echo "error: $EXP has no train/ and eval/" >&2; exit 1; }
[[ -x "$AUV" ]] || { echo "error: $AUV not built (cargo build --release -p auv-cli)" >&2; exit 1; }
FIRST=50

runs=("$@")
if [[ ${#runs[@]} -eq 0 ]]; then
    mapfile -t runs < <(ls "$EXP/train" | sed 's/-seed[0-9]*$//' | sort -u)
fi

for run in "${runs[@]}"; do
    for train in "$EXP/train/$run"-seed*; do
        [[ -f "$train/final/meta.json" ]] || { echo "skip $train: no final checkpoint" >&2; continue; }
        seed="${train##*-seed}"
        eval_json=$(ls -d "$EXP"/eval/*-"$run"-seed"$seed"/eval.json 2>/dev/null | head -1 || true)
        [[ -n "$eval_json" ]] || { echo "skip $train: not evaluated yet" >&2; continue; }
        read -r algo scene < <(python3 -c 'import json,sys; m=json.load(open(sys.argv[1])); print(m.get("algo") or m["config"]["algo"], m["scene"])' "$train/final/meta.json")
        name="${algo//+/-plus}_${scene}_seed${seed}"
        dst="models/$name"
        rm -rf "$dst"
        mkdir -p "$dst"
        for f in "$train/final"/*; do
            case "$(basename "$f")" in optimizer*) ;; *) cp "$f" "$dst/" ;; esac
        done
        cp "$train/config.json" "$dst/train-config.json"
        eval_seed=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["seed"])' "$eval_json")
        python3 - "$eval_json" "$dst" "$scene" "$eval_seed" <<'EOF'
import json, sys
ev, dst, scene, seed = json.load(open(sys.argv[1])), sys.argv[2], sys.argv[3], int(sys.argv[4])
json.dump({
    "scene": scene,
    "seed": seed,
    "policy": "stochastic" if ev.get("stochastic") else "argmax",
    "sonar": ev.get("sonar", "ideal"),
    "command": f"auv eval --checkpoint {dst} --scene {scene} --episodes {ev['summary']['episodes']} --seed {seed} --json",
    "summary": ev["summary"],
    "from": sys.argv[1],
    "published_episodes": "the first episodes of this evaluation, re-checked by agents/tests/models.rs",
}, open(f"{dst}/published.json", "w"), indent=2)
EOF
        n=$(python3 -c 'import json,sys; print(min(int(sys.argv[2]), json.load(open(sys.argv[1]))["summary"]["episodes"]))' "$eval_json" "$FIRST")
        "$AUV" eval --checkpoint "$dst" --scene "$scene" --episodes "$n" --seed "$eval_seed" \
            --episodes-out "$dst/published-episodes.jsonl" --json > /dev/null
        echo "$dst: $(du -sh "$dst" | cut -f1)"
    done
done
