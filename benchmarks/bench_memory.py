"""Does a long GRPO-DT run's memory stay flat? RSS of a tiny grpo_dt.py run, every 25 iterations.

Runs grpo_dt.py as a subprocess on a tiny untrained Hopper DT (the test suite's checkpoint: width 16,
one layer) with the test suite's tiny flags and 10 evaluation episodes, reads its VmRSS from /proc
every few milliseconds and records it when a row lands in metrics.jsonl; prints it every 25
iterations and the least-squares growth per iteration over the last 200. Not a timed test.

    python benchmarks/bench_memory.py                          # 300 iterations, RSS every 25
    python benchmarks/bench_memory.py --iterations 150 --env MALLOC_ARENA_MAX=2 --extra='--eval-episodes 2'

The cause of the growth it watches (fixed in common/state.py, ``_EnvGroup.close``): every evaluation
and full rollout builds a BatchEnv and closes it, and each closed MuJoCo env (~1 MiB resident for
Hopper, mostly MjData's arena, native memory that tracemalloc and a count of tensors do not see) sat
in a reference cycle (the env cached an access object that pointed back at its outer wrapper). It
was freed only by the cycle collector; one that had reached the oldest generation waited for a
full collection, which a run holding ~320k tracked objects gets rarely (none in 120 measured iterations).
Measured on 2 busy CPU cores (--torch-threads 1; figures in MiB):

- before, in-process run (runpy, a probe thread), these flags: RSS 472, 484, 494, ... 599 at
  iterations 1, 2, 3, ... 18 (+7.5 per iteration); live HopperEnv objects 38 -> 146 (+11, the 10
  evaluation envs and the full rollout's, on most iterations), no full collection;
- before, this benchmark (common/state.py of a267163): 437 at 0, 519 at 25, 520 at 100 ... 300
  (2 KiB per iteration over the last 200): the same cycles, mostly collected young in this process;
  whether one is depends on where the collections fall, so before the fix a run plateaus or grows;
- after, the same tree + the fix: 437 at 0, 471 at 25, 492 at 100, 504 at 200, 511 at 300 (75 KiB
  per iteration over the last 200), bitwise the same metrics.jsonl as before (time/* aside);
  after, with BatchEnv's batched numpy step (38af56c) as on main now: 438 at 0, 464 at 25, 468 at
  100, 472 at 200, 478 at 300 (61 KiB per iteration over the last 200, not traced further);
- building and closing BatchEnv("hopper-random-v2", 10) 300 times: RSS +172 before; with
  MALLOC_ARENA_MAX=1 still +147 (not arena fragmentation); with gc.collect() every round +20;
  malloc_trim(0) every 30 rounds +5 (the freed envs' pages are what stays resident).
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from common.checkpoint import save_checkpoint  # noqa: E402
from common.model import DecisionTransformer, DTConfig  # noqa: E402

GRPO_FLAGS = ["--env-id", "hopper-random-v2", "--n-traj-sample", "2", "--n-reset-points", "2", "--group-size", "4",
              "--l-eval", "10", "--n-batch", "8", "--n-updates", "2", "--no-cuda"]  # fmt: skip
"""The test suite's tiny grpo_dt flags with the default 10 evaluation episodes (10 environments built per iteration)."""


@dataclass
class Args:
    iterations: int = 300
    """GRPO-DT iterations"""
    every: int = 25
    """print the RSS every this many iterations"""
    tail: int = 200
    """the growth per iteration is fitted over the last this many iterations"""
    seed: int = 1
    """seed of the run"""
    torch_threads: int = 1
    """OMP_NUM_THREADS of the run (0: torch's default); 2 threads were several times slower on a busy 2-core machine"""
    env: list[str] = field(default_factory=list)
    """extra environment variables of the run, NAME=VALUE (e.g. MALLOC_ARENA_MAX=2)"""
    extra: str = ""
    """extra grpo_dt.py flags in one string, e.g. --extra='--eval-episodes 2' (later flags win)"""


def tiny_checkpoint(path: str) -> None:
    """The test suite's tiny untrained Hopper DT, saved as pretrain_dt.py saves it."""
    torch.manual_seed(0)
    cfg = DTConfig(11, 3, hidden_size=16, n_layer=1, n_head=1, dropout=0.1, max_length=5, init_temperature=0.1)
    save_checkpoint(path, DecisionTransformer(cfg), state_mean=np.zeros(11, np.float32),
                    state_std=np.ones(11, np.float32), rtg_scale=1e-3, eval_rtg=3600, eval_context=1,
                    dataset="hopper-random-v2", dataset_source="generated", finished=True)  # fmt: skip


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def main(args: Args) -> dict[int, float]:
    """Run, print RSS every ``args.every`` iterations and the fitted growth; returns {iteration: RSS MiB}."""
    with tempfile.TemporaryDirectory() as tmp:
        ckpt, run_dir = os.path.join(tmp, "pre.pt"), os.path.join(tmp, "run")
        tiny_checkpoint(ckpt)
        cmd = [sys.executable, os.path.join(ROOT, "grpo_dt.py"), *GRPO_FLAGS, "--pretrained-path", ckpt,
               "--iterations", str(args.iterations), "--seed", str(args.seed), "--run-dir", run_dir,
               *shlex.split(args.extra)]  # fmt: skip
        env = dict(os.environ, **({"OMP_NUM_THREADS": str(args.torch_threads)} if args.torch_threads else {}))
        env.update(kv.split("=", 1) for kv in args.env)
        metrics = os.path.join(run_dir, "metrics.jsonl")
        rss: dict[int, float] = {}
        started = time.time()
        with open(os.path.join(tmp, "log"), "w") as log:
            proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
            seen = 0
            while proc.poll() is None:
                try:
                    now = rss_mib(proc.pid)
                    rows = sum(1 for _ in open(metrics)) if os.path.exists(metrics) else 0
                except (OSError, RuntimeError):  # the process just ended
                    break
                if rows > seen:  # rows 0..rows-1 are iterations 0..rows-1; this RSS is after the newest
                    seen = rows
                    rss[rows - 1] = now
                    if (rows - 1) % args.every == 0:
                        elapsed = time.time() - started
                        print(f"iteration {rows - 1:4d}  RSS {now:7.1f} MiB  ({elapsed:6.0f} s)", flush=True)
                time.sleep(0.005)
            proc.wait()
        if proc.returncode != 0:
            sys.exit(f"error: grpo_dt.py exited {proc.returncode}:\n" + open(os.path.join(tmp, "log")).read()[-3000:])
    its = np.array([i for i in sorted(rss) if i > args.iterations - args.tail])
    slope = np.polyfit(its, [rss[i] for i in its], 1)[0] if len(its) > 1 else float("nan")
    print(f"growth over the last {len(its)} iterations: {slope * 1024:.1f} KiB per iteration "
          f"(RSS {rss[its[0]]:.1f} -> {rss[its[-1]]:.1f} MiB)")  # fmt: skip
    return rss


if __name__ == "__main__":
    main(tyro.cli(Args))
