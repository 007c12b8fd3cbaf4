"""How fast is a batch of K-step segments? The 20 ms budget of ``SegmentBatcher.sample`` (pretraining's data path).

Pretraining draws one batch of 256 segments of 20 steps per update; at the paper's model size an update costs
seconds, so the batch must cost a small fraction of it. The budget is 20 ms per batch on 2 CPU cores (measured
when the budget was set: about 0.5 ms). This was a timed unit test in tests/test_datasets.py; timings belong
here, where a slow machine or a busy CI runner cannot fail the suite.

    python benchmarks/bench_segment_batches.py                   # 5000 generated Hopper steps, 256 x 20
    python benchmarks/bench_segment_batches.py --batch-size 512 --context 5 --repeats 100
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common.datasets import SegmentBatcher, load_trajectories, state_mean_std  # noqa: E402

BUDGET_SECONDS = 0.02  # per batch of 256 x 20 (see the docstring)


@dataclass
class Args:
    env_id: str = "hopper-random-v2"
    """dataset name (a *-random-* name gets a generated stand-in)"""
    generated_steps: int = 5000
    """size of the generated stand-in"""
    batch_size: int = 256
    """segments per batch"""
    context: int = 20
    """segment length K"""
    repeats: int = 20
    """batches timed (after one warm-up batch)"""
    seed: int = 0
    """seed of the data and of the sampling"""


def main(args: Args) -> float:
    with tempfile.TemporaryDirectory() as cache:
        trajectories, _ = load_trajectories(args.env_id, generated_steps=args.generated_steps, seed=args.seed,
                                            cache_dir=cache)  # fmt: skip
    mean, std = state_mean_std(trajectories)
    batcher = SegmentBatcher(trajectories, args.context, rtg_scale=1e-3, state_mean=mean, state_std=std)
    rng = np.random.default_rng(args.seed)
    batcher.sample(args.batch_size, rng)  # warm-up
    started = time.perf_counter()
    for _ in range(args.repeats):
        batcher.sample(args.batch_size, rng)
    per_batch = (time.perf_counter() - started) / args.repeats
    verdict = "within" if per_batch < BUDGET_SECONDS else "OVER"
    print(f"{args.batch_size} x {args.context} segments: {per_batch * 1e3:.2f} ms per batch "
          f"({verdict} the {BUDGET_SECONDS * 1e3:.0f} ms budget), {args.repeats} batches")  # fmt: skip
    return per_batch


if __name__ == "__main__":
    main(tyro.cli(Args))
