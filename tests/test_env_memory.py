"""A closed BatchEnv is freed by reference counting, so evaluations that build environments every iteration stay flat.

Every script builds a BatchEnv for each evaluation and each full rollout and closes it. A reference
cycle through an environment (it once cached an access object that pointed back at its outer
wrapper) kept each closed environment, with its MjModel and MjData (about 1 MiB resident for
Hopper), alive until Python's next full collection, and a run holding a large replay has few of
those: a grpo_dt run's RSS grew with the iterations (benchmarks/bench_memory.py). The tests switch
the cycle collector off, the regime of such a run, so they need nothing to happen by chance.
"""

import gc
import warnings
import weakref

import numpy as np
import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from common.state import BatchEnv

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # AntMaze-v4 "out of date"

N_ENVS = 10  # an evaluation's episodes (the scripts' default)
ROUNDS = 15  # evaluations; with the cycle RSS grew ~10 MiB per round (150 MiB), without it < 10 MiB in all
RSS_BOUND_MIB = 50.0


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def use_and_close(name: str, n: int, seed: int) -> list:
    """Build, reset, step, snapshot and close a BatchEnv; weak references to its environments."""
    envs = BatchEnv(name, n)
    envs.reset(seed)
    envs.step(np.zeros((n, envs.act_dim)))
    envs.snapshots()
    refs = [weakref.ref(e) for e in envs._group.envs] + [weakref.ref(e.unwrapped) for e in envs._group.envs]
    envs.close()
    return refs


@pytest.mark.parametrize("name", ["hopper-random-v2", "ant-random-v2", "door-human-v1", "antmaze-umaze-v2"])
def test_a_closed_batch_env_is_freed_without_the_cycle_collector(name):
    gc.collect()
    gc.disable()
    try:
        refs = use_and_close(name, 2, seed=0)
        alive = sum(r() is not None for r in refs)
    finally:
        gc.enable()
    assert alive == 0, f"{alive} of {len(refs)} environments / wrappers of a closed BatchEnv are still alive"


def test_building_and_closing_evaluation_envs_does_not_grow_rss():
    use_and_close("hopper-random-v2", N_ENVS, seed=0)  # warm-up: imports, first allocations
    gc.collect()
    gc.disable()
    try:
        before = rss_mib()
        for i in range(ROUNDS):
            use_and_close("hopper-random-v2", N_ENVS, seed=i)
        growth = rss_mib() - before
    finally:
        gc.enable()
    assert growth < RSS_BOUND_MIB, f"RSS grew {growth:.1f} MiB over {ROUNDS} rounds of {N_ENVS} environments"
