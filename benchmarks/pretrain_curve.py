"""The pretraining curve of a DT: score at several contexts and target returns every N updates, against BC.

One run of ``pretrain_dt.py`` is grown in chunks of ``--every`` updates (``--resume`` with a larger
``--num-updates``; resume is bitwise the uninterrupted run, so the checkpoint after k chunks is exactly what
``pretrain_dt.py --num-updates k*every`` with the same flags writes, provided the learning-rate schedule does
not depend on the length: pass a fixed ``--warmup-steps``). After each chunk the checkpoint is copied to
``ckpt_<updates>.pt`` and scored while the next chunk trains:

- mean-action score (D4RL normalised, ``common.evaluation.evaluate``: 10 episodes, seeds seed + 10000) at every
  (context, target) pair of ``--contexts`` x ``--targets``;
- stochastic-policy score at every context for ``--stochastic-target`` (actions sampled from the tanh-Gaussian
  with a generator of its own, seeded per evaluation), and the policy's entropy along those rollouts (the
  1-sample estimate -log pi(a) of the sampled action, averaged over steps), which is what GRPO-DT's groups see;
- the entropy on the data (the same estimate, averaged over ``--fit-segments`` dataset segments at the
  training context) and the mean action's MSE against the data's actions;
- MLP behaviour cloning (``benchmarks/bc_baseline.py``) with the same number of gradient steps, at each batch
  size of ``--bc-batch-sizes``.

Everything is written to ``run_dir/curve.jsonl`` (one row per checkpoint); a rerun with the same arguments
skips what is done (the chunks resume, the scored checkpoints are not scored again). It stops at
``--max-updates`` or once no context's best score (over targets) has risen by more than ``--flat-tolerance``
over the last ``--flat-window`` checkpoints. ``--plot`` draws the curve from curve.jsonl and exits.

    python benchmarks/pretrain_curve.py --env-id hopper-medium-v2 \\
        --dataset-path ../shared/data/hopper_sac_low-v5.hdf5 --run-dir runs/pretrain_curve/sac
    python benchmarks/pretrain_curve.py --env-id hopper-medium-v2 --run-dir runs/pretrain_curve/sac \\
        --plot docs/pretrain_curve_hopper_sac.png
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch
import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from common.checkpoint import load_checkpoint  # noqa: E402
from common.datasets import SegmentBatcher, load_trajectories  # noqa: E402
from common.envs import get_spec  # noqa: E402
from common.evaluation import evaluate  # noqa: E402
from common.model import ContextWindow, tanh_gaussian_mean_action, tanh_gaussian_sample  # noqa: E402
from common.state import BatchEnv  # noqa: E402
from pretrain_dt import EVAL_SEED_OFFSET  # noqa: E402

# The small model of the CPU studies (width 128, 3 layers, 1 head, batch 64), LAMB lr 1e-3 (docs/pretrain_dt.md,
# detail 6) with a warmup fixed at 500 updates (10% of ODT's 5000 hopper updates), so every checkpoint of the
# curve is a pretraining of that length with the same schedule.
SMALL_DT = ("--hidden-size 128 --n-layer 3 --n-head 1 --batch-size 64 --learning-rate 1e-3 --warmup-steps 500 "
            "--no-cuda")  # fmt: skip


@dataclass
class Args:
    env_id: str = "hopper-medium-v2"
    """D4RL dataset name (preset and environment)"""
    run_dir: str = "runs/pretrain_curve/hopper-medium-v2"
    """where the pretraining run, the checkpoint copies and curve.jsonl go"""
    dataset_path: Optional[str] = None
    """a D4RL-format HDF5 file (passed to pretrain_dt.py and bc_baseline.py)"""
    generated_steps: int = 20_000
    """size of a generated *-random-* stand-in"""
    seed: int = 1
    """pretraining seed (BC uses it too; evaluation seeds are seed + 10000, as pretrain_dt.py)"""
    pretrain_flags: str = SMALL_DT
    """pretrain_dt.py flags besides data, seed, length and run directory"""
    every: int = 1000
    """updates per chunk (one checkpoint scored per chunk)"""
    max_updates: int = 15_000
    """stop here at the latest"""
    contexts: list[int] = field(default_factory=lambda: [1, 5, 20])
    """evaluation contexts"""
    targets: list[float] = field(default_factory=lambda: [1800.0, 3600.0, 7200.0])
    """evaluation target returns (raw reward units)"""
    stochastic_target: float = 7200.0
    """target of the stochastic-policy evaluation (the hopper preset's g_online, what finetuning conditions on)"""
    eval_episodes: int = 10
    """episodes per evaluation"""
    fit_segments: int = 1024
    """dataset segments for the data entropy and the action MSE"""
    bc_batch_sizes: list[int] = field(default_factory=lambda: [64, 256])
    """BC runs at equal updates with these batch sizes (64: the DT's samples; 256: bc_baseline.py's default)"""
    flat_window: int = 3
    """checkpoints over which the curve must not rise to count as flat"""
    flat_tolerance: float = 2.0
    """normalised-score points a context's best score must gain within the window to count as rising"""
    plot: Optional[str] = None
    """only draw curve.jsonl to this PNG and exit"""
    table: bool = False
    """only print curve.jsonl as a markdown table and exit"""


@torch.no_grad()
def evaluate_stochastic(model, env_id, n_episodes, target, context, state_mean, state_std, rtg_scale, seed):
    """Scores of the sampled policy and the mean 1-sample entropy -log pi(a) along its own rollouts."""
    model.eval()
    generator = torch.Generator().manual_seed(seed)
    envs = BatchEnv(env_id, n_episodes)
    obs = envs.reset(seed)
    window = ContextWindow(n_episodes, context, envs.obs_dim, envs.act_dim, "cpu")
    rtg = np.full(n_episodes, float(target))
    window.start(np.arange(n_episodes), (obs - state_mean) / state_std, rtg * rtg_scale)
    returns, neg_log_probs = np.zeros(n_episodes), []
    while envs.alive.any():
        alive = np.flatnonzero(envs.alive)
        action, log_prob, _, _ = window.act(model, deterministic=False, generator=generator)
        action = action.numpy()
        neg_log_probs.append(-log_prob.numpy()[alive])
        window.push_action(alive, action[alive])
        obs, reward, _, _ = envs.step(action)
        returns[alive] += reward[alive]
        rtg[alive] -= reward[alive]
        cont = alive[envs.alive[alive]]
        if len(cont):
            window.push_step(cont, (obs[cont] - state_mean) / state_std, rtg[cont] * rtg_scale)
    envs.close()
    return returns, float(np.concatenate(neg_log_probs).mean())


@torch.no_grad()
def fit_to_data(model, batcher, n, seed):
    """Mean action MSE against the data and mean 1-sample entropy on n dataset segments (real steps only)."""
    model.eval()
    b = batcher.sample(n, np.random.default_rng(seed))
    m = b["mask"].float()
    mu, log_std = model(b["states"], b["actions"], b["rtg"], b["timesteps"], b["mask"])
    mse = (((tanh_gaussian_mean_action(mu) - b["actions"]) ** 2).mean(-1) * m).sum() / m.sum()
    _, log_prob = tanh_gaussian_sample(mu, log_std, generator=torch.Generator().manual_seed(seed))
    return float(mse), float((-log_prob * m).sum() / m.sum())


def score_checkpoint(args: Args, path: str, updates: int, trajectories) -> dict:
    model, ckpt = load_checkpoint(path)
    model.set_dropout(0.0)
    spec = get_spec(args.env_id)
    mean, std, scale = np.asarray(ckpt["state_mean"]), np.asarray(ckpt["state_std"]), ckpt["rtg_scale"]
    seed = args.seed + EVAL_SEED_OFFSET
    row = {"updates": updates}
    t0 = time.time()
    for context in args.contexts:
        for target in args.targets:
            returns, lengths = evaluate(model, args.env_id, args.eval_episodes, target, context, mean, std, scale,
                                        seed, "cpu", False)  # fmt: skip
            score = spec.normalized_score(returns)
            row[f"c{context}_t{target:g}"] = [float(score.mean()), float(score.std()), float(lengths.mean())]
        returns, entropy = evaluate_stochastic(model, args.env_id, args.eval_episodes, args.stochastic_target,
                                               context, mean, std, scale, seed)  # fmt: skip
        score = spec.normalized_score(returns)
        row[f"c{context}_stochastic"] = [float(score.mean()), float(score.std())]
        row[f"c{context}_rollout_entropy"] = entropy
    batcher = SegmentBatcher(trajectories, model.cfg.max_length, scale, mean, std)
    row["action_mse"], row["data_entropy"] = fit_to_data(model, batcher, args.fit_segments, args.seed)
    row["temperature"] = float(model.temperature.detach())
    row["eval_s"] = time.time() - t0
    return row


def run_bc(args: Args, updates: int, batch_size: int) -> dict:
    out = os.path.join(args.run_dir, f"bc_{updates}_b{batch_size}.json")
    if not os.path.exists(out):
        cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "bc_baseline.py"), "--env-id", args.env_id,
               "--seed", str(args.seed), "--num-updates", str(updates), "--batch-size", str(batch_size),
               "--generated-steps", str(args.generated_steps), "--out", out]  # fmt: skip
        if args.dataset_path:
            cmd += ["--dataset-path", args.dataset_path]
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    with open(out) as f:
        return json.load(f)


def pretrain_command(args: Args, updates: int) -> list[str]:
    cmd = [sys.executable, os.path.join(ROOT, "pretrain_dt.py"), "--env-id", args.env_id, "--seed", str(args.seed),
           "--num-updates", str(updates), "--run-dir", os.path.join(args.run_dir, "pretrain"), "--resume",
           "--save-every", str(args.every), "--eval-every", str(10**9), "--generated-steps", str(args.generated_steps),
           *shlex.split(args.pretrain_flags)]  # fmt: skip
    if args.dataset_path:
        cmd += ["--dataset-path", args.dataset_path]
    return cmd


def is_flat(rows: list[dict], args: Args) -> bool:
    """No context's best score (over targets) rose by more than the tolerance over the last window checkpoints."""
    if len(rows) <= args.flat_window:
        return False
    for context in args.contexts:
        best = [max(r[f"c{context}_t{t:g}"][0] for t in args.targets) for r in rows]
        if max(best[-args.flat_window :]) > max(best[: -args.flat_window]) + args.flat_tolerance:
            return False
    return True


def plot(args: Args, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(args.contexts), figsize=(5 * len(args.contexts), 4), sharey=True)
    x = [r["updates"] for r in rows]
    for ax, context in zip(np.atleast_1d(axes), args.contexts):
        for target in args.targets:
            ax.plot(x, [r[f"c{context}_t{target:g}"][0] for r in rows], marker="o", label=f"mean action, {target:g}")
        ax.plot(x, [r[f"c{context}_stochastic"][0] for r in rows], "--", marker="x",
                label=f"stochastic, {args.stochastic_target:g}")  # fmt: skip
        for key in sorted(k for k in rows[-1] if k.startswith("bc_b")):
            ax.plot(x, [r[key][0] if key in r else np.nan for r in rows], ":", marker=".", label=f"BC {key[3:]}")
        ax.set_title(f"context {context}")
        ax.set_xlabel("pretraining updates")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("D4RL normalised score (10 episodes)")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.suptitle(f"{args.env_id}: pretraining curve ({args.pretrain_flags})", fontsize=8)
    fig.tight_layout()
    fig.savefig(args.plot, dpi=100)
    print(f"wrote {args.plot}")


def table(args: Args, rows: list[dict]) -> str:
    """One row per checkpoint: mean-action scores per (context, target), stochastic scores, entropies, BC."""
    cols = [f"c{c}_t{t:g}" for c in args.contexts for t in args.targets]
    bc = sorted(k for k in rows[-1] if k.startswith("bc_b"))
    head = ["updates", *[f"ctx {c}, {t:g}" for c in args.contexts for t in args.targets],
            *[f"ctx {c} stoch." for c in args.contexts], *[f"H rollout ctx {c}" for c in args.contexts],
            "H data", "action MSE", *[f"BC batch {k[4:]}" for k in bc], "BC MSE"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r["updates"]), *[f"{r[k][0]:.1f} ± {r[k][1]:.1f}" for k in cols],
                 *[f"{r[f'c{c}_stochastic'][0]:.1f}" for c in args.contexts],
                 *[f"{r[f'c{c}_rollout_entropy']:.2f}" for c in args.contexts], f"{r['data_entropy']:.2f}",
                 f"{r['action_mse']:.3f}", *[f"{r[k][0]:.1f} ± {r[k][1]:.1f}" if k in r else "-" for k in bc],
                 "/".join(f"{r[k][2]:.3f}" for k in bc if k in r)]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def read_rows(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


if __name__ == "__main__":
    args = tyro.cli(Args)
    curve_path = os.path.join(args.run_dir, "curve.jsonl")
    rows = read_rows(curve_path)
    if args.plot or args.table:
        if not rows:
            sys.exit(f"error: no rows in {curve_path}")
        if args.plot:
            plot(args, rows)
        if args.table:
            print(table(args, rows))
        sys.exit(0)
    os.makedirs(args.run_dir, exist_ok=True)
    trajectories, _ = load_trajectories(args.env_id, args.dataset_path, False, args.generated_steps, args.seed)
    done = {r["updates"] for r in rows}
    targets = list(range(args.every, args.max_updates + 1, args.every))
    training = None  # (updates, process) of the chunk being trained

    def start_chunk(updates: int):
        log = open(os.path.join(args.run_dir, f"pretrain_{updates}.log"), "w")
        return updates, subprocess.Popen(
            pretrain_command(args, updates), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT
        )

    def finish_chunk(chunk) -> str:
        updates, process = chunk
        if process.wait() != 0:
            sys.exit(f"error: pretraining to {updates} updates failed (see {args.run_dir}/pretrain_{updates}.log)")
        copy = os.path.join(args.run_dir, f"ckpt_{updates}.pt")
        shutil.copyfile(os.path.join(args.run_dir, "pretrain", "checkpoint.pt"), copy)
        return copy

    for i, updates in enumerate(targets):
        if updates in done:
            continue
        copy = os.path.join(args.run_dir, f"ckpt_{updates}.pt")
        if not os.path.exists(copy):  # train it (unless the previous iteration started it)
            if training is None or training[0] != updates:
                training = start_chunk(updates)
            copy = finish_chunk(training)
            training = None
        if i + 1 < len(targets) and not is_flat(rows, args):  # the next chunk trains while this one is scored
            training = start_chunk(targets[i + 1]) if not os.path.exists(
                os.path.join(args.run_dir, f"ckpt_{targets[i + 1]}.pt")) else None  # fmt: skip
        row = score_checkpoint(args, copy, updates, trajectories)
        for batch_size in args.bc_batch_sizes:
            bc = run_bc(args, updates, batch_size)
            row[f"bc_b{batch_size}"] = [bc["normalized_score"], bc["normalized_score_std"], bc["action_mse"]]
        rows.append(row)
        with open(curve_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        summary = "  ".join(f"c{c}: " + "/".join(f"{row[f'c{c}_t{t:g}'][0]:.1f}" for t in args.targets)
                            + f" (stoch {row[f'c{c}_stochastic'][0]:.1f})" for c in args.contexts)  # fmt: skip
        print(f"{time.strftime('%H:%M:%S')} updates {updates}: {summary}  entropy data {row['data_entropy']:.2f}  "
              + "  ".join(f"BC{b} {row[f'bc_b{b}'][0]:.1f}" for b in args.bc_batch_sizes), flush=True)  # fmt: skip
        if is_flat(rows, args):
            print(
                f"flat: no context rose by more than {args.flat_tolerance} over the last {args.flat_window} checkpoints"
            )
            break
    if training is not None:  # a chunk started before the curve turned flat: let it finish (it is resumable anyway)
        finish_chunk(training)
