"""User mistakes and accidents end in one line on stderr, a non-zero exit and nothing lost on disk.

A flag that contradicts the checkpoint it finetunes, a checkpoint with non-finite arrays or a zero state
standard deviation, a head count that does not divide the width, more workers than environments, a full disk
while saving: each was a traceback or a silently wrong run before these checks. (Run directories and Ctrl-C:
tests/test_run_dirs.py.)
"""

import errno
import json
import os
import subprocess
import sys

import helpers
import numpy as np
import pytest
import torch
from helpers import HOPPER, ROOT, one_line_error, script_env

from common.checkpoint import NonFiniteError, SaveError, checkpoint_problem, load_checkpoint, save_checkpoint
from common.model import DecisionTransformer, DTConfig

FINETUNING = ("grpo_dt.py", "ppo_dt.py", "q_grpo_dt.py")
TINY = {
    **helpers.TINY,
    # no shape flags: odt_td3.py takes its model's shape from --pretrained-path (what a user did not give is tested)
    "odt_td3.py": ["--mode", "odt", "--generated-steps", "2000", "--batch-size", "8", "--pretrain-updates", "4",
                   "--log-every", "2", "--actor-steps", "2", "--eval-episodes", "2", "--min-env-steps", "40",
                   "--replay-size", "50", "--warmup-steps", "10"],
    "pretrain_dt.py": [*helpers.TINY["pretrain_dt.py"], "--num-updates", "4"],
}  # fmt: skip
PATCHED_RUN = "import runpy, sys\nsys.argv = {argv!r}\nrunpy.run_path(sys.argv[0], run_name='__main__')\n"


def run(script, extra, run_dir, cache, pretrained=None, patch=""):
    """The script as a user runs it; ``patch``: Python run first in the same process (an accident to simulate)."""
    argv = [os.path.join(ROOT, script), *HOPPER, *TINY[script], "--no-cuda",
            "--run-dir", str(run_dir), *extra] + (["--pretrained-path", pretrained] if pretrained else [])  # fmt: skip
    cmd = [sys.executable, "-c", patch + PATCHED_RUN.format(argv=argv)] if patch else [sys.executable, *argv]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=script_env(cache))


def tiny_model():
    torch.manual_seed(0)
    return DecisionTransformer(DTConfig(11, 3, hidden_size=16, n_layer=1, n_head=1, max_length=5))


def save_tiny(path, **changes):
    """A tiny hopper checkpoint, as conftest's, with some entries replaced."""
    entries = dict(state_mean=np.zeros(11, np.float32), state_std=np.ones(11, np.float32), rtg_scale=1e-3,
                   eval_rtg=3600, eval_context=1, dataset="hopper-random-v2", dataset_source="test",
                   finished=True)  # fmt: skip
    save_checkpoint(str(path), tiny_model(), **entries)
    ckpt = torch.load(path, weights_only=False)
    ckpt.update(changes)
    torch.save(ckpt, path)  # as an older version, or another tool, could have written it
    return str(path)


# ---- a flag that contradicts the checkpoint is an error; what the checkpoint decides is recorded ----------------


@pytest.mark.parametrize(
    "script, flags, expected",
    [("odt_td3.py", ["--hidden-size", "128"], "--hidden-size 128 contradicts --pretrained-path {}, which has "
                                              "hidden_size 16"),
     ("odt_td3.py", ["--n-layer", "4"], "--n-layer 4 contradicts --pretrained-path {}, which has n_layer 1"),
     ("iql.py", ["--context", "20"], "--context 20 contradicts --pretrained-path {}, which has context 5"),
     ("grpo_dt.py", ["--rtg-scale", "0.01"], "--rtg-scale 0.01 contradicts --pretrained-path {}, which has "
                                             "rtg_scale 0.001")],
)  # fmt: skip
def test_a_flag_that_contradicts_the_checkpoint_is_one_line(script, flags, expected, tiny_checkpoint, tmp_path, cache):
    """Failed before: odt_td3.py ran the checkpoint's 16-wide model and recorded --hidden-size 128 in config.json."""
    extra = ["--activation", "silu"] if script == "odt_td3.py" else []  # the tiny checkpoint's (see below)
    line = one_line_error(run(script, ["--iterations", "1", *extra, *flags], tmp_path / "run", cache, tiny_checkpoint))
    assert line == f"error: {expected.format(tiny_checkpoint)}: drop the flag (the checkpoint decides it) or pass " \
                   "another checkpoint"  # fmt: skip
    assert not (tmp_path / "run").exists()


def test_odt_records_the_checkpoints_shape_not_its_defaults(tiny_checkpoint, tmp_path, cache):
    """Failed before: config.json said hidden_size 512, n_layer 4, n_head 4 (the defaults) for a 16-wide, 1-layer
    model. A flag equal to the checkpoint's value is no contradiction."""
    run_dir = tmp_path / "run"
    out = run("odt_td3.py", ["--iterations", "1", "--n-head", "1", "--activation", "silu"], run_dir, cache,
              tiny_checkpoint)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    config = json.loads((run_dir / "config.json").read_text())
    assert (config["hidden_size"], config["n_layer"], config["n_head"], config["context"]) == (16, 1, 1, 5)
    ck = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ck["model_config"]["hidden_size"] == 16 and ck["args"]["hidden_size"] == 16


# ---- a checkpoint's every float array is finite, its state_std positive; the iteration-0 score finite -----------


@pytest.mark.parametrize(
    "script, entry",
    [("grpo_dt.py", "state_mean"), ("grpo_dt.py", "state_std"), ("ppo_dt.py", "state_std"),
     ("q_grpo_dt.py", "state_mean"), ("odt_td3.py", "state_std"), ("iql.py", "state_std")],
)  # fmt: skip
def test_a_checkpoint_with_nan_statistics_or_a_zero_std_is_one_line(script, entry, tmp_path, cache):
    """Failed before: a traceback ("Probabilities contain NaN") and NaN rows in metrics.jsonl."""
    if entry == "state_mean":
        bad, expected = np.where(np.arange(11) == 2, np.nan, 0.0).astype(np.float32), "'state_mean' is not finite"
    else:
        bad, expected = np.where(np.arange(11) == 3, 0.0, 1.0).astype(np.float32), "'state_std' is not positive at " \
                                                                                   "index 3 (0.0)"  # fmt: skip
    path = save_tiny(tmp_path / "pre.pt", **{entry: bad})
    extra = ["--activation", "silu"] if script == "odt_td3.py" else []
    line = one_line_error(run(script, ["--iterations", "1", *extra], tmp_path / "run", cache, path))
    assert line == f"error: --pretrained-path {path}: {expected}; this checkpoint cannot be used"
    assert not (tmp_path / "run").exists()


def test_load_checkpoint_checks_every_float_array(tmp_path):
    """Not only model_state: optimizer states, statistics, any array but the rollout buffers."""
    good = save_tiny(tmp_path / "good.pt")
    assert checkpoint_problem(torch.load(good, weights_only=False)) is None
    optimizer = {"state": {0: {"exp_avg": torch.tensor([1.0, float("inf")])}}, "param_groups": []}
    path = save_tiny(tmp_path / "opt.pt", optimizer=optimizer, replay=[{"rewards": np.array([np.nan])}])
    with pytest.raises(NonFiniteError, match=r"opt\.pt: 'optimizer.state.0.exp_avg' is not finite; this checkpoint"):
        load_checkpoint(path)
    path = save_tiny(tmp_path / "std.pt", state_std=np.full(11, -1.0))
    with pytest.raises(NonFiniteError, match=r"'state_std' is not positive at index 0, 1, 2, 3, 4 \(-1.0\)"):
        load_checkpoint(path)
    path = save_tiny(tmp_path / "replay.pt", replay=[{"rewards": np.array([np.nan])}])  # rollout data: not scanned
    assert load_checkpoint(path)[1]["replay"][0]["rewards"].shape == (1,)


NAN_REWARDS = """
import numpy as np
import common.state
step = common.state.BatchEnv.step
def nan_rewards(self, actions):
    obs, reward, terminated, truncated = step(self, actions)
    return obs, np.where(terminated | truncated, np.nan, reward), terminated, truncated  # at an episode's end
common.state.BatchEnv.step = nan_rewards
"""


@pytest.mark.parametrize("script", FINETUNING)
def test_a_non_finite_iteration_0_score_is_one_line_and_not_logged(script, tiny_checkpoint, tmp_path, cache):
    """Environments whose last reward of an episode is NaN (a patch: deterministic, and no NaN reaches an action).
    Failed before: the scripts logged a NaN score at iteration 0 and stopped only at iteration 1."""
    run_dir = tmp_path / "run"
    out = run(script, ["--iterations", "2"], run_dir, cache, tiny_checkpoint, patch=NAN_REWARDS)
    line = one_line_error(out)
    assert line.startswith("error: non-finite ") and " at iteration 0; stopped without saving" in line
    rows = (run_dir / "metrics.jsonl").read_text().splitlines() if (run_dir / "metrics.jsonl").exists() else []
    assert not any("NaN" in r for r in rows) and not (run_dir / "checkpoint.pt").exists()


# ---- arguments that would end in an AssertionError deep inside ----------------------------------------------------


@pytest.mark.parametrize("script", ["pretrain_dt.py", "odt_td3.py"])
def test_a_width_that_the_heads_do_not_divide_is_one_line(script, tmp_path, cache):
    """Failed before: AssertionError in common/model.py (after the data had loaded)."""
    line = one_line_error(run(script, ["--hidden-size", "30", "--n-head", "4"], tmp_path / "run", cache))
    assert line == "error: --hidden-size 30 must be a multiple of --n-head 4 (each attention head gets --hidden-size " \
                   "/ --n-head dimensions)"  # fmt: skip
    assert not (tmp_path / "run").exists()


def test_more_workers_than_environments_is_one_line(tiny_checkpoint, tmp_path, cache):
    """2 x 2 x 4 = 16 sub-trajectory environments. Failed before: AssertionError in common/state.py's BatchEnv."""
    out = run("grpo_dt.py", ["--iterations", "1", "--num-workers", "17"], tmp_path / "run", cache, tiny_checkpoint)
    line = one_line_error(out)
    assert line == "error: --num-workers 17 is more than the 16 environments it splits (--n-traj-sample x " \
                   "--n-reset-points x --group-size)"  # fmt: skip


# ---- a full disk while saving ----------------------------------------------------------------------------------


def full_disk(after: int, error: str) -> str:
    """A patch: torch.save writes part of the file and raises ``error`` from its ``after``-th call on."""
    return f"""
import errno, torch
real_save, calls = torch.save, [0]
def save(obj, f, *args, **kwargs):
    calls[0] += 1
    if calls[0] < {after}:
        return real_save(obj, f, *args, **kwargs)
    with open(f, "wb") as out:
        out.write(b"half a checkpoint")
    raise {error}
torch.save = save
"""


ENOSPC = 'OSError(errno.ENOSPC, "No space left on device")'
TORCH_ENOSPC = 'RuntimeError("[enforce fail at inline_container.cc:603] . unexpected pos 64 vs 0")'  # what torch says


@pytest.mark.parametrize("error", [ENOSPC, TORCH_ENOSPC])
def test_a_full_disk_while_saving_is_one_line_and_keeps_the_last_checkpoint(error, tiny_checkpoint, tmp_path, cache):
    """Failed before: a RuntimeError traceback, and checkpoint.pt.tmp left behind."""
    run_dir = tmp_path / "run"
    out = run("grpo_dt.py", ["--iterations", "3", "--save-every", "1"], run_dir, cache, tiny_checkpoint,
              patch=full_disk(2, error))  # fmt: skip
    line = one_line_error(out)
    reason = "No space left on device" if error == ENOSPC else "[enforce fail at inline_container.cc:603]"
    assert line.startswith(f"error: cannot write {run_dir / 'checkpoint.pt'}: {reason}")
    assert line.endswith("; the previous checkpoint there is kept (free some space, then --resume)")
    assert sorted(os.listdir(run_dir)) == ["checkpoint.pt", "config.json", "metrics.jsonl"]  # no .tmp
    assert torch.load(run_dir / "checkpoint.pt", weights_only=False)["iteration"] == 1


def test_save_checkpoint_removes_its_tmp_file_on_any_failure(tmp_path, monkeypatch):
    path = str(tmp_path / "ck.pt")
    save_checkpoint(path, tiny_model(), iteration=1)
    good = open(path, "rb").read()

    def fails(error):
        def save(obj, f, *args, **kwargs):
            open(f, "wb").write(b"half")
            raise error

        return save

    monkeypatch.setattr(torch, "save", fails(OSError(errno.ENOSPC, "No space left on device")))
    with pytest.raises(SaveError) as caught:
        save_checkpoint(path, tiny_model(), iteration=2)
    assert str(caught.value) == f"error: cannot write {path}: No space left on device; the previous checkpoint " \
                                "there is kept (free some space, then --resume)"  # fmt: skip
    assert os.listdir(tmp_path) == ["ck.pt"] and open(path, "rb").read() == good
    monkeypatch.setattr(torch, "save", fails(KeyboardInterrupt()))  # Ctrl-C mid-write: interrupted as it is
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, tiny_model(), iteration=2)
    assert os.listdir(tmp_path) == ["ck.pt"] and open(path, "rb").read() == good
    monkeypatch.setattr(torch, "save", fails(OSError(errno.ENOSPC, "No space left on device")))
    with pytest.raises(SaveError, match="no checkpoint was saved"):
        save_checkpoint(str(tmp_path / "new.pt"), tiny_model(), iteration=1)
    assert os.listdir(tmp_path) == ["ck.pt"]


@pytest.mark.parametrize("script", FINETUNING)
@pytest.mark.parametrize(
    "flags, message",
    [(["--protocol-context", "2"], "go together"), (["--protocol-context", "6", "--protocol-rtg", "3600"], "K = 5"),
     (["--protocol-context", "0", "--protocol-rtg", "3600"], "at least 1")],
)  # fmt: skip
def test_protocol_flag_mistakes_are_one_line_errors_before_any_work(script, flags, message, tiny_checkpoint, tmp_path):
    """The study's protocol flags, wrong for the model given (its context K is 5) or given half: one line, nothing
    written, in every finetuning script that takes a pretrained DT."""
    out = run(script, flags, tmp_path / "r", tmp_path / "cache", pretrained=tiny_checkpoint)
    line = one_line_error(out)
    assert line.startswith("error: ") and message in line
    assert not (tmp_path / "r" / "metrics.jsonl").exists()
