"""Learning curves from one or more run directories: D4RL normalised score vs iteration and vs env steps.

Every finetuning script writes ``<run_dir>/metrics.jsonl`` with one JSON row per iteration holding
``iteration``, ``env_steps`` and ``eval/normalized_score``. Runs that differ only in their seed
(``..._1``, ``..._2``) can be passed together; each is drawn as its own line.

    python plot_curves.py runs/hopper-random-v2__grpo_dt__1 runs/hopper-random-v2__ppo_dt__1 --out curves.png
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass

import matplotlib
import tyro

matplotlib.use("Agg")  # files only, no display needed
import matplotlib.pyplot as plt  # noqa: E402


@dataclass
class Args:
    run_dirs: tyro.conf.Positional[tuple[str, ...]]
    """run directories (each holds a metrics.jsonl)"""
    out: str = "curves.png"
    """the PNG to write"""
    metric: str = "eval/normalized_score"
    """the metric on the y axis"""
    title: str = ""
    """figure title (default: the dataset names)"""


def read_curve(run_dir: str, metric: str) -> dict[str, list[float]]:
    """Rows of metrics.jsonl that carry ``metric``: {'iteration': [...], 'env_steps': [...], 'y': [...]}."""
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} does not exist (is {run_dir} a run directory?)")
    xs, steps, ys = [], [], []
    with open(path) as f:
        for line in f:
            row = json.loads(line)
            if metric in row:
                xs.append(row.get("iteration", row.get("update")))
                steps.append(row.get("env_steps", float("nan")))
                ys.append(row[metric])
    return {"iteration": xs, "env_steps": steps, "y": ys}


def plot(run_dirs, out: str, metric: str = "eval/normalized_score", title: str = "") -> None:
    fig, (ax_it, ax_steps) = plt.subplots(1, 2, figsize=(11, 4))
    for run_dir in run_dirs:
        curve = read_curve(run_dir, metric)
        label = os.path.basename(os.path.normpath(run_dir))
        ax_it.plot(curve["iteration"], curve["y"], marker=".", label=label)
        ax_steps.plot(curve["env_steps"], curve["y"], marker=".", label=label)
    ax_it.set_xlabel("iteration")
    ax_steps.set_xlabel("environment steps")
    for ax in (ax_it, ax_steps):
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
    ax_it.legend(fontsize=7)
    fig.suptitle(title or ", ".join(sorted({os.path.basename(os.path.normpath(d)).split("__")[0] for d in run_dirs})))
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    args = tyro.cli(Args)
    try:
        plot(args.run_dirs, args.out, args.metric, args.title)
    except FileNotFoundError as e:
        sys.exit(f"error: {e}")
    print(f"wrote {args.out}")
