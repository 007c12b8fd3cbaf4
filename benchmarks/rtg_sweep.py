"""Does a pretrained DT condition on its return-to-go? Score vs target return and context, plus fit to the data.

For one checkpoint written by pretrain_dt.py: the D4RL normalised score (mean action, the same `evaluate` and
seeds as pretrain_dt.py) at every (target return, evaluation context) pair asked for, and on the dataset's own
segments the mean action's MSE against the data's actions and the RTG sensitivity: the mean |change| of the mean
action when every RTG token of a segment is set to the lowest and then to the highest target return.

    python benchmarks/rtg_sweep.py --checkpoint runs/x/checkpoint.pt \
        --dataset-path ../shared/data/hopper_sac_low-v5.hdf5 --targets 1800 3600 7200 --contexts 20 1

This is a measurement for docs/pretrain_dt.md (does the pretrained DT follow its target return?), not a test.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common.checkpoint import load_checkpoint  # noqa: E402
from common.datasets import SegmentBatcher, load_trajectories  # noqa: E402
from common.envs import get_spec  # noqa: E402
from common.model import tanh_gaussian_mean_action  # noqa: E402
from pretrain_dt import EVAL_SEED_OFFSET, evaluate  # noqa: E402


@dataclass
class Args:
    checkpoint: str
    """a checkpoint written by pretrain_dt.py"""
    targets: list[float] = field(default_factory=lambda: [1800.0, 3600.0, 7200.0])
    """target returns (raw reward units) to condition the evaluation on"""
    contexts: list[int] = field(default_factory=lambda: [20, 1])
    """evaluation context lengths"""
    eval_episodes: int = 10
    """episodes per (target, context) pair, as pretrain_dt.py"""
    dataset_path: Optional[str] = None
    """D4RL-format HDF5 file of the data (default: the checkpoint's dataset, found as pretrain_dt.py finds it)"""
    generated_steps: int = 20_000
    """size of a generated stand-in, where the checkpoint's data was one"""
    fit_segments: int = 2048
    """dataset segments on which the action MSE and the RTG sensitivity are measured"""
    seed: int = 1
    """seed of the evaluation (pretrain_dt.py evaluates with seed + 10000) and of the segment sample"""
    out: Optional[str] = None
    """also write the results as one JSON object to this file"""


@torch.no_grad()
def fit_to_data(model, batcher: SegmentBatcher, n: int, rtg_low: float, rtg_high: float, rng) -> dict:
    """Action MSE of tanh(mu) against the data on real steps, and mean |a(rtg_high) - a(rtg_low)|."""
    model.eval()
    b = batcher.sample(n, rng)
    m = b["mask"].float()[..., None]  # [B, K, 1]
    mu, _ = model(b["states"], b["actions"], b["rtg"], b["timesteps"], b["mask"])
    mse = (((tanh_gaussian_mean_action(mu) - b["actions"]) ** 2) * m).sum() / (m.sum() * mu.shape[-1])
    lo = tanh_gaussian_mean_action(model(b["states"], b["actions"], torch.full_like(b["rtg"], rtg_low),
                                         b["timesteps"], b["mask"])[0])  # fmt: skip
    hi = tanh_gaussian_mean_action(model(b["states"], b["actions"], torch.full_like(b["rtg"], rtg_high),
                                         b["timesteps"], b["mask"])[0])  # fmt: skip
    sensitivity = ((hi - lo).abs() * m).sum() / (m.sum() * mu.shape[-1])
    return {"action_mse": float(mse), "rtg_sensitivity": float(sensitivity)}


if __name__ == "__main__":
    args = tyro.cli(Args)
    t0 = time.time()
    model, ckpt = load_checkpoint(args.checkpoint)
    model.set_dropout(0.0)
    env_id, rtg_scale = ckpt["dataset"], ckpt["rtg_scale"]
    spec = get_spec(env_id)
    state_mean, state_std = np.asarray(ckpt["state_mean"]), np.asarray(ckpt["state_std"])
    trajectories, _ = load_trajectories(env_id, args.dataset_path, False, args.generated_steps, ckpt["args"]["seed"])
    batcher = SegmentBatcher(trajectories, model.cfg.max_length, rtg_scale, state_mean, state_std)
    data_score = float(np.mean(spec.normalized_score(np.array([t["rewards"].sum() for t in trajectories]))))
    result = {"checkpoint": args.checkpoint, "dataset": env_id, "data_score": data_score}
    result.update(fit_to_data(model, batcher, args.fit_segments, min(args.targets) * rtg_scale,
                              max(args.targets) * rtg_scale, np.random.default_rng(args.seed)))  # fmt: skip
    scores = {}
    for context in args.contexts:
        for target in args.targets:
            returns, _ = evaluate(model, env_id, args.eval_episodes, target, context, state_mean, state_std,
                                  rtg_scale, args.seed + EVAL_SEED_OFFSET, "cpu", False)  # fmt: skip
            score = spec.normalized_score(returns)
            scores[f"context{context}_target{target:g}"] = [float(score.mean()), float(score.std())]
            print(
                f"context {context:3d}  target {target:7g}: normalized score {score.mean():6.2f} +- {score.std():.2f}"
            )
    result["scores"] = scores
    result["wall_s"] = time.time() - t0
    print(json.dumps(result))
    if args.out is not None:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
