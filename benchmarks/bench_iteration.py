"""One GRPO-DT iteration at the hopper preset with a trained policy, by phase, against its floors.

A randomly initialised policy falls within tens of steps, so it never shows the regime a study runs
in: a policy whose episodes last, where one iteration's 512 sub-trajectories of L_traj + L_eval =
15 + 400 steps make up to 212k env steps. This benchmark takes trained checkpoints and reports, in
one run:

  1. one GRPO-DT iteration at the hopper preset (16 x 4 x 8 = 512 sub-trajectories, L_traj 15,
     L_eval 400, n_batch 256, 8 updates, c_online 1), split by phase: full rollouts, reset-point
     choice, sub-trajectory generation, old log-probs, updates, evaluation; each with the env steps
     it made and the time spent inside the environments;
  2. the sub-trajectory phase against a gymnasium ``SyncVectorEnv`` loop of 512 environments with
     the same policy (one batched forward per step, autoreset) for the same number of env steps;
  3. floors: raw ``mujoco.mj_step`` for the same env steps (the recorded number of live environments
     per step, on 1 and on 2 threads), the policy forward alone for the same batch sizes, one
     update's forward + backward alone, and the evaluation's env steps + forwards alone;
  4. the same phases for the paper-size model (512 x 4, 4 heads), on the same trajectories: the
     phases that do not depend on the model's actions (reset choice, old log-probs, updates) are
     measured with a paper-size model; the rollout phases are the small run's measured env time
     plus the paper-size forward at the recorded batch sizes (an estimate, marked so);
  5. one PPO-DT iteration, one ODT+TD3 iteration and pretraining's updates/s (the scripts themselves,
     run as subprocesses, their own time/* metrics).

With ``--baseline-root`` (a git worktree of an earlier commit) the same benchmark also runs on that
tree's code, first, and a before/after markdown table is printed, ready for docs/grpo_dt.md.

The checkpoints (outside the repo; see docs/grpo_dt.md "Speed" for the ones the table used):

    python pretrain_dt.py --env-id hopper-medium-v2 --dataset-path ../shared/data/hopper_sac_low-v5.hdf5 \\
        --hidden-size 128 --n-layer 3 --n-head 1 --batch-size 64 --num-updates 300 --learning-rate 1e-3 \\
        --warmup-steps 30 --eval-every 300 --no-cuda --run-dir ../bench_ckpts/pre_sac_128x3_300
    python grpo_dt.py --env-id hopper-medium-v2 --pretrained-path ../bench_ckpts/pre_sac_128x3_300/checkpoint.pt \\
        --iterations 15 --save-every 1 --no-cuda --run-dir ../bench_ckpts/grpo_sac_128x3   # the preset, unchanged
    cp ../bench_ckpts/grpo_sac_128x3/checkpoint.pt ../bench_ckpts/grpo_sac_128x3_it15.pt   # fixed while measuring

    git worktree add ../ref-a267163 a267163          # the code before the speed work
    python benchmarks/bench_iteration.py --grpo-checkpoint ../bench_ckpts/grpo_sac_128x3_it15.pt \\
        --pretrained-checkpoint ../bench_ckpts/pre_sac_128x3_300/checkpoint.pt \\
        --dataset-path ../shared/data/hopper_sac_low-v5.hdf5 --baseline-root ../ref-a267163
"""

from __future__ import annotations

import copy
import inspect
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Optional

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CALLER_ENV = dict(os.environ)
ODT_TD3_ACTOR_STEPS = 300  # Yan et al.'s actor updates per iteration (odt_td3.py's default)
"""The environment this benchmark was started with: the baseline child and the scripts get it unchanged."""


def code_root_from_argv(argv: list[str]) -> str:
    for i, a in enumerate(argv):
        if a.startswith("--code-root="):
            return os.path.abspath(a.split("=", 1)[1])
        if a == "--code-root" and i + 1 < len(argv):
            return os.path.abspath(argv[i + 1])
    return HERE


# The tree under test decides libgomp's wait policy the way its scripts do (grpo_dt.py sets
# OMP_WAIT_POLICY=PASSIVE before importing torch, unless the environment has one). This process imports that
# tree's functions after its own `import torch`, so it applies the same rule first, before torch loads libgomp.
with open(os.path.join(code_root_from_argv(sys.argv), "grpo_dt.py")) as _f:
    if 'os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")' in _f.read():
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402


@dataclass
class Args:
    grpo_checkpoint: str
    """a GRPO-DT checkpoint (run_dir/checkpoint.pt) whose episodes last: the policy of every phase"""
    pretrained_checkpoint: Optional[str] = None
    """a pretrain_dt.py checkpoint for the PPO-DT iteration (default: --grpo-checkpoint)"""
    dataset_path: Optional[str] = None
    """the D4RL-format file for pretraining's updates/s and ODT+TD3 (skipped without it)"""
    env_id: str = "hopper-medium-v2"
    """dataset name: the preset and the environment"""
    code_root: Optional[str] = None
    """import grpo_dt and common from this tree instead of this file's (the 'before' side)"""
    baseline_root: Optional[str] = None
    """also run this benchmark on that tree's code first, and print a before/after table"""
    env_threads: int = 2
    """physics threads of the sub-trajectory environments, where the tree's BatchEnv has them"""
    num_workers: int = 0
    """worker processes of the sub-trajectory environments"""
    n_replay: int = 8
    """full trajectories in the replay the reset points are chosen from (collected first, untimed)"""
    update_reps: int = 3
    """forward + backward repetitions of the update floor"""
    paper_size: bool = True
    """also the paper-size model's phases (512 x 4, 4 heads)"""
    paper_update_reps: int = 1
    """updates timed with the paper-size model (the phase is scaled to n_updates)"""
    sync_vector_env: bool = True
    """the gymnasium SyncVectorEnv comparison"""
    other_scripts: bool = True
    """PPO-DT, ODT+TD3 and pretraining, as subprocesses"""
    odt_td3_actor_steps: int = 30
    """actor updates of the measured ODT+TD3 iteration (published: 300, with 2 critic updates each); the update phase
    is linear in them, so it is reported scaled to 300 too (the full 300 cost 6.3 min per tree: the benchmark's
    10-minute budget)"""
    torch_threads: Optional[int] = None
    """torch intra-op threads (default: torch's, the number of cores)"""
    seed: int = 0
    """seed of the replay, reset points and evaluation"""
    json_out: Optional[str] = None
    """write the results here as JSON"""


class Counted:
    """A BatchEnv that records the live environments of every step and the time spent inside it."""

    def __init__(self, envs):
        self.envs, self.sizes, self.env_time = envs, [], 0.0

    def __getattr__(self, name):
        return getattr(self.envs, name)

    def _timed(self, fn, *a):
        t0 = time.perf_counter()
        out = fn(*a)
        self.env_time += time.perf_counter() - t0
        return out

    def reset(self, *a):
        return self._timed(self.envs.reset, *a)

    def restore(self, *a):
        return self._timed(self.envs.restore, *a)

    def snapshots(self, *a):
        return self._timed(self.envs.snapshots, *a)

    def step(self, actions):
        self.sizes.append(int(self.envs.alive.sum()))
        return self._timed(self.envs.step, actions)


class Recorder:
    """Replaces BatchEnv in grpo_dt and in the common modules that make its environments (common.episodes, where a
    tree has it) while a phase runs, so the phase's own environments are counted too."""

    def __init__(self, g, real):
        self.real, self.made = real, []
        self.modules = [m for m in (g, sys.modules.get("common.episodes")) if getattr(m, "BatchEnv", None) is real]

    def __call__(self, *a, **k):
        env = Counted(self.real(*a, **k))
        self.made.append(env)
        return env

    def __enter__(self):
        self.made = []
        for m in self.modules:
            m.BatchEnv = self
        return self

    def __exit__(self, *exc):
        for m in self.modules:
            m.BatchEnv = self.real

    def sizes(self):
        return [s for e in self.made for s in e.sizes]

    def env_time(self):
        return sum(e.env_time for e in self.made)


def timed(fn, *a, **k):
    t0 = time.perf_counter()
    out = fn(*a, **k)
    elapsed = time.perf_counter() - t0
    print(f"  {getattr(fn, '__name__', 'phase')}: {elapsed:.2f}s", file=sys.stderr, flush=True)  # progress
    return out, elapsed


def make_batch_env(BatchEnv, env_id, n, num_workers, threads):
    kw = {"num_workers": num_workers}
    if "num_threads" in inspect.signature(BatchEnv.__init__).parameters:
        kw["num_threads"] = threads
    return BatchEnv(env_id, n, **kw), kw.get("num_threads", 1)


def prepared(g, model, gargs):
    """The main loop's setup of the policy: dropout 0, kappa_init, LAMB, Adam on kappa, pi_ref."""
    model = copy.deepcopy(model)
    model.set_dropout(0.0)
    with torch.no_grad():
        model.log_temperature.fill_(np.log(gargs.kappa_init))
    optimizer = sys.modules["common.model"].build_optimizer(model, gargs.learning_rate, gargs.weight_decay)
    kappa_optimizer = torch.optim.Adam([model.log_temperature], lr=gargs.kappa_lr)
    ref_model = copy.deepcopy(model).requires_grad_(False)
    return model, ref_model, optimizer, kappa_optimizer


def newest_step_forward(model, states, actions, rtg, timesteps, mask=None):
    """The prediction at the newest step without the tokens it cannot see: the newest action token is dropped
    and the last norm and head run on the newest state token only. Mathematically the same as
    ``model(...)[:, -1]``, but the matrix products have other shapes, so MKL may round them differently
    (measured: equal on most batch sizes, 1e-8 apart on some), which is why the scripts do not use it."""
    B, K, _ = states.shape
    tok_r, tok_s, tok_a = model.embed_tokens(states, actions, rtg, timesteps)
    x = torch.stack([tok_r, tok_s, tok_a], dim=2).reshape(B, 3 * K, -1)[:, :-1]  # [B, 3K - 1, d]
    x = model.embed_drop(model.embed_ln(x))
    for block in model.blocks:
        x = block(x, None)
    return model.policy_output(model.action_head(model.ln_f(x[:, -1])))


@torch.no_grad()
def forward_floor(model, sizes, state_dim, act_dim, context, grid=None, fn=None):
    """Seconds of the bare policy forward (one per step) for the recorded batch sizes.

    With ``grid``, the forward is timed at those sizes only and the rest interpolated linearly.
    """
    n = max(sizes) if sizes else 1
    g = torch.Generator().manual_seed(0)
    s, a = torch.randn(n, context, state_dim, generator=g), torch.randn(n, context, act_dim, generator=g)
    r, t = torch.randn(n, context, 1, generator=g), torch.zeros(n, context, dtype=torch.long)
    model.eval()
    fn = fn or model
    if grid is None:
        t0 = time.perf_counter()
        for b in sizes:
            fn(s[:b], a[:b], r[:b], t[:b], None)
        return time.perf_counter() - t0
    points = sorted({min(max(1, x), n) for x in grid} | {n})
    cost = []
    for b in points:
        model(s[:b], a[:b], r[:b], t[:b], None)  # warm-up
        t0 = time.perf_counter()
        model(s[:b], a[:b], r[:b], t[:b], None)
        cost.append(time.perf_counter() - t0)
    return float(np.interp(np.asarray(sizes, dtype=float), points, cost).sum())


def mj_step_floor(g, replay, env_id, sizes, threads, seed):
    """Raw mujoco.mj_step (frame_skip substeps) for the recorded live-environment counts, random actions.

    The MjData start from the replay's reset states, so the physics is Hopper's standing regime."""
    import mujoco

    from_envs = __import__("common.envs", fromlist=["make_env"]).make_env
    restore = __import__("common.state", fromlist=["restore"]).restore
    n = max(sizes) if sizes else 1
    snaps = [tr["snapshots"][h % tr["length"]] for h in range(n) for tr in replay[:1]]
    env = from_envs(env_id)
    datas = []
    for snap in snaps:
        restore(env, snap)
        datas.append(mujoco.MjData(env.unwrapped.model))
        mujoco.mj_copyData(datas[-1], env.unwrapped.model, env.unwrapped.data)
    model, frame_skip = env.unwrapped.model, env.unwrapped.frame_skip
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (n, model.nu))

    def run(ds):
        for k, d in enumerate(ds):
            d.ctrl[:] = actions[k]
            mujoco.mj_step(model, d, nstep=frame_skip)

    pool = ThreadPoolExecutor(threads) if threads > 1 else None
    t0 = time.perf_counter()
    for b in sizes:
        if pool is None:
            run(datas[:b])
        else:
            parts = [datas[i:b:threads] for i in range(threads)]
            list(pool.map(run, parts))
    elapsed = time.perf_counter() - t0
    if pool is not None:
        pool.shutdown()
    return elapsed


def sync_vector_env_loop(g, model, env_id, n_envs, total_steps, l_traj, g_online, context, mean, std, rtg_scale, seed):
    """gymnasium's SyncVectorEnv with the same batched policy: total_steps env steps, autoreset."""
    import gymnasium as gym

    make_env = __import__("common.envs", fromlist=["make_env"]).make_env
    envs = gym.vector.SyncVectorEnv([lambda: make_env(env_id) for _ in range(n_envs)])
    obs, _ = envs.reset(seed=seed)
    window = sys.modules["common.model"].ContextWindow(n_envs, context, obs.shape[1], envs.single_action_space.shape[0])
    rtg = np.full(n_envs, float(g_online))
    window.start(np.arange(n_envs), (obs - mean) / std, rtg * rtg_scale)
    steps, t, t0 = 0, 0, time.perf_counter()
    while steps < total_steps:  # sampled actions for the first l_traj steps, then the mean action, as ours
        action = window.act(model, deterministic=t >= l_traj)[0].numpy()
        window.push_action(np.arange(n_envs), action)
        obs, reward, term, trunc, _ = envs.step(action)  # autoreset: a finished env restarts at its next step
        steps, t = steps + n_envs, t + 1
        rtg -= reward
        window.push_step(np.arange(n_envs), (obs - mean) / std, rtg * rtg_scale)
    elapsed = time.perf_counter() - t0
    envs.close()
    return steps, elapsed


def grpo_phases(g, model, pre, args, paper_model=None):
    """One GRPO-DT iteration at the preset, phase by phase, with the policy ``model``."""
    gargs = g.resolve(g.Args(env_id=args.env_id))
    gargs.rtg_scale = float(pre["rtg_scale"])
    spec = sys.modules["common.envs"].get_spec(args.env_id)
    mean = np.asarray(pre["state_mean"], dtype=np.float32)
    std = np.asarray(pre["state_std"], dtype=np.float32)
    dev = "cpu"
    model, ref_model, optimizer, kappa_optimizer = prepared(g, model, gargs)
    model.eval()
    rng = np.random.default_rng(args.seed)
    real = sys.modules["common.state"].BatchEnv  # the tree's, whichever module of it constructs them
    rec = Recorder(g, real)
    out, info = {}, {}
    common = (gargs.g_online, gargs.c_online, mean, std, gargs.rtg_scale, dev)

    # the replay: n_replay full trajectories with the policy (setup, untimed)
    replay, _ = g.collect_full_trajectories(model, args.env_id, args.n_replay, 7_000 + args.seed, *common)
    info["replay_lengths"] = [t["length"] for t in replay]

    with rec:
        (new, _), t = timed(g.collect_full_trajectories, model, args.env_id, gargs.n_full, 9_000 + args.seed, *common)
    out["full_rollouts"] = {"s": t, "env_s": rec.env_time(), "env_steps": sum(rec.sizes()), "sizes": rec.sizes()}
    replay = (replay + new)[-gargs.replay_size :]

    points, t = timed(g.choose_reset_points, model, replay, gargs.n_traj_sample, gargs.n_reset_points, rng,
                      gargs.reset_sampling, dev)  # fmt: skip
    out["reset_points"] = {"s": t}

    n_sub = gargs.n_traj_sample * gargs.n_reset_points * gargs.group_size
    envs, threads = make_batch_env(real, args.env_id, n_sub, args.num_workers, args.env_threads)
    info["env_threads"] = threads
    counted = Counted(envs)
    (sub, steps), t = timed(g.generate_groups, model, counted, points, replay, gargs, mean, std, dev)
    envs.close()
    out["sub_trajectories"] = {"s": t, "env_s": counted.env_time, "env_steps": int(steps), "sizes": counted.sizes}

    def old_logp():
        chunks = g.records_to_entries(sub, dev, length=gargs.l_traj)
        g.store_old_log_probs(model, chunks)
        return chunks

    chunks, t = timed(old_logp)
    out["old_log_probs"] = {"s": t}
    adv, _ = g.group_advantages(sub["discounted"].reshape(-1, gargs.group_size), gargs.delta_r)
    chunks["advantage"] = torch.as_tensor(adv.reshape(-1), dtype=torch.float32)
    chunks["born"] = torch.ones(chunks["step_mask"].shape[0], dtype=torch.long)
    size = chunks["advantage"].shape[0]
    batches = [{k: v[torch.as_tensor(rng.choice(size, size=min(gargs.n_batch, size), replace=False))]
                for k, v in chunks.items()} for _ in range(gargs.n_updates)]  # fmt: skip
    target_entropy = -float(spec.act_dim)

    def updates(m, ref, opt, kopt, n):
        m.train()
        for b in batches[:n]:
            g.grpo_update_step(m, ref, opt, kopt, b, gargs, target_entropy, 1)
        m.eval()

    upd = prepared(g, model, gargs)
    _, t = timed(updates, *upd, gargs.n_updates)
    out["updates"] = {"s": t, "n": gargs.n_updates}

    with rec:
        (returns, eval_steps), t = timed(g.evaluate, model, args.env_id, gargs.eval_episodes, gargs.g_online,
                                         gargs.c_online, mean, std, gargs.rtg_scale, 10_000 + args.seed, dev,
                                         False)  # fmt: skip
    out["evaluation"] = {"s": t, "env_s": rec.env_time(), "env_steps": int(eval_steps), "sizes": rec.sizes()}
    info["eval_score"] = float(spec.normalized_score(returns).mean())
    info["eval_length"] = eval_steps / gargs.eval_episodes
    info["sub_env_steps"] = int(steps)
    info["full_length"] = float(np.mean([t["length"] for t in new]))

    # floors
    floors = {}
    sub_sizes = out["sub_trajectories"]["sizes"]
    floors["sub_forward"] = forward_floor(model, sub_sizes, spec.obs_dim, spec.act_dim, gargs.c_online)
    floors["sub_forward_newest"] = forward_floor(model, sub_sizes, spec.obs_dim, spec.act_dim, gargs.c_online,
                                                 fn=lambda *x: newest_step_forward(model, *x))  # fmt: skip
    floors["sub_mj_step_1"] = mj_step_floor(g, replay, args.env_id, sub_sizes, 1, args.seed)
    floors["sub_mj_step_2"] = mj_step_floor(g, replay, args.env_id, sub_sizes, 2, args.seed)
    ev_sizes = out["evaluation"]["sizes"]
    floors["eval_forward"] = forward_floor(model, ev_sizes, spec.obs_dim, spec.act_dim, gargs.c_online)
    floors["eval"] = floors["eval_forward"] + out["evaluation"]["env_s"]
    m, *_ = prepared(g, model, gargs)
    m.train()
    b = batches[0]
    mask = b["step_mask"].float()
    t0 = time.perf_counter()
    for _ in range(args.update_reps):
        m.zero_grad(set_to_none=True)
        logp = g.step_log_probs(m, b)[0]
        ((logp * mask).sum() / mask.sum()).backward()
    floors["update_fwd_bwd"] = (time.perf_counter() - t0) / args.update_reps
    floors["updates"] = floors["update_fwd_bwd"] * gargs.n_updates
    out["floors"] = floors

    if args.sync_vector_env:
        steps_sync, t = sync_vector_env_loop(g, model, args.env_id, n_sub, steps, gargs.l_traj, gargs.g_online,
                                             gargs.c_online, mean, std, gargs.rtg_scale, args.seed)  # fmt: skip
        out["sync_vector_env"] = {"s": t, "env_steps": steps_sync}

    if paper_model is not None:
        pm, pref, popt, pkopt = prepared(g, paper_model, gargs)
        pm.eval()
        paper = {}
        _, paper["reset_points"] = timed(g.choose_reset_points, pm, replay, gargs.n_traj_sample,
                                         gargs.n_reset_points, np.random.default_rng(args.seed),
                                         gargs.reset_sampling, dev)  # fmt: skip
        entries = g.records_to_entries(sub, dev, length=gargs.l_traj)
        _, paper["old_log_probs"] = timed(g.store_old_log_probs, pm, entries)
        n = min(args.paper_update_reps, gargs.n_updates)
        _, t = timed(updates, pm, pref, popt, pkopt, n)
        paper["updates"] = t * gargs.n_updates / n
        grid = [1, 2, 4, 8, 16, 32, 64, 128, 256, 512]
        small_fwd = {}
        for phase in ("full_rollouts", "sub_trajectories", "evaluation"):
            sizes = out[phase]["sizes"]
            pf = forward_floor(pm, sizes, spec.obs_dim, spec.act_dim, gargs.c_online, grid)
            small_fwd[phase] = forward_floor(model, sizes, spec.obs_dim, spec.act_dim, gargs.c_online, grid)
            # estimate: the small run's time with its forwards replaced by the paper-size model's
            paper[phase] = out[phase]["s"] - small_fwd[phase] + pf
        out["paper"] = paper
    for phase in ("full_rollouts", "sub_trajectories", "evaluation"):
        out[phase].pop("sizes")
    return out, info


def run_script(root, script, flags, tmp, name):
    """A script's own iteration, its metrics' time/* keys of the last row and its stdout."""
    run_dir = os.path.join(tmp, name)
    env = {**CALLER_ENV, "PUREDT_CACHE_DIR": os.path.join(tmp, "cache")}  # the script applies its own policy
    out = subprocess.run([sys.executable, os.path.join(root, script), *flags, "--run-dir", run_dir, "--no-cuda"],
                         capture_output=True, text=True, cwd=root, env=env)  # fmt: skip
    if out.returncode != 0:
        return {"error": (out.stderr or out.stdout).strip().splitlines()[-1:]}, out.stdout
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        rows = [json.loads(r) for r in f]
    return {k: v for k, v in rows[-1].items() if k.startswith("time/") or k in ("env_steps", "eval/length")}, out.stdout


def other_scripts(root, args):
    res = {}
    small = ["--hidden-size", "128", "--n-layer", "3", "--n-head", "1"]
    with tempfile.TemporaryDirectory() as tmp:
        pre = args.pretrained_checkpoint or args.grpo_checkpoint
        res["ppo_dt"], _ = run_script(root, "ppo_dt.py", ["--env-id", args.env_id, "--pretrained-path", pre,
                                                          "--iterations", "1"], tmp, "ppo")  # fmt: skip
        if args.dataset_path:
            res["odt_td3"], _ = run_script(root, "odt_td3.py", ["--env-id", args.env_id, "--dataset-path",
                                                                args.dataset_path, *small, "--pretrain-updates", "20",
                                                                "--iterations", "1", "--actor-steps",
                                                                str(args.odt_td3_actor_steps)], tmp, "odt")  # fmt: skip
            if "time/updates" in res["odt_td3"]:  # linear in the actor steps (each with its critic updates)
                res["odt_td3"]["time/updates, scaled to 300 actor steps"] = (
                    res["odt_td3"]["time/updates"] * ODT_TD3_ACTOR_STEPS / args.odt_td3_actor_steps
                )
            for name, size, n in (("pretrain_small", small, 40), ("pretrain_paper", [], 3)):
                flags = ["--env-id", args.env_id, "--dataset-path", args.dataset_path, *size, "--num-updates", str(n),
                         "--log-every", str(n), "--eval-every", "1000000", "--no-eval-train-context",
                         "--eval-episodes", "1"]  # fmt: skip
                t0 = time.perf_counter()
                row, stdout = run_script(root, "pretrain_dt.py", flags, tmp, name)
                ups = re.findall(r"\(([\d.]+) updates/s\)", stdout)
                res[name] = {"updates_per_s": float(ups[-1]) if ups else None, "wall_s": time.perf_counter() - t0,
                             **row}  # fmt: skip
    return res


def measure(args) -> dict:
    root = os.path.abspath(args.code_root or HERE)
    sys.path.insert(0, root)
    import grpo_dt as g  # noqa: E402  (from the tree asked for)
    from common.checkpoint import load_checkpoint  # noqa: E402
    from common.model import DecisionTransformer, DTConfig  # noqa: E402

    assert os.path.dirname(os.path.abspath(g.__file__)) == root, g.__file__
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    torch.manual_seed(args.seed)
    model, pre = load_checkpoint(args.grpo_checkpoint, "cpu")
    cfg = model.cfg
    paper = None
    if args.paper_size:
        paper = DecisionTransformer(DTConfig(cfg.state_dim, cfg.act_dim, 512, 4, 4, dropout=0.0,
                                             max_length=cfg.max_length))  # fmt: skip
    t0 = time.perf_counter()
    phases, info = grpo_phases(g, model, pre, args, paper)
    result = {"root": root, "torch_threads": torch.get_num_threads(), "model": f"{cfg.hidden_size}x{cfg.n_layer}",
              "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(libgomp default)"),
              "grpo": phases, "info": info, "grpo_wall_s": time.perf_counter() - t0}  # fmt: skip
    if args.other_scripts:
        result["scripts"] = other_scripts(root, args)
    return result


PHASES = ("full_rollouts", "reset_points", "sub_trajectories", "old_log_probs", "updates", "evaluation")


def print_report(results: dict[str, dict]) -> None:
    """The markdown tables: one column per measured tree (before, after), and the ratio."""
    names = list(results)
    pair = len(names) == 2
    head = "| | " + " | ".join(names) + (" | before / after |" if pair else " |")
    sep = "|---" * (len(names) + 1 + pair) + "|"

    def row(label, vals, unit="s", higher_better=False):
        cells = [("—" if v is None else f"{v:.2f} {unit}".strip()) for v in vals]
        ratio = ""
        if pair:
            a, b = vals
            ratio = " | —" if (a is None or b is None or b == 0 or a == 0) else (
                f" | {(b / a if higher_better else a / b):.2f}x")  # fmt: skip
        print(f"| {label} | " + " | ".join(cells) + ratio + " |")

    r0 = results[names[-1]]
    info = r0["info"]
    print(
        f"\nGRPO-DT iteration at the hopper preset, model {r0['model']}, torch threads {r0['torch_threads']}; "
        f"policy: eval score {info['eval_score']:.1f}, eval episode length {info['eval_length']:.0f}, "
        f"full-rollout length {info['full_length']:.0f}, sub-trajectory env steps {info['sub_env_steps']}; "
        "OMP_WAIT_POLICY: "
        + ", ".join(f"{n} {r.get('omp_wait_policy', '(libgomp default)')}" for n, r in results.items())
        + "\n"
    )
    print(head)
    print(sep)
    g = {n: r["grpo"] for n, r in results.items()}
    for ph in PHASES:
        row(ph.replace("_", " "), [g[n][ph]["s"] for n in names])
    row("**iteration**", [sum(g[n][ph]["s"] for ph in PHASES) for n in names])
    row("sub-trajectories: inside the envs", [g[n]["sub_trajectories"]["env_s"] for n in names])
    row("sub-trajectories: env steps/s", [g[n]["sub_trajectories"]["env_steps"] / g[n]["sub_trajectories"]["s"]
                                          for n in names], "", True)  # fmt: skip
    if all("sync_vector_env" in g[n] for n in names):
        sync = [g[n]["sync_vector_env"]["env_steps"] / g[n]["sync_vector_env"]["s"] for n in names]
        ours = [g[n]["sub_trajectories"]["env_steps"] / g[n]["sub_trajectories"]["s"] for n in names]
        row("SyncVectorEnv + same policy: env steps/s", sync, "", True)
        row("sub-trajectories vs SyncVectorEnv (speed)", [a / b for a, b in zip(ours, sync)], "x", True)
    print("\nFloors (same env steps / batch sizes as the phase above):\n")
    print(head)
    print(sep)
    f = {n: g[n]["floors"] for n in names}
    row("sub-trajectories: raw mj_step, 1 thread", [f[n]["sub_mj_step_1"] for n in names])
    row("sub-trajectories: raw mj_step, 2 threads", [f[n]["sub_mj_step_2"] for n in names])
    row("sub-trajectories: policy forwards alone", [f[n]["sub_forward"] for n in names])
    row("  the same, newest-step tokens only (not bitwise, not used)", [f[n]["sub_forward_newest"] for n in names])
    row("updates: 8 x (forward + backward) alone", [f[n]["updates"] for n in names])
    row("updates / floor", [g[n]["updates"]["s"] / f[n]["updates"] for n in names], "x")
    row("evaluation: its env time + forwards alone", [f[n]["eval"] for n in names])
    row("evaluation / floor", [g[n]["evaluation"]["s"] / f[n]["eval"] for n in names], "x")
    if all("paper" in g[n] for n in names):
        print("\nPaper-size model (512 x 4, 4 heads), same trajectories (rollout phases: estimated, see docstring):\n")
        print(head)
        print(sep)
        for ph in PHASES:
            row(ph.replace("_", " "), [g[n]["paper"][ph] for n in names])
        row("**iteration**", [sum(g[n]["paper"][ph] for ph in PHASES) for n in names])
    if all("scripts" in results[n] for n in names):
        print("\nThe other scripts (their own time/* metrics, one iteration):\n")
        print(head)
        print(sep)
        s = {n: results[n]["scripts"] for n in names}
        for script in ("ppo_dt", "odt_td3"):
            keys = sorted({k for n in names for k in s[n].get(script, {}) if k.startswith("time/")})
            for k in keys:
                row(f"{script} {k[5:]}", [s[n].get(script, {}).get(k) for n in names])
        for name in ("pretrain_small", "pretrain_paper"):
            if all(name in s[n] for n in names):
                row(f"{name.replace('_', ' ')}: updates/s", [s[n][name]["updates_per_s"] for n in names], "", True)


if __name__ == "__main__":
    args = tyro.cli(Args)
    results = {}
    if args.baseline_root:
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "before.json")
            flags = [a for a in sys.argv[1:]]
            drop = {"--baseline-root", "--json-out", "--code-root"}
            kept, skip = [], False
            for a in flags:
                if skip:
                    skip = False
                    continue
                if a.split("=")[0] in drop:
                    skip = "=" not in a
                    continue
                kept.append(a)
            subprocess.run([sys.executable, os.path.abspath(__file__), *kept, "--code-root", args.baseline_root,
                            "--json-out", path], check=True, env=CALLER_ENV)  # fmt: skip
            with open(path) as f:
                results["before"] = json.load(f)
    results["after" if args.baseline_root else "this tree"] = measure(args)
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump(results[list(results)[-1]] if not args.baseline_root else results, f, indent=1)
    if args.code_root and args.json_out:
        sys.exit(0)  # the baseline side of a before/after run: its parent prints the table
    print_report(results)
