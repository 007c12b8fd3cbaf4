"""The mean-action evaluation of a Decision Transformer: the score every script logs as eval/normalized_score.

n episodes in parallel (``common.state.BatchEnv``), one batched forward per step, the action tanh(mu) of the
policy (the plain output of a deterministic DT), conditioned on a target return: the protocol of the paper's
evaluation (the mean action at g_online, 10 episodes) and of ODT's ``evaluate_episode_rtg``.
"""

from __future__ import annotations

import numpy as np
import torch

from common.model import ContextWindow
from common.state import BatchEnv


@torch.no_grad()
def evaluate(model, env_id, n_episodes, target_return, context, state_mean, state_std, rtg_scale, seed, device,
             bf16: bool = False) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Run n_episodes in parallel with the mean action, conditioned on target_return, from reset seeds seed, seed + 1...

    The RTG token starts at rtg_scale * target_return and drops by rtg_scale * each raw reward; states enter
    normalised, (s - state_mean) / state_std; the window keeps the last ``context`` steps. ``bf16``: the forward
    under bfloat16 autocast. Returns (raw returns [n] float64, lengths [n] int64).
    """
    model.eval()
    envs = BatchEnv(env_id, n_episodes)
    obs = envs.reset(seed)
    window = ContextWindow(n_episodes, context, envs.obs_dim, envs.act_dim, device)
    rtg = np.full(n_episodes, float(target_return))
    window.start(np.arange(n_episodes), (obs - state_mean) / state_std, rtg * rtg_scale)
    returns, lengths = np.zeros(n_episodes), np.zeros(n_episodes, dtype=np.int64)
    while envs.alive.any():
        alive = np.flatnonzero(envs.alive)
        action = window.act(model, deterministic=True, amp=bf16)[0].cpu().numpy()
        window.push_action(alive, action[alive])
        obs, reward, _, _ = envs.step(action)
        returns[alive] += reward[alive]
        lengths[alive] += 1
        rtg[alive] -= reward[alive]
        cont = alive[envs.alive[alive]]
        if len(cont):
            window.push_step(cont, (obs[cont] - state_mean) / state_std, rtg[cont] * rtg_scale)
    envs.close()
    return returns, lengths
