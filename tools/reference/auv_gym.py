"""The environments of `auv gym` as a Stable-Baselines3 VecEnv.

`AuvVecEnv` starts one `auv gym` process hosting `n_envs` environments and speaks its JSON-lines
protocol (cli/src/cmd/gym.rs). The world is exactly the one `auv train` builds for the same
preset, `--set` overrides, protocol and scene; observations and rewards are raw.

Episodes end as in `auv train`: success, collision and out of bounds terminate; the time limit
truncates (SB3 bootstraps it from `terminal_observation`), unless the world reads it as a failure.
Environment i's k-th episode has the seed `seed * 1_000_003 + i * 100_003 + k`, so a run is
reproducible from its seed.
"""

from __future__ import annotations

import json
import subprocess
from typing import Any, Sequence

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv


class GymError(RuntimeError):
    """`auv gym` refused a request or stopped."""


class AuvVecEnv(VecEnv):
    def __init__(
        self,
        auv: str,
        n_envs: int,
        seed: int,
        algo: str = "cpm-lstm-ppo",
        scene: str = "corridor",
        protocol: str = "held-out",
        sets: Sequence[str] = (),
        reward_scale: float = 1.0,
    ):
        cmd = [auv, "gym", "--algo", algo, "--scene", scene, "--protocol", protocol,
               "--envs", str(n_envs)]
        for s in sets:
            cmd += ["--set", s]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, bufsize=1)
        self.hello = self._read()
        self.obs_len = int(self.hello["obs_len"])
        self.reward_scale = reward_scale
        self.base_seed = seed
        self.episode_k = [0] * n_envs
        self.actions = None
        obs_space = spaces.Box(-np.inf, np.inf, shape=(self.obs_len,), dtype=np.float32)
        super().__init__(n_envs, obs_space, spaces.Discrete(int(self.hello["num_actions"])))
        self.returns = np.zeros(n_envs)
        self.lengths = np.zeros(n_envs, dtype=np.int64)

    # --- protocol ---------------------------------------------------------------------------
    def _read(self) -> dict[str, Any]:
        line = self.proc.stdout.readline()
        if not line:
            raise GymError(f"auv gym stopped (exit code {self.proc.poll()})")
        msg = json.loads(line)
        if "error" in msg:
            raise GymError(msg["error"])
        return msg

    def _ask(self, req: dict[str, Any]) -> dict[str, Any]:
        self.proc.stdin.write(json.dumps(req) + "\n")
        return self._read()

    def _seed(self, i: int) -> int:
        s = self.base_seed * 1_000_003 + i * 100_003 + self.episode_k[i]
        self.episode_k[i] += 1
        return s % (1 << 64)

    # --- VecEnv -----------------------------------------------------------------------------
    def reset(self):
        b = self._ask({"op": "reset", "seeds": [self._seed(i) for i in range(self.num_envs)]})
        self.returns[:] = 0.0
        self.lengths[:] = 0
        return np.asarray(b["obs"], dtype=np.float32)

    def step_async(self, actions):
        self.actions = [int(a) for a in np.asarray(actions).reshape(-1)]

    def step_wait(self):
        b = self._ask({"op": "step", "actions": self.actions})
        obs = np.asarray(b["obs"], dtype=np.float32)
        raw = np.asarray(b["reward"], dtype=np.float64)
        self.returns += raw
        self.lengths += 1
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for i in range(self.num_envs):
            term, trunc = b["terminated"][i], b["truncated"][i]
            if not (term or trunc):
                continue
            dones[i] = True
            infos[i] = {
                "terminal_observation": obs[i].copy(),
                "TimeLimit.truncated": bool(trunc and not term),
                "outcome": b["outcome"][i],
                "episode": {"r": float(self.returns[i]), "l": int(self.lengths[i])},
            }
            self.returns[i] = 0.0
            self.lengths[i] = 0
            fresh = self._ask({"op": "reset_one", "env": i, "seed": self._seed(i)})
            obs[i] = np.asarray(fresh["obs"][i], dtype=np.float32)
        return obs, (raw * self.reward_scale).astype(np.float32), dones, infos

    def close(self):
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(json.dumps({"op": "close"}) + "\n")
                self.proc.stdin.close()
            except BrokenPipeError:
                pass
            self.proc.wait(timeout=10)

    # Not needed by PPO; present because VecEnv declares them.
    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name)] * self.num_envs

    def set_attr(self, attr_name, value, indices=None):
        setattr(self, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        raise NotImplementedError(method_name)

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * self.num_envs

    def seed(self, seed=None):
        if seed is not None:
            self.base_seed = seed
        return [None] * self.num_envs
