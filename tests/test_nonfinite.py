"""No NaN or inf ever reaches a checkpoint or passes silently, and a diverged run stops as a NaN one does.

Unit tests of ``common.checkpoint.check_finite`` / ``check_diverged`` / ``save_checkpoint`` / ``load_checkpoint``
and of each finetuning script's divergence bounds, and end to end: a dataset with NaN rewards; one update's NaN
gradient in ``ppo_dt.py`` and in ``grpo_dt.py --reset-sampling uniform`` after good checkpoints were written
(injected in the subprocess, so the NaN happens on every CPU); ``--learning-rate 1e3`` runs, which diverge to
NaN on some CPUs and to finite garbage on others, stopped either way; healthy runs at the presets never stopped.
"""

import json
import os
import re
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch
from helpers import HOPPER, ROOT, TINY, isolated_env, run_script

import grpo_dt
import iql
import odt_td3
import ppo_dt
import q_grpo_dt
from common.checkpoint import (
    DivergedError,
    NonFiniteError,
    check_diverged,
    check_finite,
    load_checkpoint,
    save_checkpoint,
)
from common.model import DecisionTransformer, DTConfig

# A learning rate at which LAMB blows a 2-layer DT up within a few updates. Where it lands depends on the CPU's
# floating-point path: grad norm inf at the 3rd-4th policy update on one machine, finite garbage (GRPO-DT: KL
# 1.6e12, entropy -1.8e6; PPO-DT: ratio 6e7) on an AMD EPYC. The NaN tests below inject their NaN instead.
DIVERGING_LR = "1e3"
# Runs a script as __main__ (argv: N, script, flags) with the gradients of the N-th clip_grad_norm_ call set to
# NaN before the clip: one update's gradient is NaN on every CPU, and the scripts carry no test hook.
NAN_GRADIENT_RUNNER = """
import runpy, sys, torch
clip, calls, nan_at = torch.nn.utils.clip_grad_norm_, [0], int(sys.argv[1])
def nan_gradient_at_call_n(parameters, *args, **kwargs):
    parameters = list(parameters)
    calls[0] += 1
    if calls[0] == nan_at:
        for p in parameters:
            if p.grad is not None:
                p.grad.fill_(float("nan"))
    return clip(parameters, *args, **kwargs)
torch.nn.utils.clip_grad_norm_ = nan_gradient_at_call_n
sys.argv = sys.argv[2:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def tiny_model(n_layer=2, hidden=32):
    torch.manual_seed(0)
    cfg = DTConfig(11, 3, hidden_size=hidden, n_layer=n_layer, n_head=1, dropout=0.1, max_length=5,
                   init_temperature=0.1)  # fmt: skip
    return DecisionTransformer(cfg)


def save_tiny(path, model):
    save_checkpoint(str(path), model, state_mean=np.zeros(11, np.float32), state_std=np.ones(11, np.float32),
                    rtg_scale=1e-3, eval_rtg=3600, eval_context=1, dataset="hopper-random-v2",
                    dataset_source="test", finished=True)  # fmt: skip
    return str(path)


def run(script, args, tmp_path):
    return run_script(script, args, isolated_env(tmp_path))


def one_error_line(out) -> str:
    """The run failed with exactly one 'error:' line and no traceback; returns that line."""
    assert out.returncode != 0, out.stdout[-2000:]
    assert "Traceback" not in out.stderr, out.stderr[-3000:]
    errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, out.stderr[-3000:]
    return errors[0]


def all_finite(state: dict) -> bool:
    return all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())


# ---- the shared check ---------------------------------------------------------------------------


def test_check_finite_names_the_quantity_and_where():
    check_finite("iteration 1", loss=torch.tensor(0.5), grad_norm=1.0, returns=np.ones(3), policy=tiny_model(1, 16))
    with pytest.raises(NonFiniteError, match=r"^error: non-finite grad_norm \(inf\) at iteration 3, update 7"):
        check_finite("iteration 3, update 7", loss=torch.tensor(0.5), grad_norm=torch.tensor(float("inf")))
    with pytest.raises(NonFiniteError, match=r"non-finite eval_return at iteration 2"):
        check_finite("iteration 2", eval_return=np.array([1.0, np.nan]))
    model = tiny_model(1, 16)
    with torch.no_grad():
        model.action_head.weight[0, 0] = float("nan")
    with pytest.raises(NonFiniteError, match=r"non-finite policy 'action_head.weight' at iteration 4"):
        check_finite("iteration 4", policy=model)


def test_non_finite_error_is_a_one_line_exit_that_except_exception_cannot_swallow():
    error = NonFiniteError("non-finite loss (nan) at update 3")
    assert isinstance(error, SystemExit) and not isinstance(error, Exception)
    assert error.code == "error: non-finite loss (nan) at update 3"  # Python prints it and exits with status 1


def test_save_checkpoint_refuses_non_finite_parameters_and_keeps_the_old_file(tmp_path):
    path = tmp_path / "ck.pt"
    model = tiny_model(1, 16)
    save_tiny(path, model)
    good = path.read_bytes()
    with torch.no_grad():
        model.blocks[0].mlp[0].bias[3] = float("inf")
    with pytest.raises(NonFiniteError, match=r"refusing to write .*ck\.pt: 'model_state.blocks.0.mlp.0.bias'"):
        save_tiny(path, model)
    assert path.read_bytes() == good and os.listdir(tmp_path) == ["ck.pt"]  # untouched, no temporary file
    # other saved state is checked too (an optimiser's moments, a critic); rollout buffers are not
    with pytest.raises(NonFiniteError, match=r"'optimizer.state.0.exp_avg'"):
        save_checkpoint(str(path), tiny_model(1, 16), optimizer={"state": {0: {"exp_avg": torch.tensor([np.nan])}}})
    save_checkpoint(str(path), tiny_model(1, 16), replay=[{"rewards": np.array([np.nan])}])


def test_load_checkpoint_refuses_non_finite_weights(tmp_path):
    path = save_tiny(tmp_path / "ck.pt", tiny_model(1, 16))
    ckpt = torch.load(path, weights_only=False)
    ckpt["model_state"]["action_head.bias"][0] = float("nan")
    torch.save(ckpt, path)  # as a version before this check could have written it
    with pytest.raises(NonFiniteError, match=r"ck\.pt: 'model_state.action_head.bias' is not finite"):
        load_checkpoint(path)


# ---- the cases, end to end --------------------------------------------------------------


def test_dataset_with_nan_rewards_exits_non_zero_and_saves_nothing(tmp_path):
    n = 60
    path = tmp_path / "nan_rewards.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = np.zeros((n, 11), np.float32)
        f["actions"] = np.zeros((n, 3), np.float32)
        rewards = np.ones(n, np.float32)
        rewards[17] = np.nan
        f["rewards"] = rewards
        f["terminals"] = np.arange(n) % 20 == 19
        f["timeouts"] = np.zeros(n, bool)
    run_dir = tmp_path / "run"
    out = run("pretrain_dt.py", ["--env-id", "hopper-medium-v2", "--dataset-path", str(path), "--num-updates", "5",
                                 "--hidden-size", "16", "--n-layer", "1", "--n-head", "1", "--batch-size", "4",
                                 "--run-dir", str(run_dir), "--no-cuda"], tmp_path)  # fmt: skip
    line = one_error_line(out)
    assert "'rewards' is not finite at row 17 (episode 0, step 17)" in line
    assert not run_dir.exists()  # validated before anything trains or is written


def nan_gradient_run(script, nan_at_clip, args, tmp_path):
    """``run`` with the gradients of the ``nan_at_clip``-th ``clip_grad_norm_`` call set to NaN (one update)."""
    return subprocess.run([sys.executable, "-c", NAN_GRADIENT_RUNNER, str(nan_at_clip), os.path.join(ROOT, script),
                           *args], capture_output=True, text=True, cwd=ROOT, env=isolated_env(tmp_path))  # fmt: skip


def metrics(run_dir) -> list[dict]:
    with open(run_dir / "metrics.jsonl") as f:
        return [json.loads(line) for line in f]


def assert_logged_finite(rows):
    assert all(np.isfinite(v) for row in rows for v in row.values() if isinstance(v, float))


PPO_TINY = [*HOPPER, *TINY["ppo_dt.py"], "--c-online", "1", "--save-every", "1", "--no-cuda"]  # c_online: the preset
GRPO_TINY = [*HOPPER, *TINY["grpo_dt.py"], "--n-updates", "1", "--save-every", "1", "--reset-sampling", "uniform",
             "--no-cuda"]  # fmt: skip


def test_ppo_with_a_nan_gradient_stops_before_the_step_with_one_line_and_keeps_the_last_checkpoint(tmp_path):
    pre = save_tiny(tmp_path / "pre.pt", tiny_model())
    run_dir = tmp_path / "ppo"
    # 2 clip calls per update (policy, then value): the 5th is the policy's at update 3, iteration 2's first
    out = nan_gradient_run("ppo_dt.py", 5, [*PPO_TINY, "--pretrained-path", pre, "--iterations", "4",
                                            "--run-dir", str(run_dir)], tmp_path)  # fmt: skip
    line = one_error_line(out)
    # caught by the check before the optimizer step (the weights never hold NaN), not by a later one
    assert re.match(r"error: non-finite (loss|grad_norm) \(nan\) at iteration 2, update 3;", line), line
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["iteration"] == 1
    for key in ("model_state", "ref_model_state", "value_state"):
        assert all_finite(ckpt[key]), key
    rows = metrics(run_dir)
    assert [r["iteration"] for r in rows] == [0, 1]  # the failed iteration was not logged
    assert_logged_finite(rows)
    assert "iter 2/" not in out.stdout


def test_grpo_with_a_nan_gradient_and_uniform_reset_sampling_leaves_the_last_good_checkpoint(tmp_path):
    pre = save_tiny(tmp_path / "pre.pt", tiny_model())
    run_dir = tmp_path / "grpo"
    # one policy update per iteration, each with one clip call: the 3rd is iteration 3's
    out = nan_gradient_run("grpo_dt.py", 3, [*GRPO_TINY, "--pretrained-path", pre, "--iterations", "5",
                                             "--run-dir", str(run_dir)], tmp_path)  # fmt: skip
    line = one_error_line(out)
    assert re.match(r"error: non-finite (loss|grad_norm) \(nan\) at iteration 3, update 3;", line), line
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["iteration"] == 2  # the previous good one, not replaced
    for key in ("model_state", "ref_model_state"):
        assert all_finite(ckpt[key]), key
    rows = metrics(run_dir)
    assert [r["iteration"] for r in rows] == [0, 1, 2]
    assert_logged_finite(rows)
    assert "iter 3/" not in out.stdout  # the failed iteration was not reported as done


# ---- the divergence guard: finite garbage ends the run as NaN does --------------------------------------------


def stopped_at(line: str) -> int:
    """The iteration a one-line stop names: either check is a correct stop for a learning rate of 1e3."""
    match = re.match(r"error: (non-finite .*|training diverged) at iteration (\d+)[,:;]", line)
    assert match, line
    return int(match.group(2))


def test_check_diverged_names_the_quantity_its_value_and_the_bound():
    check_diverged("iteration 1", kl=(0.5, None, 300.0), entropy=(-3.0, -60.0, None), ratio=(1.0, 1e-2, 1e2),
                   skipped=(None, 0.0, 1.0))  # fmt: skip
    check_diverged("iteration 1", kl=(300.0, None, 300.0), entropy=(-60.0, -60.0, None))  # the bounds themselves
    with pytest.raises(DivergedError, match=r"^error: training diverged at iteration 3: kl 1\.57e\+12 is above its "
                                            r"bound 300; stopped without saving"):  # fmt: skip
        check_diverged("iteration 3", kl=(1.57e12, None, 300.0), entropy=(0.2, -60.0, None))
    with pytest.raises(DivergedError, match=r"entropy -1\.77e\+06 is below its bound -60"):
        check_diverged("iteration 2", kl=(0.0, None, 300.0), entropy=(-1.77e6, -60.0, None))
    with pytest.raises(DivergedError, match=r"ratio 6\.06e\+07 is above its bound 100"):
        check_diverged("iteration 2", ratio=(6.06e7, 1e-2, 1e2))
    with pytest.raises(DivergedError, match=r"ratio 0\.001 is below its bound 0\.01"):
        check_diverged("iteration 2", ratio=(1e-3, 1e-2, 1e2))
    with pytest.raises(DivergedError, match=r"kl nan is not a number"):
        check_diverged("iteration 2", kl=(float("nan"), None, 300.0))
    with pytest.raises(DivergedError, match=r"kl inf is above"):
        check_diverged("iteration 2", kl=(torch.tensor(float("inf")), None, 300.0))


def test_diverged_error_is_the_same_one_line_exit_as_a_non_finite_one():
    error = DivergedError("training diverged at iteration 2: kl 1e+12 is above its bound 300")
    assert isinstance(error, NonFiniteError) and isinstance(error, SystemExit) and not isinstance(error, Exception)
    assert error.code == "error: training diverged at iteration 2: kl 1e+12 is above its bound 300"


# Iteration rows measured at learning rate 1e3 (this file's tiny runs of each script, on a CPU where they stay
# finite: an AMD EPYC): each must trip its script's bounds.
DIVERGED_ROWS = {
    grpo_dt: [{"train/kl": 1.57e12, "train/entropy": -1.77e6}, {"train/kl": 0.0, "train/entropy": -4.34e8}],
    ppo_dt: [{"train/kl_ref": 3.3e11, "train/entropy": -5.38e5, "train/ratio_mean": 0.5},
             {"train/kl_ref": 8.88e15, "train/entropy": -9.1e7, "train/ratio_mean": 6.06e7}],
    q_grpo_dt: [{"train/kl": 2.89e11, "train/entropy": -7.98e5, "train/ratio_mean": 0.5}],
    odt_td3: [{"train/entropy": -1.1e7}],
    iql: [{"train/entropy": -4.67e7}, {"train/q1": 1.13e17, "train/v": 1.04e17}],  # the second: --critic-lr 1e3
}  # fmt: skip


def bounds_of(script, row: dict) -> dict:
    """The script's bounds on a hopper row (dim(A) 3; IQL: rewards up to 3, gamma 0.99, so |Q| <= 3000)."""
    if script is iql:
        return script.divergence_bounds(row, -3.0, np.array([-1.0, 3.0]), 0.99)
    return script.divergence_bounds(row, -3.0)


@pytest.mark.parametrize("script", [grpo_dt, ppo_dt, q_grpo_dt, odt_td3, iql], ids=lambda m: m.__name__)
def test_each_scripts_bound_alone_stops_a_diverged_row_and_passes_a_healthy_one(script):
    healthy = {"train/kl": 1e-5, "train/kl_ref": 1e-5, "train/entropy": 0.2, "train/ratio_mean": 1.0,
               "train/q1": 0.2, "train/v": -0.1}  # fmt: skip
    bounds = bounds_of(script, healthy)
    assert all(value is not None for value, _, _ in bounds.values()), bounds  # each bound reads a logged key
    check_diverged("a healthy row", **bounds)
    check_diverged("no update ran", **bounds_of(script, {}))
    for name, (value, low, high) in bounds.items():  # one bound at a time, the others healthy
        for bad in ([low - abs(low) * 1e-3 - 1e-9] if low is not None else []) + (
            [high + abs(high) * 1e-3 + 1e-9] if high is not None else []
        ):
            row = dict(healthy, **{name: bad})
            with pytest.raises(DivergedError, match=f"{name} .* its bound"):
                check_diverged("iteration 2", **bounds_of(script, row))
    for row in DIVERGED_ROWS[script]:
        with pytest.raises(DivergedError):
            check_diverged("iteration 2", **bounds_of(script, row))


MARGIN = 10.0  # healthy rows stay this far inside: KL <= bound / 10, entropy >= bound / 10, ratio mean in [0.1, 10]


def well_inside(value, low, high) -> bool:
    return (low is None or value >= (low * MARGIN if low > 0 else low / MARGIN)) and (
        high is None or value <= high / MARGIN
    )


# The extremes of healthy iteration rows on hopper: README's CPU configuration (128 x 3 DT, 6 iterations) and
# PPO-DT's preset with it, the documented longer runs (docs/grpo_dt.md, docs/ppo_dt.md), and tiny runs.
HEALTHY_ROWS = {
    grpo_dt: [{"train/kl": 4.39e-5, "train/entropy": 2.05}, {"train/kl": 1e-6, "train/entropy": -0.27}],
    ppo_dt: [{"train/kl_ref": 4.23e-5, "train/entropy": 2.03, "train/ratio_mean": 1.01},
             {"train/kl_ref": 1e-6, "train/entropy": -0.4, "train/ratio_mean": 0.996}],
    q_grpo_dt: [{"train/kl": 3.46e-7, "train/entropy": 0.19, "train/ratio_mean": 1.0}],
    odt_td3: [{"train/entropy": -0.401}],
    iql: [{"train/entropy": 0.2, "train/q1": 0.23, "train/v": -0.195}],
}  # fmt: skip


@pytest.mark.parametrize("script", [grpo_dt, ppo_dt, q_grpo_dt, odt_td3, iql], ids=lambda m: m.__name__)
def test_the_measured_rows_of_healthy_runs_are_well_inside_the_bounds(script):
    for row in HEALTHY_ROWS[script]:
        for name, (value, low, high) in bounds_of(script, row).items():
            assert value is not None and well_inside(value, low, high), (name, value, low, high)


def test_grpo_diverging_learning_rate_stops_with_one_line_and_leaves_the_last_good_checkpoint(tmp_path):
    pre = save_tiny(tmp_path / "pre.pt", tiny_model())
    run_dir = tmp_path / "grpo"
    out = run("grpo_dt.py", [*GRPO_TINY, "--pretrained-path", pre, "--iterations", "8", "--learning-rate",
                             DIVERGING_LR, "--run-dir", str(run_dir)], tmp_path)  # fmt: skip
    failed_at = stopped_at(one_error_line(out))
    assert failed_at >= 2, "a good checkpoint was written before it diverged"  # measured: iteration 2 or 3
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["iteration"] == failed_at - 1  # the previous good one, not replaced
    for key in ("model_state", "ref_model_state"):
        assert all_finite(ckpt[key]), key
    rows = metrics(run_dir)
    assert [r["iteration"] for r in rows] == list(range(failed_at))
    assert_logged_finite(rows)
    for row in rows[1:]:  # what was logged and saved passes the guard
        check_diverged("a logged row", **grpo_dt.divergence_bounds(row, -3.0))
    assert f"iter {failed_at}/" not in out.stdout


def test_ppo_resumed_at_a_diverging_learning_rate_stops_with_one_line_and_keeps_the_last_good_checkpoint(tmp_path):
    pre = save_tiny(tmp_path / "pre.pt", tiny_model())
    run_dir = tmp_path / "ppo"
    out = run("ppo_dt.py", [*PPO_TINY, "--pretrained-path", pre, "--iterations", "2", "--run-dir", str(run_dir)],
              tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    good = (run_dir / "checkpoint.pt").read_bytes()
    out = run("ppo_dt.py", [*PPO_TINY, "--pretrained-path", pre, "--iterations", "6", "--run-dir", str(run_dir),
                            "--resume", "--learning-rate", DIVERGING_LR], tmp_path)  # fmt: skip
    failed_at = stopped_at(one_error_line(out))
    assert failed_at >= 3  # measured: 3, entropy -5e5 after the first update at this rate
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["iteration"] == failed_at - 1 and all_finite(ckpt["model_state"]) and all_finite(ckpt["value_state"])
    if failed_at == 3:
        assert (run_dir / "checkpoint.pt").read_bytes() == good  # iteration 2's, untouched
    rows = metrics(run_dir)
    assert [r["iteration"] for r in rows] == list(range(failed_at))
    assert_logged_finite(rows)
    assert f"iter {failed_at}/" not in out.stdout


# A healthy run at the presets (sizes shrunk: fewer, shorter sub-trajectories, smaller batches) never trips it.
# Its logged KL, entropy and ratio must also stay well inside the bounds, not just inside them.
@pytest.mark.parametrize("script, flags", [
    (grpo_dt, ["--n-traj-sample", "2", "--n-reset-points", "2", "--group-size", "4", "--l-eval", "20",
               "--n-batch", "16", "--sub-buffer-size", "64", "--eval-episodes", "1", "--iterations", "4"]),
    (ppo_dt, ["--k-ppo", "2", "--n-batch", "8", "--n-updates", "4", "--value-hidden", "32", "--eval-episodes", "1",
              "--iterations", "4"]),
], ids=["grpo_dt", "ppo_dt"])  # fmt: skip
def test_a_healthy_run_at_the_presets_never_trips_the_divergence_guard(tmp_path, script, flags):
    pre = save_tiny(tmp_path / "pre.pt", tiny_model())
    run_dir = tmp_path / "run"
    out = run(f"{script.__name__}.py", ["--env-id", "hopper-random-v2", "--pretrained-path", pre, *flags,
                                        "--run-dir", str(run_dir), "--no-cuda"], tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    rows = metrics(run_dir)[1:]
    assert len(rows) == 4 and all("train/entropy" in r for r in rows)
    for row in rows:
        for name, (value, low, high) in script.divergence_bounds(row, -3.0).items():
            assert well_inside(value, low, high), (row["iteration"], name, value, low, high)
