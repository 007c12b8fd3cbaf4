"""How fast does ``common.state.BatchEnv`` step? Env steps/s of the batched step vs gymnasium's own, side by side.

For N environments of one dataset and T steps, every mode below steps the same envs with the same
actions (a cheap controller, no policy network, so the figures are the environment's cost alone):

  gym        BatchEnv with gymnasium's per-environment ``env.step`` (the path before the batched step;
             Adroit and AntMaze still take it), on 1 and on 2 threads;
  batched    BatchEnv's batched step (physics per env, obs / reward / flags for the batch in numpy),
             with 1 and with 2 physics threads;
  workers    the batched step inside 2 worker processes (``num_workers=2``), 1 thread each;
  mj_step    the floor: ``ctrl = action; mj_step(nstep=frame_skip)`` per MjData, nothing else,
             on 1 and on 2 threads (plus mujoco.batch.Batch's C threads, where available).

Environments that end are restored at once from the start snapshots, so N stay alive (a restore
counts in the mode's time; the floor restores too). Two regimes:

  random     full-scale uniform random actions from reset states: Hopper falls within ~20-60 steps;
  upright    Hopper / Walker2d: a PD controller that holds the joints at zero (plus noise) from
             reset states (or from states of ``--dataset-file``): long-lived episodes, the regime of a
             trained policy whose episodes last.

Each mode runs ``--repeats`` times, interleaved with the others; the table gives the median and the
range of env steps/s, and the median CPU time per env step of this process (all its threads; not
the workers'), which other jobs on the machine disturb less than wall time. On a shared machine,
compare only figures of one run.

    python benchmarks/bench_batch_env.py                                   # Hopper, 256 and 512 envs
    python benchmarks/bench_batch_env.py --env-id ant-random-v2 --n-envs 256 --steps 100
"""

from __future__ import annotations

import itertools
import os
import sys
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Optional

import mujoco
import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    from common.envs import get_spec, make_env  # noqa: E402
    from common.state import BatchEnv, get_snapshot, restore  # noqa: E402


@dataclass
class Args:
    env_id: str = "hopper-random-v2"
    """dataset name (selects the environment)"""
    n_envs: list[int] = field(default_factory=lambda: [256, 512])
    """batch sizes to measure"""
    steps: int = 100
    """steps per measurement"""
    repeats: int = 3
    """measurements per mode, interleaved"""
    regimes: list[str] = field(default_factory=lambda: ["random", "upright"])
    """random: uniform actions; upright: the PD controller (Hopper / Walker2d only)"""
    dataset_file: Optional[str] = None
    """HDF5 with infos/qpos, infos/qvel (e.g. ../shared/data/hopper_sac_low-v5.hdf5): start states for the
    upright regime (Hopper); None: reset states. The PD controller keeps reset states up for hundreds of
    steps; from a SAC policy's mid-hop states it falls within tens, so those runs are restore-heavy."""
    seed: int = 0


PD_SLICES = {"hopper": (slice(2, 5), slice(8, 11)), "walker2d": (slice(2, 8), slice(11, 17))}
"""Observation slices of the joint angles and joint velocities (as tests/test_state.py)."""
PD_KP, PD_KD, PD_NOISE = 1.0, 0.1, 0.1


def actions_for(regime, family, obs, rng, act_dim):
    """Actions [N, act_dim]: uniform noise, or PD to zero joint angles plus noise."""
    noise = rng.uniform(-1.0, 1.0, (len(obs), act_dim))
    if regime == "random":
        return noise
    q, qd = PD_SLICES[family]
    return np.clip(-PD_KP * obs[:, q] - PD_KD * obs[:, qd] + PD_NOISE * noise, -1.0, 1.0)


def start_snapshots(name, regime, n, args):
    """n start snapshots: reset states (seeds), or states from the dataset file."""
    env = make_env(name)
    snaps = []
    states = None
    if regime == "upright" and args.dataset_file and get_spec(name).family == "hopper":
        import h5py

        with h5py.File(args.dataset_file, "r") as f:
            rows = np.random.default_rng(args.seed).choice(len(f["infos/qpos"]), n, replace=False)
            rows.sort()
            states = (f["infos/qpos"][rows], f["infos/qvel"][rows])
    for i in range(n):
        env.reset(seed=args.seed + i)
        if states is not None:
            env.unwrapped.set_state(states[0][i], states[1][i])
        snaps.append(get_snapshot(env))
    env.close()
    return snaps


def run_batch(envs, snaps, regime, family, steps, seed):
    """T steps of a BatchEnv, restoring ended envs; returns (env steps, seconds, episodes ended)."""
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    obs = envs.restore(np.arange(envs.n), snaps)
    n_steps = ended = 0
    for _ in range(steps):
        a = actions_for(regime, family, obs, rng, envs.act_dim)
        n_steps += int(envs.alive.sum())
        step_obs, _, terminated, truncated = envs.step(a)
        done = np.flatnonzero(terminated | truncated)
        obs = np.where((terminated | truncated)[:, None], obs, step_obs)
        if done.size:
            ended += done.size
            obs[done] = envs.restore(done, [snaps[i] for i in done])
    return n_steps, time.perf_counter() - t0, ended


class Floor:
    """ctrl = action and mj_step per MjData, on k threads: what stepping MuJoCo alone costs here."""

    def __init__(self, name, n, threads):
        self.envs = [make_env(name) for _ in range(n)]
        self.models = [e.unwrapped.model for e in self.envs]
        self.datas = [e.unwrapped.data for e in self.envs]
        self.nstep = self.envs[0].unwrapped.frame_skip
        self.threads = threads
        self.pool = ThreadPoolExecutor(threads - 1) if threads > 1 else None

    def run(self, snaps, regime, family, steps, seed, obs_dim, act_dim):
        rng = np.random.default_rng(seed)
        t0 = time.perf_counter()
        obs = np.stack([restore(e, s) for e, s in zip(self.envs, snaps)])
        n = len(self.envs)

        def chunk(a, lo, hi):
            for i in range(lo, hi):
                self.datas[i].ctrl[:] = a[i]
                mujoco.mj_step(self.models[i], self.datas[i], nstep=self.nstep)

        for _ in range(steps):
            a = actions_for(regime, family, obs, rng, act_dim)
            bounds = np.linspace(0, n, self.threads + 1).round().astype(int)
            futures = [self.pool.submit(chunk, a, lo, hi) for lo, hi in itertools.pairwise(bounds[1:])]
            chunk(a, bounds[0], bounds[1])
            for f in futures:
                f.result()
            # the controller needs an observation; the cheapest stand-in: qpos and qvel as they are
            obs = np.stack([np.concatenate((d.qpos[1:], d.qvel)) for d in self.datas])[:, :obs_dim]
        return n * steps, time.perf_counter() - t0, 0

    def close(self):
        if self.pool is not None:
            self.pool.shutdown()
        for e in self.envs:
            e.close()


def main(args: Args):
    spec = get_spec(args.env_id)
    family = spec.family
    print(f"{args.env_id}: {args.steps} steps, {args.repeats} interleaved repeats, cpus {os.cpu_count()}, "
          f"load average {os.getloadavg()[0]:.1f} at start")  # fmt: skip
    for regime in args.regimes:
        if regime == "upright" and family not in PD_SLICES:
            continue
        for n in args.n_envs:
            snaps = start_snapshots(args.env_id, regime, n, args)
            gym_envs = BatchEnv(args.env_id, n)
            gym_envs._group.rule = None  # gymnasium's per-environment step: the path before the batched one
            gym_threads = BatchEnv(args.env_id, n, num_threads=2)
            gym_threads._group.rule = None
            modes = {
                "gym": gym_envs,
                "gym, 2 threads": gym_threads,
                "batched, 1 thread": BatchEnv(args.env_id, n, num_threads=1),
                "batched, 2 threads": BatchEnv(args.env_id, n, num_threads=2),
                "batched, 2 workers": BatchEnv(args.env_id, n, num_workers=2),
                "mj_step floor, 1 thread": Floor(args.env_id, n, 1),
                "mj_step floor, 2 threads": Floor(args.env_id, n, 2),
            }
            rates = {k: [] for k in modes}
            cpu_us = {k: [] for k in modes}
            ended = {}
            for rep in range(args.repeats):
                for k, m in modes.items():
                    c0 = time.process_time()  # this process's CPU, all its threads (not the workers')
                    if isinstance(m, Floor):
                        s, t, e = m.run(snaps, regime, family, args.steps, args.seed + rep, spec.obs_dim, spec.act_dim)
                    else:
                        s, t, e = run_batch(m, snaps, regime, family, args.steps, args.seed + rep)
                    rates[k].append(s / t)
                    cpu_us[k].append(1e6 * (time.process_time() - c0) / s)
                    ended[k] = e
            print(f"\n{regime}, {n} envs (episodes ended per run: {ended['gym']}; load average "
                  f"{os.getloadavg()[0]:.1f})")  # fmt: skip
            print(f"  {'mode':28s} {'env steps/s (median)':>22s} {'range':>18s} {'vs gym':>8s} {'CPU us/step':>12s}")
            base = float(np.median(rates["gym"]))
            for k, r in rates.items():
                med = float(np.median(r))
                cpu = "" if "workers" in k else f"{np.median(cpu_us[k]):12.1f}"
                print(f"  {k:28s} {med:22.0f} {min(r):8.0f}-{max(r):<9.0f} {med / base:7.2f}x {cpu}")
            for m in modes.values():
                m.close()


if __name__ == "__main__":
    main(tyro.cli(Args))
