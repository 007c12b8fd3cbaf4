"""One evaluation episode of a policy, rendered offscreen and written as a GIF (the scripts' ``--capture-video``).

CleanRL's scripts record episodes with gymnasium's ``RecordVideo`` wrapper, which writes MP4 through
moviepy. Ours evaluate many episodes at once through ``common.state.BatchEnv``, so the recording is a
separate, single episode: the same mean-action policy at the same target return and context as the
scripts' evaluation, from the evaluation's first seed, so its return is the first evaluation episode's.
Frames come from MuJoCo's offscreen renderer (``MUJOCO_GL=egl`` unless the caller chose another
backend: no display is needed) and are written by imageio's pillow plugin, so nothing beyond
requirements.txt is installed for it.

Several checkpoints side by side in one GIF, each its evaluation episode from the same seed (the study's
GRPO-DT policy next to the DT it started from):

    python -m common.video --checkpoints runs/dt/checkpoint.pt runs/grpo/checkpoint.pt \
        --labels "pretrained DT" GRPO-DT --target-return 3600 --context 5 --out grpo_vs_dt.gif
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np
import torch

from common.envs import make_env
from common.model import ContextWindow

FRAME_SKIP = 4  # Hopper steps at 125 Hz; every 4th frame plays at about real time at 30 fps
FPS = 30


@torch.no_grad()
def episode_frames(model, env_id: str, target_return: float, context: int, state_mean, state_std, rtg_scale: float,
                   seed: int, device, max_steps: Optional[int] = None, frame_skip: int = FRAME_SKIP,
                   rtg_reward: Optional[Callable] = None) -> tuple[list[np.ndarray], float, int]:  # fmt: skip
    """Roll out one mean-action episode at target_return; returns (its frames, its raw return, its length).

    The policy is the scripts' evaluation policy: a ContextWindow of ``context`` steps, states normalised by the
    pretraining statistics, the RTG token (target_return - rewards so far) * rtg_scale; with ``rtg_reward``
    (odt_td3.py's reward transform) the RTG counts transformed rewards, as that script's rollouts do. The frames are
    the first one, then one every ``frame_skip`` steps, and the last one.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")  # read when the renderer is created, not at import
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
    return frames, total, t


def write_gif(path: str, frames) -> None:
    """Write ``frames`` (H x W x 3 uint8 each) to ``path`` as a looping GIF at FPS."""
    import imageio.v3 as iio  # only here: a run without --capture-video needs no image writer

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    iio.imwrite(path, np.stack(frames), extension=".gif", duration=int(1000 / FPS), loop=0)


def record_episode(model, env_id: str, path: str, target_return: float, context: int, state_mean, state_std,
                   rtg_scale: float, seed: int, device, max_steps: Optional[int] = None,
                   frame_skip: int = FRAME_SKIP, rtg_reward: Optional[Callable] = None) -> dict:  # fmt: skip
    """Roll out one mean-action episode (``episode_frames``) and write its frames to ``path`` (GIF).

    Returns {"return", "length", "frames", "path"}; "return" is raw.
    """
    frames, total, t = episode_frames(model, env_id, target_return, context, state_mean, state_std, rtg_scale, seed,
                                      device, max_steps, frame_skip, rtg_reward)  # fmt: skip
    write_gif(path, frames)
    return {"return": total, "length": t, "frames": len(frames), "path": path}


LABEL_HEIGHT = 18  # pixels of the caption strip above each clip


def side_by_side(clips: Sequence[Sequence[np.ndarray]], labels: Sequence[str]) -> list[np.ndarray]:
    """The frames of several episodes next to each other, left to right, each under its label.

    The result is as long as the longest clip; a clip that ended earlier (the hopper fell) holds its last frame,
    darkened, so that where each episode ended stays visible. Written by hand: imageio and Pillow write frames but
    do not compose them.
    """
    from PIL import Image, ImageDraw  # Pillow: imageio's GIF writer brings it

    if len(clips) != len(labels) or not clips:
        raise ValueError(f"{len(clips)} clips and {len(labels)} labels: one label per clip")
    height, width = clips[0][0].shape[:2]
    if any(clip[0].shape[:2] != (height, width) for clip in clips):
        raise ValueError("every clip must have the same frame size")
    strips = []
    for label in labels:  # a white caption strip per clip, drawn once
        strip = Image.new("RGB", (width, LABEL_HEIGHT), "white")
        ImageDraw.Draw(strip).text((4, 3), label, fill="black")
        strips.append(np.asarray(strip))
    out = []
    for i in range(max(len(clip) for clip in clips)):
        panels = []
        for clip, strip in zip(clips, strips):
            frame = clip[i] if i < len(clip) else (clip[-1] * 0.5).astype(np.uint8)  # ended: held, darkened
            panels.append(np.concatenate([strip, frame], axis=0))
        out.append(np.concatenate(panels, axis=1))
    return out


@dataclass
class Args:
    """Episodes of several checkpoints side by side in one GIF (e.g. a pretrained DT and the policy finetuned
    from it): each the scripts' mean-action evaluation episode from the same seed."""

    checkpoints: tuple[str, ...]
    """the checkpoints, left to right (pretrain_dt.py's or a finetuning script's)"""
    labels: Optional[tuple[str, ...]] = None
    """a caption per checkpoint (default: the checkpoint's folder name)"""
    out: str = "side_by_side.gif"
    """the GIF to write"""
    target_return: Optional[float] = None
    """initial RTG of every episode, raw reward units (default: each checkpoint's own evaluation target)"""
    context: Optional[int] = None
    """context of every policy (default: each checkpoint's own evaluation context)"""
    seed: int = 10_000
    """the episodes' reset seed (the scripts' first evaluation episode of --seed s is s + 10000)"""
    max_steps: Optional[int] = None
    """stop every episode after this many steps (default: the environment's limit)"""
    cuda: bool = False
    """roll out on CUDA when available"""


def main(args: Args) -> list[dict]:
    """Write args.out; returns each checkpoint's {"label", "return", "length"}. A bad input is a UserError."""
    from common.checkpoint import load_checkpoint
    from common.runs import UserError, check_checkpoint_file

    labels = args.labels or tuple(os.path.basename(os.path.dirname(os.path.abspath(c))) for c in args.checkpoints)
    if len(labels) != len(args.checkpoints):
        raise UserError(f"--labels: {len(labels)} labels for {len(args.checkpoints)} checkpoints")
    for path in args.checkpoints:
        check_checkpoint_file(path, what="--checkpoints")
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    loaded = [load_checkpoint(path, device) for path in args.checkpoints]
    datasets = {ck.get("dataset") for _, ck in loaded}
    if len(datasets) != 1:
        raise UserError(f"the checkpoints come from different datasets ({', '.join(map(str, sorted(datasets)))})")
    env_id, clips, episodes = datasets.pop(), [], []
    for label, (model, ck) in zip(labels, loaded):
        target = args.target_return if args.target_return is not None else ck["eval_rtg"]
        context = min(args.context if args.context is not None else ck["eval_context"], model.cfg.max_length)
        mean, std = (np.asarray(ck[k], dtype=np.float32) for k in ("state_mean", "state_std"))
        frames, total, length = episode_frames(model, env_id, target, context, mean, std, ck["rtg_scale"], args.seed,
                                               device, args.max_steps)  # fmt: skip
        clips.append(frames)
        episodes.append({"label": label, "return": total, "length": length})
        print(f"{label}: return {total:.1f}, {length} steps (target {target}, context {context})")
    write_gif(args.out, side_by_side(clips, labels))
    print(f"wrote {args.out}")
    return episodes


if __name__ == "__main__":
    import sys

    import tyro

    from common.runs import UserError

    try:
        main(tyro.cli(Args))
    except UserError as e:
        sys.exit(f"error: {e}")
