"""What several test files share: each script's tiny settings, running a script as a user runs it, a saturated policy.

Imported by the test files as ``helpers`` (pytest puts tests/ on the path); fixtures live in conftest.py.
"""

import json
import os
import subprocess
import sys

import numpy as np
import torch

from common.model import DecisionTransformer, DTConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HOPPER = ["--env-id", "hopper-random-v2"]
# One dataset name per environment family, for the tests that cover every family.
NAMES = {
    "hopper": "hopper-random-v2",
    "walker2d": "walker2d-random-v2",
    "ant": "ant-random-v2",
    "door": "door-human-v1",
    "hammer": "hammer-human-v1",
    "pen": "pen-human-v1",
    "antmaze": "antmaze-umaze-v2",
}
# Tiny settings of each script: seconds on 2 CPU cores, on generated hopper-random data or on the conftest's tiny
# checkpoint (hidden 16, 1 layer, 1 head, max_length 5). A test that needs another value appends that flag after
# these (the last one given wins).
TINY = {
    "pretrain_dt.py": ["--hidden-size", "16", "--n-layer", "1", "--n-head", "1", "--batch-size", "8", "--context", "4",
                       "--generated-steps", "600", "--eval-every", "4", "--eval-episodes", "2", "--log-every", "2",
                       "--warmup-steps", "5"],
    "grpo_dt.py": ["--n-traj-sample", "2", "--n-reset-points", "2", "--group-size", "4", "--l-traj", "3", "--l-eval",
                   "10", "--n-batch", "8", "--n-updates", "2", "--eval-episodes", "2", "--delta-r", "0.0"],
    "ppo_dt.py": ["--k-ppo", "2", "--n-batch", "4", "--c-train", "5", "--n-updates", "2", "--eval-episodes", "2",
                  "--value-hidden", "16", "--c-online", "2"],
    # the tiny checkpoint names no data file, so q_grpo_dt's critic data is a generated stand-in: keep it small
    "q_grpo_dt.py": ["--generated-steps", "2000", "--n-traj-sample", "2", "--n-score-points", "2", "--group-size",
                     "4", "--n-batch", "8", "--n-updates", "2", "--eval-episodes", "2", "--critic-steps", "5",
                     "--critic-batch", "16", "--critic-hidden", "32", "--delta-r", "0.0", "--critic-pretrain-steps",
                     "5"],
    "odt_td3.py": ["--generated-steps", "2000", "--hidden-size", "16", "--n-layer", "1", "--n-head", "1",
                   "--batch-size", "8", "--context", "5", "--pretrain-updates", "4", "--log-every", "2",
                   "--actor-steps", "2", "--eval-episodes", "2", "--min-env-steps", "40", "--replay-size", "50",
                   "--warmup-steps", "10"],
    "iql.py": ["--generated-steps", "2000", "--batch-size", "8", "--critic-pretrain-steps", "4", "--log-every", "2",
               "--updates-per-iter", "2", "--eval-episodes", "2", "--min-env-steps", "40", "--replay-size", "50",
               "--warmup-steps", "10", "--critic-hidden", "16"],
}  # fmt: skip


def script_env(cache, **more) -> dict:
    """os.environ with PUREDT_CACHE_DIR = ``cache`` (never the user's cache) and one BLAS thread (tiny matmuls: on
    a shared 2-core machine, 2 threads per process measured up to ~30x slower); ``more``: further variables."""
    return {**os.environ, "PUREDT_CACHE_DIR": str(cache), "OMP_NUM_THREADS": "1", **more}


def isolated_env(tmp_path) -> dict:
    """``script_env`` with every data folder (the cache, D4RL's, Minari's) under ``tmp_path``: no user data read."""
    return script_env(tmp_path / "cache", D4RL_DATASET_DIR=str(tmp_path / "d4rl"),
                      MINARI_DATASETS_PATH=str(tmp_path / "minari"))  # fmt: skip


def run_script(script, args, env) -> subprocess.CompletedProcess:
    """``python <script> <args>`` from the repository root, with ``env`` (``script_env``), output captured."""
    return subprocess.run([sys.executable, os.path.join(ROOT, script), *args], capture_output=True, text=True,
                          cwd=ROOT, env=env)  # fmt: skip


def ok(out) -> subprocess.CompletedProcess:
    """The run succeeded (else the failure shows its output's tail)."""
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    return out


def one_line_error(out) -> str:
    """The run failed with exactly one line on stderr, no traceback; returns that line."""
    assert out.returncode != 0, out.stdout[-2000:]
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr[-3000:]
    return lines[0]


def metrics_rows(run_dir) -> list[dict]:
    """The rows of a run's metrics.jsonl."""
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [json.loads(r) for r in f]


def assert_same(a, b, where=""):
    """Nested checkpoint contents equal exactly (tensors, arrays, numbers, containers)."""
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def saturated_model(state_dim, act_dim, seed=0, context=1, positive=False):
    """A policy in the regime NLL pretraining on actions at +-1 reaches: pre-tanh means 6-8, log_std -5.

    The head keeps (scaled-down) weights, so mu still depends on the input as a trained model's does.
    Signs are random, or all positive (Hopper then stays up for ~20 steps instead of 6-10).
    """
    torch.manual_seed(seed)
    cfg = DTConfig(state_dim, act_dim, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=context)
    model = DecisionTransformer(cfg).eval()
    with torch.no_grad():
        head = model.action_head
        head.weight.mul_(0.5)
        sign = torch.ones(act_dim) if positive else torch.where(torch.rand(act_dim) < 0.5, -1.0, 1.0)
        head.bias[:act_dim] = sign * (6.2 + 1.6 * torch.rand(act_dim))  # |mu| in [6, 8]
        head.bias[act_dim:] = -30.0  # squashed log_std: -5 + 3.5 (tanh(-30) + 1) = -5
    return model
