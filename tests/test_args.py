"""Arguments are validated once presets are resolved, before any work.

Each nonsense value is one line naming its flag; a script given one exits non-zero with that line
and writes nothing (no run directory, no generated data, no pretraining in the cache). Before this,
about ten of these ended in raw tracebacks and others exited 0 doing nothing.
"""

import os

import pytest
import tyro
from helpers import HOPPER, run_script, script_env

import grpo_dt
import odt_td3
import ppo_dt
import pretrain_dt
import q_grpo_dt
from common.runs import UserError

MODULES = {"grpo_dt": grpo_dt, "ppo_dt": ppo_dt, "q_grpo_dt": q_grpo_dt, "odt_td3": odt_td3, "pretrain_dt": pretrain_dt}

NONSENSE = [
    ("grpo_dt", ["--group-size", "1"], "--group-size must be at least 2"),
    ("grpo_dt", ["--n-batch", "0"], "--n-batch must be positive"),
    ("grpo_dt", ["--n-batch", "-4"], "--n-batch must be positive"),
    ("grpo_dt", ["--iterations", "0"], "--iterations must be positive"),
    ("grpo_dt", ["--iterations", "-3"], "--iterations must be positive"),
    ("grpo_dt", ["--n-updates", "0"], "--n-updates must be positive"),
    ("grpo_dt", ["--n-traj-sample", "0"], "--n-traj-sample must be positive"),
    ("grpo_dt", ["--n-reset-points", "0"], "--n-reset-points must be positive"),
    ("grpo_dt", ["--n-full", "0"], "--n-full must be positive"),
    ("grpo_dt", ["--eval-episodes", "0"], "--eval-episodes must be positive"),
    ("grpo_dt", ["--save-every", "0"], "--save-every must be positive"),
    ("grpo_dt", ["--l-traj", "0"], "--l-traj must be positive"),
    ("grpo_dt", ["--l-eval", "-1"], "--l-eval must be >= 0"),
    ("grpo_dt", ["--c-online", "0"], "--c-online must be positive"),
    ("grpo_dt", ["--clip-eps", "0"], "--clip-eps must be in (0, 1)"),
    ("grpo_dt", ["--clip-eps", "1"], "--clip-eps must be in (0, 1)"),
    ("grpo_dt", ["--gamma", "0"], "--gamma must be in (0, 1]"),
    ("grpo_dt", ["--gamma", "1.01"], "--gamma must be in (0, 1]"),
    ("grpo_dt", ["--learning-rate", "nan"], "--learning-rate must be positive"),
    ("grpo_dt", ["--kappa-init", "0"], "--kappa-init must be positive"),
    ("ppo_dt", ["--k-ppo", "0", "--replay-size", "8"], "--k-ppo must be positive"),  # replay: 4 K_PPO otherwise
    ("ppo_dt", ["--n-batch", "0"], "--n-batch must be positive"),
    ("ppo_dt", ["--iterations", "0"], "--iterations must be positive"),
    ("ppo_dt", ["--n-updates", "0"], "--n-updates must be positive"),
    ("ppo_dt", ["--c-train", "0"], "--c-train must be positive"),
    ("ppo_dt", ["--clip-eps", "1.5"], "--clip-eps must be in (0, 1)"),
    ("ppo_dt", ["--gamma", "-0.5"], "--gamma must be in (0, 1]"),
    ("ppo_dt", ["--gae-lambda", "1.5"], "--gae-lambda must be in [0, 1]"),
    ("ppo_dt", ["--save-every", "-1"], "--save-every must be positive"),
    ("q_grpo_dt", ["--group-size", "1"], "--group-size must be at least 2"),
    ("q_grpo_dt", ["--n-batch", "0"], "--n-batch must be positive"),
    ("q_grpo_dt", ["--n-score-points", "0"], "--n-score-points must be positive"),
    ("q_grpo_dt", ["--iterations", "0"], "--iterations must be positive"),
    ("q_grpo_dt", ["--critic-batch", "0"], "--critic-batch must be positive"),
    ("q_grpo_dt", ["--clip-eps", "0"], "--clip-eps must be in (0, 1)"),
    ("q_grpo_dt", ["--critic-gamma", "1.5"], "--critic-gamma must be in (0, 1]"),
    ("odt_td3", ["--iterations", "-1"], "--iterations must be >= 0"),  # 0: a pretraining alone (--pretraining-from)
    ("odt_td3", ["--batch-size", "0"], "--batch-size must be positive"),  # one line: the pretraining's follows it
    ("odt_td3", ["--pretrain-batch-size", "0"], "--pretrain-batch-size must be positive"),
    ("odt_td3", ["--learning-rate", "0"], "--learning-rate must be positive"),
    ("odt_td3", ["--context", "0", "--eval-context", "1"], "--context must be positive"),  # eval: min(5, context)
    ("odt_td3", ["--eval-context", "0"], "--eval-context must be positive"),
    ("odt_td3", ["--actor-steps", "0"], "--actor-steps must be positive"),
    ("odt_td3", ["--eval-episodes", "0"], "--eval-episodes must be positive"),
    ("odt_td3", ["--eval-every", "0"], "--eval-every must be positive"),
    ("odt_td3", ["--gamma", "0"], "--gamma must be in (0, 1]"),
    ("odt_td3", ["--pretrain-updates", "-1"], "--pretrain-updates must be >= 0"),
    ("pretrain_dt", ["--num-updates", "0"], "--num-updates must be positive"),
    ("pretrain_dt", ["--batch-size", "0"], "--batch-size must be positive"),
    ("pretrain_dt", ["--context", "0"], "--context must be positive"),
    ("pretrain_dt", ["--eval-every", "0"], "--eval-every must be positive"),
    ("pretrain_dt", ["--save-every", "0"], "--save-every must be positive"),
    ("pretrain_dt", ["--eval-episodes", "0"], "--eval-episodes must be positive"),
    ("pretrain_dt", ["--dropout", "1"], "--dropout must be in [0, 1)"),
]  # fmt: skip


def resolved(name, flags, env_id="hopper-random-v2"):
    module = MODULES[name]
    return module, module.resolve(tyro.cli(module.Args, args=["--env-id", env_id, *flags]))


@pytest.mark.parametrize("name,flags,message", NONSENSE)
def test_each_nonsense_value_is_one_line_naming_its_flag(name, flags, message):
    module, args = resolved(name, flags)
    with pytest.raises(UserError) as e:
        module.validate_args(args)
    value = getattr(args, flags[0][2:].replace("-", "_"))
    assert "\n" not in str(e.value)
    assert str(e.value).startswith(message) and str(e.value).endswith(f"got {value}")


def test_several_nonsense_values_give_one_line_each():
    module, args = resolved("grpo_dt", ["--group-size", "1", "--n-batch", "0", "--gamma", "2"])
    with pytest.raises(UserError) as e:
        module.validate_args(args)
    assert sorted(str(e.value).splitlines()) == [
        "--gamma must be in (0, 1], got 2.0",
        "--group-size must be at least 2 (one member has no group standard deviation), got 1",
        "--n-batch must be positive, got 0",
    ]


@pytest.mark.parametrize("name", sorted(MODULES))
def test_every_paper_preset_passes(name):
    """The checks reject nonsense, not the paper's values (gamma 1.0 on AntMaze, L_eval 30 on pen, ...)."""
    presets = MODULES[name].PRESETS
    for env_id in presets:
        module, args = resolved(name, [], env_id)
        module.validate_args(args)
    assert len(presets) >= 15


@pytest.mark.parametrize(
    "script,flags",
    [("grpo_dt.py", ["--group-size", "1"]), ("ppo_dt.py", ["--iterations", "0"]), ("q_grpo_dt.py", ["--n-batch", "0"]),
     ("odt_td3.py", ["--context", "0", "--eval-context", "1"]), ("pretrain_dt.py", ["--num-updates", "0"])],
)  # fmt: skip
def test_a_script_exits_with_one_line_before_any_work(script, flags, tmp_path):
    """No --pretrained-path: without the check, the finetuning scripts would pretrain first (into the cache)."""
    out = run_script(script, [*HOPPER, "--run-dir", str(tmp_path / "run"), "--no-cuda", *flags],
                     script_env(tmp_path / "cache"))  # fmt: skip
    assert out.returncode != 0
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {flags[0]} must"), out.stderr[-3000:]
    assert lines[0].endswith(f"got {flags[1]}")
    assert out.stdout == ""
    assert os.listdir(tmp_path) == []  # no run directory, no cache
