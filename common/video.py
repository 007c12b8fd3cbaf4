"""One evaluation episode of a policy, rendered offscreen and written as a GIF (the scripts' ``--capture-video``).

CleanRL's scripts record episodes with gymnasium's ``RecordVideo`` wrapper, which writes MP4 through
moviepy. Ours evaluate many episodes at once through ``common.state.BatchEnv``, so the recording is a
separate, single episode: the same mean-action policy at the same target return and context as the
scripts' evaluation, from the evaluation's first seed, so its return is the first evaluation episode's.
Frames come from MuJoCo's offscreen renderer (``MUJOCO_GL=egl`` unless the caller chose another
backend: no display is needed) and are written by imageio's pillow plugin, so nothing beyond
requirements.txt is installed for it.
"""

from __future__ import annotations

import os
from typing import Callable, Optional

import numpy as np
import torch

from common.envs import make_env
from common.model import ContextWindow

FRAME_SKIP = 4  # Hopper steps at 125 Hz; every 4th frame plays at about real time at 30 fps
FPS = 30


@torch.no_grad()
def record_episode(model, env_id: str, path: str, target_return: float, context: int, state_mean, state_std,
                   rtg_scale: float, seed: int, device, max_steps: Optional[int] = None,
                   frame_skip: int = FRAME_SKIP, rtg_reward: Optional[Callable] = None) -> dict:  # fmt: skip
    """Roll out one mean-action episode at target_return, write its frames to ``path`` (GIF).

    Returns {"return", "length", "frames", "path"}. The policy is the scripts' evaluation policy:
    a ContextWindow of ``context`` steps, states normalised by the pretraining statistics, the RTG
    token (target_return - rewards so far) * rtg_scale; with ``rtg_reward`` (odt_td3.py's reward
    transform) the RTG counts transformed rewards, as that script's rollouts do. "return" is raw.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")  # read when the renderer is created, not at import
    import imageio.v3 as iio  # only here: a run without --capture-video needs no image writer

    model.eval()
    env = make_env(env_id, render_mode="rgb_array")
    obs, _ = env.reset(seed=seed)
    window = ContextWindow(1, context, obs.shape[-1], env.action_space.shape[0], device)
    rtg = float(target_return)
    window.start([0], (obs[None] - state_mean) / state_std, [rtg * rtg_scale])
    frames, total, t, done = [env.render()], 0.0, 0, False
    while not done and (max_steps is None or t < max_steps):
        action = window.act(model, deterministic=True)[0].cpu().numpy()
        window.push_action([0], action)
        obs, reward, terminated, truncated, _ = env.step(action[0])
        spent = float(reward) if rtg_reward is None else float(rtg_reward(np.array([reward]))[0])
        total, rtg, t, done = total + float(reward), rtg - spent, t + 1, terminated or truncated
        if t % frame_skip == 0 or done:
            frames.append(env.render())
        if not done:
            window.push_step([0], (obs[None] - state_mean) / state_std, [rtg * rtg_scale])
    env.close()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    iio.imwrite(path, np.stack(frames), extension=".gif", duration=int(1000 / FPS), loop=0)
    return {"return": total, "length": t, "frames": len(frames), "path": path}
