"""Every script end to end on AntMaze and on Adroit, tiny.

The other smoke tests run Hopper. AntMaze was unusable (``BatchEnv`` failed on a never-reset env at the first
evaluation, after pretraining and before any checkpoint), so each script runs here on ``antmaze-umaze-v2`` and on
``pen-human-v1`` (Adroit: 5 full trajectories per iteration, 100-step episodes). Neither name has a generated
stand-in (only ``*-random-*`` names do), so the data is written with ``python -m common.datasets --out`` in
D4RL's layout and passed with ``--dataset-path``; pretrain_dt.py's checkpoint is what the finetuning scripts load.
"""

import math
import os
import subprocess
import sys

import h5py
import pytest
from helpers import ROOT, isolated_env, metrics_rows

from common.checkpoint import CheckpointPolicy, load_checkpoint
from common.envs import get_spec, make_env

NAMES = ("antmaze-umaze-v2", "pen-human-v1")
DATA_STEPS = 300  # AntMaze: one 300-step episode cut by a time-out; Pen: three 100-step episodes
PRETRAIN = ["--hidden-size", "16", "--n-layer", "1", "--n-head", "1", "--batch-size", "8", "--context", "4",
            "--num-updates", "6", "--eval-every", "6", "--eval-episodes", "1", "--log-every", "3",
            "--warmup-steps", "5", "--no-cuda"]  # fmt: skip
FINETUNE = {
    "grpo_dt.py": ["--n-full", "1", "--n-traj-sample", "1", "--n-reset-points", "1", "--group-size", "2",
                   "--l-traj", "3", "--l-eval", "5", "--n-batch", "2", "--n-updates", "1", "--delta-r", "0.0"],
    "ppo_dt.py": ["--k-ppo", "1", "--n-batch", "2", "--c-train", "3", "--n-updates", "1", "--value-hidden", "16"],
    "q_grpo_dt.py": ["--n-full", "1", "--n-traj-sample", "1", "--n-score-points", "2", "--group-size", "4",
                     "--n-batch", "4", "--n-updates", "1", "--critic-steps", "2", "--critic-batch", "8",
                     "--critic-hidden", "16", "--critic-pretrain-steps", "2"],
    "iql.py": ["--updates-per-iter", "2", "--batch-size", "4", "--critic-hidden", "16", "--critic-pretrain-steps", "2",
               "--min-env-steps", "1", "--replay-size", "10", "--warmup-steps", "5"],
}  # fmt: skip
# IQL evaluates at its own (Yan et al.'s) eval RTG and context, the others at pretraining's (the paper's g_online)
SAME_EVAL_AS_PRETRAINING = ("grpo_dt.py", "ppo_dt.py", "q_grpo_dt.py")
ODT_TD3 = ["--hidden-size", "16", "--n-layer", "1", "--n-head", "1", "--batch-size", "4", "--context", "3",
           "--pretrain-updates", "2", "--log-every", "2", "--actor-update-interval", "2", "--actor-steps", "1",
           "--critic-hidden", "16", "--eval-episodes", "1", "--min-env-steps", "1", "--rollout-envs", "1",
           "--replay-size", "10", "--warmup-steps", "5", "--no-cuda"]  # fmt: skip


def run(script, args, env, module=False):
    cmd = [sys.executable, *(["-m", script] if module else [os.path.join(ROOT, script)]), *args]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
    assert out.returncode == 0, (script, args, out.stdout[-2000:], out.stderr[-3000:])
    return out


# D4RL's reference returns (REF_MIN_SCORE, REF_MAX_SCORE in d4rl/infos.py), written out here rather than read from
# common/envs.py so that a wrong constant or a wrong formula there fails these tests
D4RL_REFERENCE = {"antmaze-umaze-v2": (0.0, 1.0), "pen-human-v1": (96.262799, 3076.8331017826877)}
EVAL_EPISODES = 1  # every run here evaluates one episode
EPISODE_STEPS = {"antmaze-umaze-v2": 700, "pen-human-v1": 100}  # D4RL's limits; Pen never ends an episode early
PRETRAIN_EVAL_SEED = 1 + 10_000  # pretrain_dt.py's default --seed plus its evaluation seed offset


def d4rl_score(name, raw_return):
    low, high = D4RL_REFERENCE[name]
    return 100.0 * (raw_return - low) / (high - low)


def assert_valid_score(name, row):
    """The logged score is D4RL's normalisation of the logged return, and the return and length are ones the
    environment can give: AntMaze's sparse reward is 1 at the goal, where the episode ends, so one episode returns
    0 (and runs to the 700-step limit) or 1 (and ends before it); a Pen episode always lasts 100 steps."""
    score, raw = row["eval/normalized_score"], row["eval/return"]
    assert math.isfinite(score) and math.isfinite(raw), (name, row)
    assert score == pytest.approx(d4rl_score(name, raw), rel=1e-9, abs=1e-9), (name, row)
    length = row.get("eval/length")  # the finetuning scripts' iteration 0 logs no length
    if get_spec(name).domain == "antmaze":
        assert raw in (0.0, 1.0), (name, row)
        if length is not None:
            assert (length == EPISODE_STEPS[name]) == (raw == 0.0) and length <= EPISODE_STEPS[name], (name, row)
    elif length is not None:
        assert length == EPISODE_STEPS[name], (name, row)


@pytest.fixture(scope="module", params=NAMES)
def pretrained(request, tmp_path_factory):
    """(name, environment variables, data file, pretrain_dt.py's run directory) for one dataset name."""
    name = request.param
    tmp = tmp_path_factory.mktemp(name)
    env = isolated_env(tmp)
    data = tmp / f"{name}.hdf5"
    run("common.datasets", ["--env-id", name, "--out", str(data), "--n-steps", str(DATA_STEPS)], env, module=True)
    with h5py.File(data) as f:
        assert f["observations"].shape == (DATA_STEPS, get_spec(name).obs_dim)
    run_dir = tmp / "pretrain"
    run("pretrain_dt.py", ["--env-id", name, "--dataset-path", str(data), "--run-dir", str(run_dir), *PRETRAIN], env)
    return name, env, data, run_dir


def test_pretrain_dt(pretrained):
    name, _, data, run_dir = pretrained
    model, ckpt = load_checkpoint(str(run_dir / "checkpoint.pt"))  # refuses non-finite weights
    assert ckpt["finished"] and ckpt["dataset"] == name and ckpt["update"] == 6
    assert ckpt["dataset_source"] == f"d4rl-hdf5:{data}"
    assert model.cfg.state_dim == get_spec(name).obs_dim and model.cfg.act_dim == get_spec(name).act_dim
    assert [r["update"] for r in metrics_rows(run_dir) if "eval/normalized_score" in r] == [6]  # evaluated at the end
    row = metrics_rows(run_dir)[-1]
    assert_valid_score(name, row)
    # The same episode again, outside the scripts' batched evaluation: the checkpoint as a one-env policy (mean action,
    # the checkpoint's eval RTG and context) in a plain environment from make_env, reset with the evaluation's seed.
    policy, env = CheckpointPolicy(str(run_dir / "checkpoint.pt")), make_env(name)
    obs, _ = env.reset(seed=PRETRAIN_EVAL_SEED)
    policy.reset()
    raw, reward, steps, done = 0.0, 0.0, 0, False
    while not done:
        obs, reward, terminated, truncated, _ = env.step(policy.act(obs, reward))
        raw, steps, done = raw + float(reward), steps + 1, terminated or truncated
    env.close()
    assert steps == row["eval/length"]
    # close, not bitwise: the scripts normalise observations in float64, CheckpointPolicy in float32 (Pen: 7e-8 apart)
    assert raw == pytest.approx(row["eval/return"], rel=1e-4, abs=1e-6)
    assert d4rl_score(name, raw) == pytest.approx(row["eval/normalized_score"], rel=1e-4, abs=1e-4)


@pytest.mark.parametrize("script", list(FINETUNE))
def test_finetuning_script(pretrained, script, tmp_path):
    name, env, data, pre_dir = pretrained
    run_dir = tmp_path / script
    data_flags = ["--dataset-path", str(data)] if script == "iql.py" else []  # IQL's critic reads the offline data
    run(script, ["--env-id", name, "--pretrained-path", str(pre_dir / "checkpoint.pt"), "--iterations", "1",
                 "--eval-episodes", "1", "--run-dir", str(run_dir), "--no-cuda", *data_flags, *FINETUNE[script]],
        env)  # fmt: skip
    r = metrics_rows(run_dir)
    assert [x["iteration"] for x in r] == [0, 1]
    assert r[1]["env_steps"] > 0
    for row in r:
        assert_valid_score(name, row)
    # row 0 is the loaded policy scored as pretraining scored it (same seeds, mean action, same RTG)
    pretrained_score = [x for x in metrics_rows(pre_dir) if "eval/normalized_score" in x][-1]["eval/normalized_score"]
    if script in SAME_EVAL_AS_PRETRAINING:
        assert r[0]["eval/normalized_score"] == pytest.approx(pretrained_score, rel=1e-6)
    model, ckpt = load_checkpoint(str(run_dir / "checkpoint.pt"))
    assert ckpt["iteration"] == 1 and ckpt["dataset"] == name


@pytest.mark.parametrize("mode", ["odt_td3"])  # ODT mode shares the environment code; Hopper tests run it
def test_odt_td3(pretrained, mode, tmp_path):
    name, env, data, _ = pretrained
    run_dir = tmp_path / mode
    run("odt_td3.py", ["--env-id", name, "--dataset-path", str(data), "--mode", mode, "--iterations", "1",
                       "--run-dir", str(run_dir), *ODT_TD3], env)  # fmt: skip
    r = metrics_rows(run_dir)
    assert [x["iteration"] for x in r] == [0, 1] and r[1]["env_steps"] > 0
    for row in r:
        assert_valid_score(name, row)
    _, ckpt = load_checkpoint(str(run_dir / "checkpoint.pt"))
    assert ckpt["iteration"] == 1 and ckpt["mode"] == mode
