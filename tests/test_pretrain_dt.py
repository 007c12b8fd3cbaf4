"""pretrain_dt.py end to end: generated data -> checkpoint -> finetuning script; errors; resume."""

import subprocess
import sys

import h5py
import helpers
import numpy as np
import pytest
import torch
from helpers import ROOT, isolated_env, metrics_rows
from helpers import run_script as run

from common.checkpoint import load_checkpoint, load_policy

TINY = [*helpers.TINY["pretrain_dt.py"], "--eval-every", "10", "--log-every", "5", "--no-cuda"]


# Tiny settings for one iteration of each finetuning script that loads a pretrain_dt.py checkpoint
FINETUNE = {
    "grpo_dt.py": ["--n-traj-sample", "1", "--n-reset-points", "1", "--group-size", "2", "--l-eval", "5",
                   "--n-batch", "2"],
    "ppo_dt.py": ["--k-ppo", "2", "--n-batch", "4", "--c-train", "5", "--n-updates", "2", "--value-hidden", "16"],
    "q_grpo_dt.py": ["--n-traj-sample", "2", "--n-score-points", "2", "--group-size", "4", "--n-batch", "8",
                     "--n-updates", "2", "--critic-steps", "5", "--critic-batch", "16", "--critic-hidden", "32",
                     "--critic-pretrain-steps", "5"],
}  # fmt: skip


@pytest.fixture
def cache(tmp_path):
    """Keep generated data and cached pretraining out of the user's cache: the scripts' environment variables."""
    return isolated_env(tmp_path)


def test_pretrain_checkpoint_holds_everything_and_loads_into_every_finetuning_script(tmp_path, cache):
    run_dir = tmp_path / "pre"
    out = run("pretrain_dt.py", ["--env-id", "hopper-random-v2", "--num-updates", "20", "--run-dir", str(run_dir),
                                 *TINY], cache)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert "generated:" in out.stdout  # the run says where its data came from
    model, ckpt = load_checkpoint(str(run_dir / "checkpoint.pt"))
    for key in ("model_config", "state_mean", "state_std", "rtg_scale", "dataset", "dataset_source", "args"):
        assert key in ckpt, key
    assert ckpt["dataset"] == "hopper-random-v2" and ckpt["rtg_scale"] == 1e-3 and ckpt["finished"]
    assert ckpt["model_config"]["hidden_size"] == 16 and ckpt["args"]["context"] == 4
    assert ckpt["state_std"].min() > 0 and ckpt["state_mean"].shape == (11,)
    # the temperature is part of the weights and moved from its initial 0.1
    assert model.temperature.item() != pytest.approx(0.1, abs=1e-7)
    r = metrics_rows(run_dir)
    assert [x["update"] for x in r if "eval/normalized_score" in x] == [10, 20]
    assert r[-1]["eval/normalized_score"] == pytest.approx(
        100 * (r[-1]["eval/return"] + 20.272305) / (3234.3 + 20.272305)
    )
    # a checkpoint is a policy for dataset generation, too
    policy = load_policy(str(run_dir / "checkpoint.pt"))
    policy.reset()
    a = policy.act(np.zeros(11), 0.0)
    assert a.shape == (3,) and np.all(np.abs(a) < 1)
    # ... and through the dataset command, in D4RL's layout
    out_file = tmp_path / "from_policy.hdf5"
    gen = subprocess.run([sys.executable, "-m", "common.datasets", "--env-id", "hopper-random-v2", "--out",
                          str(out_file), "--n-steps", "30", "--checkpoint", str(run_dir / "checkpoint.pt")],
                         capture_output=True, text=True, cwd=ROOT, env=cache)  # fmt: skip
    assert gen.returncode == 0, gen.stderr[-2000:]
    with h5py.File(out_file) as f:
        assert f["observations"].shape == (30, 11) and f["infos/qpos"].shape == (30, 6)
        assert f.attrs["policy"] != "uniform-random"
        # the policy is deterministic (mean action), so the first action is the policy's at s_0
        first_obs, first_action = f["observations"][0], f["actions"][0]
    policy.reset()
    np.testing.assert_allclose(policy.act(first_obs, 0.0), first_action, rtol=1e-5, atol=1e-6)
    # and every finetuning script loads it and starts from its score
    pretrained_score = r[-1]["eval/normalized_score"]
    for script, flags in FINETUNE.items():
        out = run(script, ["--env-id", "hopper-random-v2", "--pretrained-path", str(run_dir / "checkpoint.pt"),
                           "--iterations", "1", "--eval-episodes", "2", "--run-dir", str(tmp_path / script),
                           "--no-cuda", *flags], cache)  # fmt: skip
        assert out.returncode == 0, (script, out.stderr[-3000:])
        first, last = metrics_rows(tmp_path / script)[0], metrics_rows(tmp_path / script)[-1]
        assert last["iteration"] == 1, script
        # row 0: the loaded policy evaluated as pretraining evaluated it (same seeds, mean action, g_online)
        assert first["eval/normalized_score"] == pytest.approx(pretrained_score, rel=1e-6), script


def test_resume_continues_where_it_stopped(tmp_path, cache):
    common = ["--env-id", "hopper-random-v2", *TINY, "--save-every", "10"]
    assert (
        run("pretrain_dt.py", [*common, "--num-updates", "20", "--run-dir", str(tmp_path / "a")], cache).returncode == 0
    )
    assert (
        run("pretrain_dt.py", [*common, "--num-updates", "10", "--run-dir", str(tmp_path / "b")], cache).returncode == 0
    )
    out = run("pretrain_dt.py", [*common, "--num-updates", "20", "--run-dir", str(tmp_path / "b"), "--resume"], cache)
    assert "resumed from" in out.stdout and "at update 10" in out.stdout
    a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)["model_state"]
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)["model_state"]
    for k in a:  # same data order and RNG after the resume; float rounding only (MKL, see test_grpo_dt)
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)
    train_a = [x["train/nll"] for x in metrics_rows(tmp_path / "a") if "train/nll" in x]
    train_b = [x["train/nll"] for x in metrics_rows(tmp_path / "b") if "train/nll" in x]
    assert train_a == pytest.approx(train_b, rel=1e-4)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env-id", "hopper-expert-v9"], "unknown dataset 'hopper-expert-v9'; known: hopper-random-v2"),
        (["--env-id", "hopper-medium-v2"], "no data for 'hopper-medium-v2'"),
        (["--env-id", "hopper-medium-v2", "--dataset-path", "/nonexistent.hdf5"], "not found"),
    ],
)
def test_user_mistakes_give_one_line_and_no_traceback(args, message, cache):
    out = run("pretrain_dt.py", args, cache)
    assert out.returncode != 0
    assert message in out.stderr
    assert "Traceback" not in out.stderr
    assert len([line for line in out.stderr.splitlines() if line.startswith("error:")]) == 1


def test_malformed_and_mismatched_files(tmp_path, cache):
    bad = tmp_path / "bad.hdf5"
    bad.write_text("not hdf5")
    out = run("pretrain_dt.py", ["--env-id", "hopper-medium-v2", "--dataset-path", str(bad)], cache)
    assert out.returncode != 0 and "not a readable HDF5 file" in out.stderr and "Traceback" not in out.stderr
    wrong = tmp_path / "wrong.hdf5"
    with h5py.File(wrong, "w") as f:  # walker2d-shaped data given for hopper
        for key, shape in (("observations", (5, 17)), ("actions", (5, 6)), ("rewards", (5,)), ("terminals", (5,)),
                           ("timeouts", (5,))):  # fmt: skip
            f[key] = np.zeros(shape)
    out = run("pretrain_dt.py", ["--env-id", "hopper-medium-v2", "--dataset-path", str(wrong)], cache)
    assert out.returncode != 0 and "expected [N, 11]" in out.stderr and "Traceback" not in out.stderr


def test_finetuning_without_a_checkpoint_pretrains_once_and_every_script_reuses_it(tmp_path, cache):
    flags = "--pretrain-flags=" + " ".join(TINY[:-1]) + " --num-updates 4"  # TINY ends with --no-cuda
    base = ["--env-id", "hopper-random-v2", "--iterations", "1", "--eval-episodes", "1", "--no-cuda"]
    first = run("grpo_dt.py", [*base, flags, *FINETUNE["grpo_dt.py"], "--run-dir", str(tmp_path / "g")], cache)
    assert first.returncode == 0, first.stderr[-3000:]
    assert "pretraining first with pretrain_dt.py" in first.stdout
    second = run("ppo_dt.py", [*base, flags, *FINETUNE["ppo_dt.py"], "--run-dir", str(tmp_path / "p")], cache)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "using cached pretrained checkpoint" in second.stdout and "pretraining first" not in second.stdout
    missing = run("q_grpo_dt.py", [*base, "--pretrained-path", str(tmp_path / "nope.pt")], cache)
    assert missing.returncode != 0 and "does not exist" in missing.stderr and "Traceback" not in missing.stderr


def two_behaviour_trajectories(n_per_behaviour=24, length=20, obs_dim=11, act_dim=3, seed=0):
    """Trajectories of two behaviours over the same state distribution: action +0.5 with return 6000 and action
    -0.5 with return 2000, each paid at the last step, so every RTG token of a trajectory is its return (6.0 or 2.0
    scaled by 1e-3). Only the RTG says which behaviour to imitate: with zero embedding biases, LayerNorm(w * 6.0) and
    LayerNorm(w * 2.0) are the same token."""
    rng = np.random.default_rng(seed)
    out = []
    for sign, ret in ((1.0, 6000.0), (-1.0, 2000.0)):
        for _ in range(n_per_behaviour):
            rewards = np.zeros(length, np.float32)
            rewards[-1] = ret
            out.append({
                "observations": rng.normal(size=(length, obs_dim)).astype(np.float32),
                "actions": np.clip(sign * 0.5 + 0.05 * rng.normal(size=(length, act_dim)), -1, 1).astype(np.float32),
                "rewards": rewards,
                "terminals": np.zeros(length, bool),
            })  # fmt: skip
    return out


def test_short_pretraining_acts_differently_at_a_high_and_a_low_target_return():
    """Pretraining with the script's own update step and the scripts' optimiser on data whose best action depends
    on the return: conditioned on the high return the DT takes the high-return behaviour's action, on the low
    return the low-return one's. With zero embedding biases kept near zero by LAMB's trust ratio (today's main)
    the two predictions are the same (measured: -0.011 and -0.011 after 300 updates, 0.50 and -0.50 here)."""
    from common.datasets import SegmentBatcher, state_mean_std
    from common.model import DecisionTransformer, DTConfig, build_optimizer, tanh_gaussian_mean_action
    from pretrain_dt import pretrain_step

    torch.manual_seed(0)
    trajectories = two_behaviour_trajectories()
    mean, std = state_mean_std(trajectories)
    # Tiny and fast: context 1 (the action can only come from the RTG and state tokens), one block, lr 3e-3
    # (the plateau before attention picks up the RTG token lasts ~250 updates here).
    rtg_scale, context, n_updates, lr, warmup = 1e-3, 1, 400, 3e-3, 25
    batcher = SegmentBatcher(trajectories, context, rtg_scale, mean, std)
    model = DecisionTransformer(DTConfig(11, 3, hidden_size=32, n_layer=1, n_head=1, dropout=0.0, max_length=context))
    optimizer = build_optimizer(model, lr, 1e-4)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: min((step + 1) / warmup, 1.0))
    temperature_optimizer = torch.optim.Adam([model.log_temperature], lr=1e-4)
    rng = np.random.default_rng(0)
    for _ in range(n_updates):
        stats = pretrain_step(model, optimizer, scheduler, temperature_optimizer, batcher.sample(32, rng), -3.0, 0.5)
    assert np.isfinite(stats["nll"])
    states = torch.as_tensor((np.random.default_rng(1).normal(size=(64, 1, 11)) - mean) / std, dtype=torch.float32)
    model.eval()
    with torch.no_grad():  # the two returns in scaled units: 6000 and 2000 times 1e-3
        high = tanh_gaussian_mean_action(model(states, torch.zeros(64, 1, 3), torch.full((64, 1, 1), 6.0))[0])
        low = tanh_gaussian_mean_action(model(states, torch.zeros(64, 1, 3), torch.full((64, 1, 1), 2.0))[0])
    assert high.mean() > 0.3 and low.mean() < -0.3, (high.mean().item(), low.mean().item())
