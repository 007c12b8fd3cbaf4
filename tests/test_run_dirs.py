"""Run directories lose nothing and record the truth; --resume is exact.

Every script goes through ``common.runs.prepare_run_dir`` before any work, so the refusals are
checked on every script; the exact-resume test runs each script interrupted + resumed against an
uninterrupted run and asks for bitwise equal metrics and weights.
"""

import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

import helpers
import pytest
import torch
from helpers import HOPPER, ROOT, ok, one_line_error, run_script, script_env

from common.runs import LOCK_FILE, UserError, apply_learning_rate, check_same_script, prepare_run_dir

SCRIPTS = ("pretrain_dt.py", "grpo_dt.py", "ppo_dt.py", "q_grpo_dt.py", "odt_td3.py")
FINETUNING = ("grpo_dt.py", "ppo_dt.py", "q_grpo_dt.py")
TINY = {**helpers.TINY, "odt_td3.py": [*helpers.TINY["odt_td3.py"], "--actor-update-interval", "2"]}
LENGTH = {"pretrain_dt.py": "--num-updates"}  # the others count --iterations


def flags(script, extra, run_dir):
    return [*HOPPER, *TINY[script], "--no-cuda", "--run-dir", str(run_dir), *extra]


def run(script, extra, run_dir, cache, pretrained=None):
    pretraining = ["--pretrained-path", pretrained] if script in FINETUNING and pretrained else []
    return run_script(script, [*flags(script, extra, run_dir), *pretraining], script_env(cache))


def metrics(run_dir):
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [{k: v for k, v in json.loads(r).items() if not k.startswith("time/")} for r in f]


def files(run_dir):
    """{name: bytes} of everything in a run directory, to show that nothing changed."""
    return {name: (run_dir / name).read_bytes() for name in sorted(os.listdir(run_dir))}


# ---- an interrupted + resumed run is the uninterrupted run, bitwise ---------------------------------


@pytest.mark.parametrize("script", SCRIPTS)
def test_resume_is_bitwise_the_uninterrupted_run(script, tiny_checkpoint, tmp_path, cache):
    """Failed before the fix (relative 5e-8 on scores, 1e-4 on train/kl): each script clipped its policy
    gradient over model.parameters(), which include log_temperature, whose gradient left over from the
    previous dual step entered the norm in an uninterrupted run and was absent after a resume."""
    length = LENGTH.get(script, "--iterations")
    total, stop = ("8", "4") if script == "pretrain_dt.py" else ("2", "1")
    # the uninterrupted run also records its videos (--capture-video), which must not change a logged number
    ok(run(script, [length, total, "--capture-video"], tmp_path / "full", cache, tiny_checkpoint))
    ok(run(script, [length, stop, "--save-every", stop], tmp_path / "part", cache, tiny_checkpoint))
    out = ok(run(script, [length, total, "--resume"], tmp_path / "part", cache, tiny_checkpoint))
    assert "resumed from" in out.stdout
    full, resumed = metrics(tmp_path / "full"), metrics(tmp_path / "part")
    assert len(full) == len(resumed) >= 2
    for a, b in zip(full, resumed):
        assert a == b  # every logged number, exactly
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=False)
    for key in a["model_state"]:
        assert torch.equal(a["model_state"][key], b["model_state"][key]), key
    for key in ("torch_rng",):
        assert torch.equal(a[key], b[key])
    assert a["numpy_rng"] == b["numpy_rng"]
    names = ["pretrained", "best", "final"] if script == "grpo_dt.py" else ["final"]
    assert sorted(os.listdir(tmp_path / "full" / "videos")) == sorted(f"{n}.gif" for n in names)
    for name in names:  # readable GIFs of more than one frame (common/video.py; tests/test_video.py checks content)
        gif = (tmp_path / "full" / "videos" / f"{name}.gif").read_bytes()
        assert gif[:6] == b"GIF89a" and gif.count(b"\x21\xf9\x04") >= 2  # graphic-control block: one per frame


# ---- refusals, one line each, nothing lost ---------------------------------------------------------


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_new_run_refuses_a_directory_that_holds_a_run(script, tiny_checkpoint, tmp_path, cache):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "metrics.jsonl").write_text('{"iteration": 0}\n')
    (run_dir / "checkpoint.pt").write_bytes(b"weights of a long run")
    before = files(run_dir)
    line = one_line_error(run(script, [], run_dir, cache, tiny_checkpoint))
    assert "--resume" in line and "--run-dir" in line and "--overwrite" in line
    assert files(run_dir) == before


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_run_dir_that_is_a_file_is_one_line(script, tiny_checkpoint, tmp_path, cache):
    path = tmp_path / "notes.txt"
    path.write_text("my notes")
    line = one_line_error(run(script, [], path, cache, tiny_checkpoint))
    assert "is a file" in line and path.read_text() == "my notes"


@pytest.mark.parametrize("script", FINETUNING + ("odt_td3.py",))
@pytest.mark.parametrize("kind", ["text", "directory", "missing"])
def test_a_pretrained_path_that_is_not_a_checkpoint_is_one_line(script, kind, tmp_path, cache):
    path = tmp_path / "model.pt"
    if kind == "text":
        path.write_text("not a checkpoint")
    elif kind == "directory":
        path.mkdir()
    extra = ["--mode", "odt", "--pretrained-path", str(path)] if script == "odt_td3.py" else []
    line = one_line_error(run(script, extra, tmp_path / "run", cache, str(path)))
    assert str(path) in line
    assert not (tmp_path / "run").exists()


def test_overwrite_deletes_the_run_files_and_says_so(tiny_checkpoint, tmp_path, cache):
    run_dir = tmp_path / "run"
    ok(run("grpo_dt.py", ["--iterations", "1"], run_dir, cache, tiny_checkpoint))
    (run_dir / "notes.txt").write_text("mine")
    old_metrics = (run_dir / "metrics.jsonl").read_text()
    out = ok(run("grpo_dt.py", ["--iterations", "1", "--overwrite", "--seed", "2"], run_dir, cache, tiny_checkpoint))
    for name in ("config.json", "metrics.jsonl", "checkpoint.pt"):
        assert f"--overwrite: deleted {run_dir / name}" in out.stdout
    assert (run_dir / "notes.txt").read_text() == "mine"  # only the files the script writes
    assert (run_dir / "metrics.jsonl").read_text() != old_metrics  # the new run's rows (seed 2)
    assert json.loads((run_dir / "config.json").read_text())["seed"] == 2


def test_resume_with_other_algorithm_flags_is_refused_naming_them(tiny_checkpoint, tmp_path, cache):
    run_dir = tmp_path / "run"
    ok(run("grpo_dt.py", ["--iterations", "1"], run_dir, cache, tiny_checkpoint))
    before = files(run_dir)
    out = run("grpo_dt.py", ["--iterations", "2", "--resume", "--clip-eps", "0.3", "--gamma", "0.9"], run_dir, cache,
              tiny_checkpoint)  # fmt: skip
    line = one_line_error(out)
    assert "--clip-eps 0.2 -> 0.3" in line and "--gamma 0.995 -> 0.9" in line and "--iterations" not in line
    assert files(run_dir) == before


def test_resume_applies_a_changed_learning_rate_and_records_it(tiny_checkpoint, tmp_path, cache):
    """Failed before: optimizer.load_state_dict brought the saved rate back over the new one."""
    run_dir = tmp_path / "run"
    ok(run("grpo_dt.py", ["--iterations", "1"], run_dir, cache, tiny_checkpoint))
    ok(run("grpo_dt.py", ["--iterations", "2", "--resume", "--learning-rate", "1e-3", "--kappa-lr", "2e-3"], run_dir,
           cache, tiny_checkpoint))  # fmt: skip
    ck = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ck["iteration"] == 2
    assert [g["lr"] for g in ck["optimizer"]["param_groups"]] == [1e-3] * len(ck["optimizer"]["param_groups"])
    assert [g["lr"] for g in ck["kappa_optimizer"]["param_groups"]] == [2e-3]
    config = json.loads((run_dir / "config.json").read_text())
    assert config["learning_rate"] == 1e-3 and config["iterations"] == 2 and config["resume"]


def test_resume_without_a_checkpoint_says_so_and_starts_the_run(tiny_checkpoint, tmp_path, cache):
    out = ok(run("grpo_dt.py", ["--iterations", "1", "--resume"], tmp_path / "new", cache, tiny_checkpoint))
    assert "no checkpoint in" in out.stdout and "starts from the beginning" in out.stdout
    assert [r["iteration"] for r in metrics(tmp_path / "new")] == [0, 1]


def test_prepare_run_dir_rules(tmp_path):
    """The shared helper alone: what each case returns, raises and leaves on disk."""

    @dataclass
    class A:
        run_dir: str = ""
        resume: bool = False
        overwrite: bool = False
        iterations: int = 3
        save_every: int = 1
        clip_eps: float = 0.2
        learning_rate: float = 1e-4
        download: bool = False

    args = A()
    args.run_dir = str(tmp_path / "new")
    assert prepare_run_dir(args) is None and os.listdir(args.run_dir) == [LOCK_FILE]  # created and locked, no run
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps({"iterations": 3, "save_every": 1, "clip_eps": 0.2}))
    (run_dir / "checkpoint.pt").write_bytes(b"x")
    args.run_dir = str(run_dir)
    with pytest.raises(UserError, match="already holds a run"):
        prepare_run_dir(args)
    args.resume, args.overwrite = True, True
    with pytest.raises(UserError, match="pass one of them"):
        prepare_run_dir(args)
    args.overwrite = False
    args.iterations, args.save_every = 10, 5  # may change
    assert prepare_run_dir(args) == str(run_dir / "checkpoint.pt")
    (run_dir / "config.json").write_text(json.dumps({"iterations": 3, "clip_eps": 0.2, "download": False}))
    args.download = True  # fetching the same file first does not change the algorithm: may change
    assert prepare_run_dir(args) == str(run_dir / "checkpoint.pt")
    (run_dir / "config.json").write_text(json.dumps({"iterations": 3, "save_every": 1, "clip_eps": 0.2}))
    args.clip_eps = 0.3
    with pytest.raises(UserError, match=r"--clip-eps 0.2 -> 0.3"):
        prepare_run_dir(args)
    assert sorted(os.listdir(run_dir)) == ["checkpoint.pt", "config.json", LOCK_FILE]  # locked by the resume above
    # a field the saved config lacks (a flag added since the run started) cannot be compared: resumes
    args.clip_eps = 0.2
    (run_dir / "config.json").write_text(json.dumps({"iterations": 3, "clip_eps": 0.2}))
    assert prepare_run_dir(args) == str(run_dir / "checkpoint.pt")
    (run_dir / "config.json").write_text('{"iterations": 3, "clip')  # cut short by a crash
    with pytest.raises(UserError, match="not valid JSON"):
        prepare_run_dir(args)


def test_apply_learning_rate_after_a_restore_with_warmup():
    """A LambdaLR warmup restored at step 3 of 10: the new base rate times the restored factor, and on."""
    param = torch.nn.Parameter(torch.zeros(2))

    def make(lr):
        opt = torch.optim.Adam([param], lr=lr)
        return opt, torch.optim.lr_scheduler.LambdaLR(opt, lambda step: min((step + 1) / 10, 1.0))

    opt, sched = make(1e-3)
    for _ in range(3):
        opt.step()
        sched.step()
    saved = opt.state_dict(), sched.state_dict()
    opt2, sched2 = make(5e-2)
    opt2.load_state_dict(saved[0])
    sched2.load_state_dict(saved[1])
    assert opt2.param_groups[0]["lr"] == pytest.approx(1e-3 * 0.4)  # the saved rate came back
    apply_learning_rate(opt2, 5e-2, sched2)
    assert opt2.param_groups[0]["lr"] == pytest.approx(5e-2 * 0.4)
    opt2.step()
    sched2.step()
    assert opt2.param_groups[0]["lr"] == pytest.approx(5e-2 * 0.5)
    # an unchanged rate gives the very float the scheduler would (what makes a resume exact)
    opt3, sched3 = make(1e-3)
    opt3.load_state_dict(saved[0])
    sched3.load_state_dict(saved[1])
    apply_learning_rate(opt3, 1e-3, sched3)
    assert opt3.param_groups[0]["lr"] == saved[0]["param_groups"][0]["lr"]


# ---- the run directory is the run's own: created and checked first, locked, one script's --------------


def test_a_run_dir_under_a_file_or_unwritable_is_one_line_before_any_pretraining(tmp_path, cache):
    """Failed before: grpo_dt.py pretrained first (into the cache), then a traceback at os.makedirs."""
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes")
    pretraining = ["--pretrain-flags=" + " ".join(TINY["pretrain_dt.py"] + ["--num-updates", "4"])]
    cold = tmp_path / "cold_cache"  # no pretraining cached yet: one would start if the run dir were checked late
    line = one_line_error(run("grpo_dt.py", ["--iterations", "1", *pretraining], notes / "run", cold))
    assert line == f"error: --run-dir {notes / 'run'} cannot be used: {notes} is a file, not a directory"
    assert notes.read_text() == "my notes" and not cold.exists()
    # Tests run as root, whom permission bits do not stop; the kernel refuses even root a directory in /sys.
    unwritable = "/sys/puredt_test_run"
    if os.access("/sys", os.W_OK) and not os.path.exists(unwritable):
        try:
            os.mkdir(unwritable)
            os.rmdir(unwritable)
            pytest.skip("/sys is writable here")
        except OSError:
            pass
    line = one_line_error(run("pretrain_dt.py", ["--num-updates", "4"], unwritable, cold))
    assert line.startswith(f"error: --run-dir {unwritable} cannot be used: ") and not os.path.exists(unwritable)


@pytest.mark.parametrize("made_by, resumed_by", [("grpo_dt.py", "ppo_dt.py"), ("ppo_dt.py", "grpo_dt.py"),
                                                 ("pretrain_dt.py", "grpo_dt.py")])  # fmt: skip
def test_resume_refuses_another_scripts_run_naming_it(made_by, resumed_by, tiny_checkpoint, tmp_path, cache):
    """Failed before: KeyError tracebacks, and the other script's config.json overwritten."""
    run_dir = tmp_path / "run"
    length = LENGTH.get(made_by, "--iterations")
    ok(run(made_by, [length, "1" if length == "--iterations" else "4"], run_dir, cache, tiny_checkpoint))
    assert json.loads((run_dir / "config.json").read_text())["script"] == made_by
    assert LOCK_FILE not in os.listdir(run_dir)  # removed at the end of the run
    before = files(run_dir)
    line = one_line_error(run(resumed_by, ["--iterations", "2", "--resume"], run_dir, cache, tiny_checkpoint))
    assert line == (f"error: --resume: {run_dir} holds a run of {made_by}, not of {resumed_by} (its config.json says "
                    f"so): resume it with {made_by}, or pass another --run-dir; nothing was changed")  # fmt: skip
    assert files(run_dir) == before
    # a run from before config.json recorded its script: told apart by its flags, named by its exp_name
    config = json.loads((run_dir / "config.json").read_text())
    del config["script"]
    (run_dir / "config.json").write_text(json.dumps(config))
    before = files(run_dir)
    line = one_line_error(run(resumed_by, ["--iterations", "2", "--resume"], run_dir, cache, tiny_checkpoint))
    assert f"holds a run of {made_by}, not of {resumed_by} (by its exp_name; it has --" in line
    assert files(run_dir) == before


def test_check_same_script_on_old_runs(tmp_path):
    """A config.json without ``script``: this script's own older run (a flag or two apart) resumes; another's not."""
    config = {"exp_name": "grpo_dt", "seed": 1, "l_traj": 15, "group_size": 16, "n_reset_points": 8, "kappa_lr": 1e-4}
    old = {k: v for k, v in config.items() if k != "kappa_lr"} | {"renamed_flag": 1}
    (tmp_path / "config.json").write_text(json.dumps(old))
    check_same_script(str(tmp_path), "grpo_dt.py", config)  # passes
    ppo = {"exp_name": "ppo_dt", "seed": 1, "k_ppo": 4, "c_train": 20, "gae_lambda": 0.95, "kappa_lr": 1e-4}
    (tmp_path / "config.json").write_text(json.dumps(ppo))
    expected = r"of ppo_dt.py, not of grpo_dt.py \(by its exp_name; it has --c-train, --gae-lambda, --k-ppo, which grpo"
    with pytest.raises(UserError, match=expected):
        check_same_script(str(tmp_path), "grpo_dt.py", config)
    (tmp_path / "config.json").write_text(json.dumps(ppo | {"exp_name": "sweep_7"}))
    with pytest.raises(UserError, match="holds a run of another script, not of grpo_dt.py"):
        check_same_script(str(tmp_path), "grpo_dt.py", config)


def start(script, extra, run_dir, cache):
    """run() in the background: a Popen with pipes."""
    cmd = [sys.executable, os.path.join(ROOT, script), *flags(script, extra, run_dir)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env=script_env(cache))  # fmt: skip


def wait_for(condition, process, timeout=120.0):
    """Poll until condition() holds, while ``process`` runs (its output if it ends first)."""
    t0 = time.time()
    while not condition():
        assert process.poll() is None, process.communicate()
        assert time.time() - t0 < timeout
        time.sleep(0.1)


def test_a_second_process_on_the_same_run_dir_refuses_and_the_lock_dies_with_the_first(tmp_path, cache):
    """Failed before: both processes ran to exit 0, their metrics.jsonl rows of two seeds interleaved."""
    run_dir = tmp_path / "run"
    first = start("pretrain_dt.py", ["--num-updates", "100000", "--save-every", "20"], run_dir, cache)
    try:
        wait_for(lambda: (run_dir / LOCK_FILE).exists() and (run_dir / LOCK_FILE).read_text().strip(), first)
        time.sleep(0.5)
        for extra in (["--seed", "2"], ["--seed", "2", "--overwrite"], ["--resume"]):
            line = one_line_error(run("pretrain_dt.py", ["--num-updates", "8", *extra], run_dir, cache))
            assert line == (f"error: --run-dir {run_dir} is in use by another process (pid {first.pid}, which "
                            f"holds the lock on {LOCK_FILE} there): wait for it to end, or pass another "
                            "--run-dir")  # fmt: skip
        wait_for(lambda: (run_dir / "checkpoint.pt").exists(), first)
        assert first.poll() is None  # the first run went on, alone
    finally:
        first.kill()  # SIGKILL: no clean-up of its own, the kernel drops the lock
        first.communicate()
    updates = [json.loads(r)["update"] for r in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert updates == sorted(updates)  # one run's rows: a second run's would start again from the first updates
    assert json.loads((run_dir / "config.json").read_text())["seed"] == 1  # the refused runs wrote nothing
    saved = torch.load(run_dir / "checkpoint.pt", weights_only=False)["update"]
    out = ok(run("pretrain_dt.py", ["--num-updates", str(saved + 4), "--resume"], run_dir, cache))
    assert f"resumed from {run_dir / 'checkpoint.pt'} at update {saved}" in out.stdout


def test_ctrl_c_is_one_line_saying_where_to_resume_and_the_resume_is_exact(tiny_checkpoint, tmp_path, cache):
    """A real SIGINT mid-run. Failed before: a 27-line KeyboardInterrupt traceback. The process still dies by
    SIGINT (a shell's exit status 130), and the resume from the line's checkpoint is the uninterrupted run, bitwise."""
    part = tmp_path / "part"
    process = start("grpo_dt.py", ["--iterations", "1000", "--save-every", "2", "--pretrained-path", tiny_checkpoint],
                    part, cache)  # fmt: skip

    def rows() -> int:
        return len((part / "metrics.jsonl").read_text().splitlines()) if (part / "metrics.jsonl").exists() else 0

    wait_for(lambda: rows() >= 4, process)  # iterations 0..3 logged, the checkpoint of iteration 2 written
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == -signal.SIGINT, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    expected = r"error: interrupted at iteration (\d+); resume with --resume --run-dir {} \(last checkpoint: "
    expected += r"iteration (\d+)\)"
    match = re.fullmatch(expected.format(re.escape(str(part))), lines[0])
    assert match, lines[0]
    at, saved = int(match[1]), int(match[2])
    assert at >= 4 and saved >= 2 and saved % 2 == 0 and at - 2 <= saved < at
    assert torch.load(part / "checkpoint.pt", weights_only=False)["iteration"] == saved
    assert sorted(os.listdir(part)) == ["checkpoint.pt", "config.json", "metrics.jsonl"]  # no .tmp, no lock file
    total = str(saved + 2)
    ok(run("grpo_dt.py", ["--iterations", total, "--resume"], part, cache, tiny_checkpoint))
    ok(run("grpo_dt.py", ["--iterations", total], tmp_path / "full", cache, tiny_checkpoint))
    assert metrics(part) == metrics(tmp_path / "full")
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)
    b = torch.load(part / "checkpoint.pt", weights_only=False)
    for key in a["model_state"]:
        assert torch.equal(a["model_state"][key], b["model_state"][key]), key
    assert a["numpy_rng"] == b["numpy_rng"] and torch.equal(a["torch_rng"], b["torch_rng"])
