"""n episodes of one environment stepped together by a Decision Transformer: the bookkeeping every rollout shares.

Every rollout of the project (the finetuning scripts' online episodes, GRPO-DT's restored sub-trajectories, the
evaluations) runs the same loop: one ``BatchEnv`` of n environments (common/state.py) and one context window per
environment (``ContextWindow``, common/model.py); per step, one batched forward for the rows asked for, the actions
into the windows, one batched environment step, the RTG drops by the reward, and the windows of the environments
that go on roll one step. ``Episodes`` holds that state and does the per-step bookkeeping; each script keeps its
own forward and what it records, so the loop it reads is still its algorithm's. The conventions, as in the paper's
and ODT's code: states enter normalised, (s - state_mean) / state_std; the RTG token is rtg_scale * (target return
- the rewards received so far), in raw units unless a script passes the transform its rewards go through.
"""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from common.model import ContextWindow
from common.state import BatchEnv


class Episodes:
    """n environments, one context window each, and each one's raw RTG (``rtg``, target - rewards so far).

    ``Episodes(env_id, n, ..., seed=s)`` resets environment i from seed s + i and starts every window at the target
    return. ``envs`` passes an existing ``BatchEnv`` instead (GRPO-DT's sub-trajectory environments, restored by the
    caller; ``close`` then leaves it open); with ``seed=None`` nothing is reset or started, and the caller restores
    the environments and writes ``obs``, ``window`` rows and ``rtg`` itself.
    """

    def __init__(self, env_id: str, n: int, context: int, target_return: float, state_mean, state_std,
                 rtg_scale: float, device, seed: Optional[int] = None, envs: Optional[BatchEnv] = None):  # fmt: skip
        self.own_envs = envs is None
        self.envs = BatchEnv(env_id, n) if envs is None else envs
        self.n, self.state_mean, self.state_std, self.rtg_scale = n, state_mean, state_std, rtg_scale
        self.window = ContextWindow(n, context, self.envs.obs_dim, self.envs.act_dim, device)
        self.rtg = np.full(n, float(target_return))
        self.obs: Optional[np.ndarray] = None
        if seed is not None:
            self.obs = self.envs.reset(seed)
            self.window.start(np.arange(n), self.normalize(self.obs), self.rtg * rtg_scale)

    @property
    def alive(self) -> np.ndarray:
        """[n] bool: the environments whose episode has not ended."""
        return self.envs.alive

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """The state as the policy sees it: (s - state_mean) / state_std."""
        return (obs - self.state_mean) / self.state_std

    def step(self, action: np.ndarray, rtg_reward: Optional[Callable] = None, roll_ended: bool = False):
        """One step of every live environment with its row of ``action`` [n, act_dim] (dead rows are ignored).

        The action goes into the newest window slot, the environments step, each live RTG drops by its reward (or
        by ``rtg_reward(reward)``, a script's reward transform), and the windows of the environments that go on roll
        to the next state (with ``roll_ended`` also those that just ended: their rolled window is s' there).
        Returns (the rows stepped [m], next obs [n, obs_dim], reward [n], terminated [n], truncated [n]), as
        ``BatchEnv.step`` returns them; ``obs`` becomes the next observation.
        """
        alive = np.flatnonzero(self.envs.alive)
        self.window.push_action(alive, action[alive])
        obs, reward, terminated, truncated = self.envs.step(action)  # finished environments are not stepped
        drop = reward if rtg_reward is None else rtg_reward(reward)
        self.rtg[alive] -= drop[alive]
        rows = alive if roll_ended else alive[self.envs.alive[alive]]
        if len(rows):
            self.window.push_step(rows, self.normalize(obs[rows]), self.rtg[rows] * self.rtg_scale)
        self.obs = obs
        return alive, obs, reward, terminated, truncated

    def close(self) -> None:
        """Close the environments, unless they were passed in."""
        if self.own_envs:
            self.envs.close()
