"""Train sb3-contrib's RecurrentPPO on an `auv gym` world with `auv train`'s PPO settings.

Writes OUT/episodes.jsonl in `auv train`'s format (episode, global_step, return, length,
outcome), so that tools/reference/compare.py reads both learners' runs alike, and OUT/config.json.

    python tools/reference/train_sb3.py --algo lstm-ppo --scene corridor --steps 200000 \
        --seed 0 --out runs/sb3-lstm-corridor-0
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch
from sb3_contrib import RecurrentPPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecNormalize

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from auv_gym import AuvVecEnv  # noqa: E402

# The critic of each choice, in sb3-contrib's terms.
CRITICS = {
    # sb3-contrib's default: the critic has an LSTM of its own.
    "own-lstm": dict(shared_lstm=False, enable_critic_lstm=True),
    # One LSTM; the critic reads its output without sending gradients into it.
    "shared-lstm": dict(shared_lstm=True, enable_critic_lstm=False),
}


class EpisodeLog(BaseCallback):
    def __init__(self, path: str):
        super().__init__()
        self.f = open(path, "w")
        self.n = 0

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            if "outcome" in info:
                ep = info["episode"]
                self.f.write(json.dumps({
                    "episode": self.n, "global_step": int(self.num_timesteps),
                    "return": ep["r"], "length": ep["l"], "outcome": info["outcome"],
                }) + "\n")
                self.n += 1
        return True

    def _on_training_end(self) -> None:
        self.f.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--auv", default="target/release/auv", help="the auv binary")
    p.add_argument("--algo", default="cpm-lstm-ppo", help="the auv preset whose world is served")
    p.add_argument("--scene", default="corridor")
    p.add_argument("--protocol", default="held-out", choices=["held-out", "paper"])
    p.add_argument("--set", action="append", default=[], help="a world override, key=value")
    p.add_argument("--reward-scale", type=float, default=1.0)
    p.add_argument("--norm-reward", action="store_true",
                   help="VecNormalize's running return normaliser (clip 10)")
    p.add_argument("--critic", choices=sorted(CRITICS), default="own-lstm")
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--out", required=True)
    a = p.parse_args()

    torch.set_num_threads(1)
    os.makedirs(a.out, exist_ok=True)
    env = AuvVecEnv(a.auv, a.envs, a.seed, algo=a.algo, scene=a.scene, protocol=a.protocol,
                    sets=a.set, reward_scale=a.reward_scale)
    if a.norm_reward:
        env = VecNormalize(env, norm_obs=False, norm_reward=True, clip_reward=10.0, gamma=0.99)
    # auv's Table-1 PPO: 2048 transitions per update, minibatches of 64, 10 epochs, lr 3e-4,
    # gamma 0.99, lambda 0.95, clip 0.2, no entropy bonus, vf 0.5, gradient norm 0.5,
    # normalised advantages; a 64-unit LSTM under three 64-unit tanh layers per head.
    kwargs = dict(
        lstm_hidden_size=64, n_lstm_layers=1,
        net_arch=dict(pi=[64, 64, 64], vf=[64, 64, 64]),
        activation_fn=torch.nn.Tanh, **CRITICS[a.critic],
    )
    model = RecurrentPPO(
        "MlpLstmPolicy", env, learning_rate=3e-4, n_steps=2048 // a.envs, batch_size=64,
        n_epochs=10, gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, vf_coef=0.5,
        max_grad_norm=0.5, normalize_advantage=True, policy_kwargs=kwargs, seed=a.seed,
        device="cpu", verbose=0,
    )
    config = dict(vars(a), learner="sb3-contrib RecurrentPPO", policy_kwargs=str(kwargs))
    with open(os.path.join(a.out, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
    t0 = time.time()
    model.learn(total_timesteps=a.steps, callback=EpisodeLog(os.path.join(a.out, "episodes.jsonl")))
    wall = time.time() - t0
    with open(os.path.join(a.out, "summary.json"), "w") as f:
        json.dump({"steps": a.steps, "wall_s": wall, "env_steps_per_s": a.steps / wall}, f)
    print(f"{a.out}: {a.steps} steps in {wall:.0f} s ({a.steps / wall:.0f} env-steps/s)")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
