"""Learning curves of auv's PPO and sb3-contrib's RecurrentPPO side by side.

Each run is a folder with `episodes.jsonl` (auv train's, or train_sb3.py's in the same format).
Runs are grouped by a label; a group's curve is the training success rate over windows of
environment steps, its mean over seeds with the range (min to max) shaded.

    python tools/reference/compare.py --window 10000 --steps 100000 \
        --group "auv detached=runs/ref/auv-detached-r3-100-s*" \
        --group "sb3 shared_lstm=runs/ref/sb3-shared-lstm-r3-100-s*" \
        --out docs/figures/reference/corridor-r3-100 --title "corridor, lstm-ppo, R3 = ±100"

Writes OUT.png, OUT.svg and OUT.md (the table: success in the last window per seed, and the
first window whose mean reaches half of the group's final mean).
"""

from __future__ import annotations

import argparse
import glob
import json
import os

import numpy as np


def curve(run: str, window: int, steps: int) -> np.ndarray:
    """Success rate of the episodes that end in each window of `window` steps (NaN if none)."""
    n = steps // window
    hits, count = np.zeros(n), np.zeros(n)
    with open(os.path.join(run, "episodes.jsonl")) as f:
        for line in f:
            e = json.loads(line)
            w = (int(e["global_step"]) - 1) // window
            if 0 <= w < n:
                count[w] += 1
                hits[w] += e["outcome"] == "success"
    with np.errstate(invalid="ignore"):
        return np.where(count > 0, hits / np.maximum(count, 1), np.nan)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--group", action="append", required=True, metavar="LABEL=GLOB")
    p.add_argument("--window", type=int, default=10_000)
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--title", default="")
    p.add_argument("--out", required=True, help="path without extension")
    a = p.parse_args()

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    x = (np.arange(a.steps // a.window) + 1) * a.window
    rows = ["| learner | seeds | success in the last window, per seed | mean | range | steps to half the final mean |",
            "|---|---|---|---|---|---|"]
    for g in a.group:
        label, pattern = g.rsplit("=", 1)
        runs = sorted(r for r in glob.glob(pattern) if os.path.isfile(os.path.join(r, "episodes.jsonl")))
        if not runs:
            raise SystemExit(f"--group {g}: no run matches {pattern}")
        curves = np.array([curve(r, a.window, a.steps) for r in runs])
        mean = np.nanmean(curves, axis=0)
        ax.plot(x, mean, label=f"{label} ({len(runs)} seeds)")
        ax.fill_between(x, np.nanmin(curves, axis=0), np.nanmax(curves, axis=0), alpha=0.2)
        last = curves[:, -1]
        # Only a curve that rises has a time to rise.
        half = np.argmax(mean >= 0.5 * mean[-1]) if mean[-1] >= 0.05 else None
        rows.append(
            f"| {label} | {len(runs)} | {', '.join(f'{v:.2f}' for v in last)} | {np.nanmean(last):.2f} | "
            f"{np.nanmin(last):.2f}–{np.nanmax(last):.2f} | "
            f"{'–' if half is None else f'{x[half] // 1000} k'} |"
        )
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"training success (episodes ending in each {a.window // 1000} k steps)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(a.title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    fig.savefig(a.out + ".png", dpi=120)
    fig.savefig(a.out + ".svg")
    with open(a.out + ".md", "w") as f:
        f.write("\n".join(rows) + "\n")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
