"""Speed and structure work must not change what is computed: seeded tiny runs equal metrics recorded before it.

The reference files in tests/data were written by the code as it was before a change meant to keep every
number: the GRPO-DT and PPO-DT files before the rollout, evaluation and update paths were made faster (commit
a267163), the other scripts' files (and two GRPO-DT runs through its ablation branches) before the scripts'
shared bookkeeping and pieces moved into common/ (commit 22fd617); tests/data/README.md has the commands.
Each run here repeats one of those commands on the current tree and every metric the reference row holds must
be equal exactly (float equality, not approx): the same seed gives bitwise-equal runs on one machine, and the
changed code keeps the order of every floating-point operation. Keys a later version adds are ignored;
wall-clock keys (time/*) were left out of the references.

The runs pin the floating-point path, so that the references hold on any x86 CPU, Intel or AMD, AVX2 or
AVX-512 (``PINNED``): MKL's conditional numerical reproducibility mode ``MKL_CBWR=COMPATIBLE`` (its
matrix products take the same code path on every x86 CPU), ATen's ``default`` kernels instead of the
AVX2 / AVX-512 ones it would pick by CPU, and 2 intra-op threads (MKL and ATen split a product or a
reduction by thread count, and the split changes its rounding). Measured on this project's 2-core AMD
EPYC (AVX2): unpinned, about 70 values per file differ from the pinned ones, so the pin does choose the
kernels; pinned, commit a267163 gave the same files twice and the current tree gives them again.

numpy dispatches by CPU too, and neither MKL's mode nor ATen's reaches it: on a 2-core AMD EPYC with AVX-512
(2026-12-25) GRPO-DT's ``sub/reward_group_std`` and ``sub/advantage_abs_mean`` (a numpy std and mean over
float64) came out one unit in the last place away from the references in two files, while every torch value
was equal. ``NPY_DISABLE_CPU_FEATURES`` keeps numpy's loops at AVX2, the path the references were recorded on
(an AVX2 machine runs it unchanged); with it the ten files are equal on that machine again.
"""

import json
import os
import shutil
import subprocess
import sys

import pytest
import torch

from common.datasets import generate_dataset

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "tests", "data")
CHECKPOINT = "speed_reference_pretrained.pt"  # a tiny DT pretrained on generated hopper-random data

GRPO = ["--env-id", "hopper-random-v2", "--n-traj-sample", "2", "--n-reset-points", "2", "--group-size", "4",
        "--l-traj", "3", "--l-eval", "10", "--n-batch", "8", "--n-updates", "2", "--eval-episodes", "2",
        "--delta-r", "0.0", "--iterations", "3", "--no-cuda"]  # fmt: skip
PPO = ["--env-id", "hopper-random-v2", "--k-ppo", "2", "--n-batch", "4", "--c-train", "5", "--n-updates", "2",
       "--eval-episodes", "2", "--value-hidden", "16", "--c-online", "2", "--iterations", "3", "--no-cuda"]  # fmt: skip
Q_GRPO = ["--env-id", "hopper-random-v2", "--n-traj-sample", "2", "--n-score-points", "2", "--group-size", "4",
          "--n-batch", "8", "--n-updates", "2", "--eval-episodes", "2", "--critic-steps", "5", "--critic-batch", "16",
          "--critic-hidden", "32", "--delta-r", "0.0", "--critic-pretrain-steps", "20", "--generated-steps", "2000",
          "--iterations", "3", "--no-cuda"]  # fmt: skip
ODT_TD3 = ["--env-id", "hopper-random-v2", "--generated-steps", "2000", "--hidden-size", "16", "--n-layer", "1",
           "--n-head", "1", "--batch-size", "8", "--context", "5", "--pretrain-updates", "4", "--log-every", "2",
           "--actor-steps", "2", "--eval-episodes", "2", "--min-env-steps", "40", "--replay-size", "50",
           "--warmup-steps", "10", "--iterations", "3", "--no-cuda"]  # fmt: skip
IQL = ["--env-id", "hopper-random-v2", "--generated-steps", "2000", "--batch-size", "8", "--critic-pretrain-steps",
       "4", "--log-every", "2", "--updates-per-iter", "3", "--eval-episodes", "2", "--min-env-steps", "40",
       "--replay-size", "50", "--warmup-steps", "10", "--critic-hidden", "16", "--iterations", "3",
       "--no-cuda"]  # fmt: skip
PRETRAIN = ["--env-id", "hopper-random-v2", "--hidden-size", "16", "--n-layer", "1", "--n-head", "1", "--batch-size",
            "8", "--context", "4", "--generated-steps", "600", "--eval-every", "10", "--eval-episodes", "2",
            "--log-every", "5", "--warmup-steps", "5", "--num-updates", "20", "--no-cuda"]  # fmt: skip
PINNED = {
    "MKL_CBWR": "COMPATIBLE",
    "ATEN_CPU_CAPABILITY": "default",
    "OMP_NUM_THREADS": "2",
    # numpy's own loops (a std, a mean of float64 rewards) no further than AVX2: names of numpy 2.4, the pinned one;
    # a name this CPU lacks is ignored
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",
}
"""The same kernels on every x86 CPU (see the module docstring); the references were recorded with these."""
# The tiny checkpoint was pretrained on generated hopper-random data (20000 steps, seed 1) and names that file;
# q_grpo_dt.py's critic reads the file a checkpoint names when it exists (offline_dataset_path), else generates
# --generated-steps. The file existed where the reference was recorded, so the run gets it here explicitly (written
# into the test's own folder): without it the critic read 2000 other steps, and the test passed only on a machine
# that still held the recording's /tmp.
CHECKPOINT_DATA = ("hopper-random-v2", 20000, 1)
READS_CHECKPOINT_DATA = {"q_grpo_dt_reference_metrics.jsonl"}
RUNS = {  # reference file -> (script, flags, starts from the tiny pretrained checkpoint)
    "grpo_dt_reference_metrics.jsonl": ("grpo_dt.py", GRPO, True),
    # context 3 (left-padded windows, shifting) and the environments in 2 worker processes
    "grpo_dt_reference_metrics_c3_workers2.jsonl": (
        "grpo_dt.py",
        [*GRPO, "--c-online", "3", "--num-workers", "2"],
        True,
    ),
    "ppo_dt_reference_metrics.jsonl": ("ppo_dt.py", PPO, True),
    # the ablation branches: full trajectories as groups, hindsight relabeling, token ratio; uniform reset points,
    # inconsistent states, the geometric ratio with dual clipping
    "grpo_dt_ablations_reference_metrics.jsonl": (
        "grpo_dt.py",
        [*GRPO, "--full-trajectory", "--hindsight-relabel", "--ratio", "token"],
        True,
    ),
    "grpo_dt_uniform_reference_metrics.jsonl": (
        "grpo_dt.py",
        [*GRPO, "--reset-sampling", "uniform", "--inconsistent-states", "--ratio", "geometric", "--dual-clip", "3.0"],
        True,
    ),  # fmt: skip
    "q_grpo_dt_reference_metrics.jsonl": ("q_grpo_dt.py", Q_GRPO, True),
    "odt_td3_reference_metrics.jsonl": ("odt_td3.py", ODT_TD3, False),
    "odt_td3_odt_mode_reference_metrics.jsonl": ("odt_td3.py", [*ODT_TD3, "--mode", "odt"], False),
    "iql_reference_metrics.jsonl": ("iql.py", IQL, True),
    "pretrain_dt_reference_metrics.jsonl": ("pretrain_dt.py", PRETRAIN, False),
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """All reference commands at once (in parallel: the test stays fast), -> {reference file: metric rows}."""
    tmp = tmp_path_factory.mktemp("reference_runs")
    ckpt = str(tmp / CHECKPOINT)
    shutil.copy(os.path.join(DATA, CHECKPOINT), ckpt)
    env = {**os.environ, **PINNED, "PUREDT_CACHE_DIR": str(tmp / "cache")}
    named = torch.load(ckpt, map_location="cpu", weights_only=False)["dataset_source"]
    assert "{}_uniform-random_{}steps_seed{}.hdf5".format(*CHECKPOINT_DATA) in named  # the file it names is this one
    data = str(tmp / "checkpoint_data.hdf5")
    generate_dataset(CHECKPOINT_DATA[0], data, *CHECKPOINT_DATA[1:], progress=False)
    procs = {}  # 10 small runs on 2 cores: about a minute
    for name, (script, flags, pretrained) in RUNS.items():
        start = ["--pretrained-path", ckpt] if pretrained else []
        start += ["--dataset-path", data] if name in READS_CHECKPOINT_DATA else []
        cmd = [sys.executable, os.path.join(ROOT, script), *flags, *start, "--run-dir", str(tmp / name)]
        procs[name] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                       env=env)  # fmt: skip
    rows = {}
    for name, proc in procs.items():
        out, err = proc.communicate()
        assert proc.returncode == 0, out[-2000:] + err[-3000:]
        with open(tmp / name / "metrics.jsonl") as f:
            rows[name] = [json.loads(r) for r in f]
    return rows


@pytest.mark.parametrize("name", list(RUNS))
def test_seeded_run_equals_the_reference_recorded_before_the_change(runs, name):
    with open(os.path.join(DATA, name)) as f:
        reference = [json.loads(r) for r in f]
    got = runs[name]
    step = "update" if "update" in reference[0] else "iteration"  # pretraining's rows are per update
    assert [r[step] for r in got] == [r[step] for r in reference]
    assert max(len(r) for r in reference) > 8  # the rows hold the update statistics, not only the score
    for ref_row, row in zip(reference, got):
        missing = sorted(set(ref_row) - set(row))
        assert not missing, f"{step} {ref_row[step]}: keys gone: {missing}"
        differ = {k: (v, row[k]) for k, v in ref_row.items() if row[k] != v}
        assert not differ, f"{name} {step} {ref_row[step]}: (reference, now) {differ}"


def test_context_window_shift_equals_the_roll_it_replaces():
    """push_step shifts by slicing; the values must be those of the torch.roll it replaced, for c = 1 and c > 1."""
    import numpy as np
    import torch

    from common.model import ContextWindow

    rng = np.random.default_rng(0)
    for c in (1, 3):
        w = ContextWindow(5, c, 4, 2)
        bufs = ("states", "actions", "rtg", "timesteps", "mask")
        w.start(np.arange(5), rng.normal(size=(5, 4)), rng.normal(size=5))
        ref = {k: getattr(w, k).clone() for k in bufs}
        for step in range(7):
            idx = np.flatnonzero(rng.random(5) < 0.7)
            s, r, a = rng.normal(size=(len(idx), 4)), rng.normal(size=len(idx)), rng.normal(size=(len(idx), 2))
            w.push_action(idx, a)
            w.push_step(idx, s, r)
            t = torch.as_tensor(idx)
            ref["actions"][t, -1] = torch.as_tensor(a, dtype=torch.float32)
            next_t = ref["timesteps"][t, -1] + 1
            for k in bufs:
                ref[k][t] = torch.roll(ref[k][t], shifts=-1, dims=1)
            ref["states"][t, -1] = torch.as_tensor(s, dtype=torch.float32)
            ref["actions"][t, -1] = 0.0
            ref["rtg"][t, -1, 0] = torch.as_tensor(r, dtype=torch.float32)
            ref["timesteps"][t, -1] = next_t
            ref["mask"][t, -1] = True
            for k in bufs:
                assert torch.equal(getattr(w, k), ref[k]), (c, step, k)
        assert int(w.timesteps.max()) > 0 and bool(w.mask.any())
