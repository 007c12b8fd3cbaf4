"""A yardstick for pretraining: MLP behaviour cloning on any dataset the project loads, scored as pretrain_dt.py scores.

Plain behaviour cloning (as CORL's ``any_percent_bc.py``: an MLP actor with a tanh output trained by MSE on the
dataset's (state, action) pairs, states normalised by the dataset's mean and std): 2 hidden layers of 256 ReLU
units, Adam lr 1e-3, batch 256. It is evaluated exactly as pretrain_dt.py evaluates a DT:
10 episodes in parallel, deterministic action, evaluation seeds seed + 10000, D4RL normalised score. Beside the
score it prints the data's own score and the MSE of the policy's action on the data, so pretraining can be read
against it: the DT should score at least what BC scores with the same number of gradient steps.

    python benchmarks/bc_baseline.py --env-id hopper-medium-v2 --dataset-path ../shared/data/hopper_sac_low-v5.hdf5 \\
        --num-updates 1500
    python benchmarks/bc_baseline.py --env-id hopper-random-v2 --generated-steps 20000 --num-updates 300
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import torch.nn as nn
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common.datasets import load_trajectories, state_mean_std  # noqa: E402
from common.envs import DatasetError, get_spec  # noqa: E402
from common.state import BatchEnv  # noqa: E402

EVAL_SEED_OFFSET = 10_000  # the same evaluation seeds as pretrain_dt.py


@dataclass
class Args:
    env_id: str = "hopper-medium-v2"
    """D4RL dataset name (the environment and the normalised score follow from it)"""
    dataset_path: Optional[str] = None
    """a D4RL-format HDF5 file to use instead of looking up the dataset"""
    generated_steps: int = 1_000_000
    """size of the generated stand-in for *-random-* names when no D4RL data is found"""
    seed: int = 1
    """seed of the run (data order, init; the generated stand-in uses it too, as pretrain_dt.py)"""
    num_updates: int = 1500
    """gradient steps (match the DT pretraining being compared)"""
    batch_size: int = 256
    """(state, action) pairs per step"""
    learning_rate: float = 1e-3
    """Adam learning rate"""
    hidden_size: int = 256
    """width of each hidden layer"""
    n_hidden: int = 2
    """hidden layers"""
    eval_episodes: int = 10
    """evaluation episodes (deterministic action), as pretrain_dt.py"""
    log_every: int = 250
    """print the training MSE every this many steps"""
    out: Optional[str] = None
    """also write the results as one JSON object to this file"""


def make_actor(obs_dim: int, act_dim: int, hidden: int, n_hidden: int) -> nn.Sequential:
    """MLP with ReLU hidden layers and a tanh output (actions lie in [-1, 1])."""
    layers, width = [], obs_dim
    for _ in range(n_hidden):
        layers += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    return nn.Sequential(*layers, nn.Linear(width, act_dim), nn.Tanh())


@torch.no_grad()
def evaluate(actor, env_id: str, n_episodes: int, state_mean, state_std, seed: int) -> np.ndarray:
    """Raw returns [n] of n_episodes run in parallel with the deterministic action."""
    envs = BatchEnv(env_id, n_episodes)
    obs = envs.reset(seed)
    returns = np.zeros(n_episodes)
    while envs.alive.any():
        alive = np.flatnonzero(envs.alive)
        action = actor(torch.as_tensor((obs - state_mean) / state_std, dtype=torch.float32)).numpy()
        obs, reward, _, _ = envs.step(action)
        returns[alive] += reward[alive]
    envs.close()
    return returns


if __name__ == "__main__":
    args = tyro.cli(Args)
    try:
        spec = get_spec(args.env_id)
        trajectories, source = load_trajectories(args.env_id, args.dataset_path, False, args.generated_steps, args.seed)
    except DatasetError as e:
        sys.exit(f"error: {e}")
    t0 = time.time()
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    state_mean, state_std = state_mean_std(trajectories)
    states = torch.as_tensor(
        (np.concatenate([t["observations"] for t in trajectories]) - state_mean) / state_std, dtype=torch.float32
    )  # [N, obs_dim]
    actions = torch.as_tensor(np.concatenate([t["actions"] for t in trajectories]), dtype=torch.float32)
    actor = make_actor(spec.obs_dim, spec.act_dim, args.hidden_size, args.n_hidden)
    optimizer = torch.optim.Adam(actor.parameters(), lr=args.learning_rate)
    for step in range(1, args.num_updates + 1):
        idx = torch.as_tensor(rng.integers(0, len(states), args.batch_size))
        loss = ((actor(states[idx]) - actions[idx]) ** 2).mean()
        if not torch.isfinite(loss):
            sys.exit(f"error: non-finite BC loss at step {step}")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step % args.log_every == 0:
            print(f"step {step}/{args.num_updates}  mse {loss.item():.4f}")
    train_s = time.time() - t0
    with torch.no_grad():
        mse = float(((actor(states) - actions) ** 2).mean())
    returns = evaluate(actor, args.env_id, args.eval_episodes, state_mean, state_std, args.seed + EVAL_SEED_OFFSET)
    score = spec.normalized_score(returns)
    data_score = float(np.mean(spec.normalized_score(np.array([t["rewards"].sum() for t in trajectories]))))
    result = {"env_id": args.env_id, "source": source, "num_updates": args.num_updates, "seed": args.seed,
              "normalized_score": float(score.mean()), "normalized_score_std": float(score.std()),
              "return": float(returns.mean()), "action_mse": mse, "data_score": data_score,
              "train_s": train_s, "wall_s": time.time() - t0}  # fmt: skip
    print(f"BC: normalized score {score.mean():.2f} +- {score.std():.2f} (data {data_score:.1f}), action MSE {mse:.4f}")
    print(json.dumps(result))
    if args.out is not None:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
