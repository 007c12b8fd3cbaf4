"""The reproduction runner (repro/): registry, commands, launchers, resume, report.

The launcher tests run real scripts on a tiny scale (a 16-wide DT, a few updates, generated
hopper-random data), registered here the way repro/registry.py registers ``paper`` and ``cpu``.
"""

import csv
import dataclasses
import glob
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
import tyro

import repro.registry as registry
from repro.execute import checkpoint_progress, execute_run, read_marker, tree_commit
from repro.launch import LaunchOptions, launch
from repro.paper import TABLE1
from repro.plan import (
    REPO,
    PlanError,
    build_plan,
    load_script,
    merge_flags,
    missing_reason,
    parse_flags,
    script_fields,
)
from repro.report import collect, copy_run_logs, portable, seed_band, summarize_run, summary_markdown, write_report

DATA = os.path.join(os.path.dirname(__file__), "data")

TINY = registry.Scale(
    "seconds per run (tests only)",
    seeds=1,
    flags={
        "pretrain_dt.py": ("--num-updates", "10", "--hidden-size", "16", "--n-layer", "1", "--n-head", "1",
                           "--batch-size", "8", "--context", "5", "--warmup-steps", "10", "--eval-episodes", "2",
                           "--save-every", "5", "--no-cuda"),
        "grpo_dt.py": ("--iterations", "3", "--n-traj-sample", "2", "--n-reset-points", "1", "--group-size", "2",
                       "--l-eval", "5", "--n-batch", "4", "--sub-buffer-size", "16", "--eval-episodes", "2",
                       "--delta-r", "0.0", "--save-every", "1", "--no-cuda"),
    },
    datasets={"hopper-random-v2": ("--generated-steps", "1000"),
              "hopper-medium-v2": ("--dataset-path", "/no/such.hdf5")},
)  # fmt: skip
# the same, with runs long enough to be killed in the middle
TINY8 = registry.Scale(
    TINY.description, 1, {**TINY.flags, "grpo_dt.py": (*TINY.flags["grpo_dt.py"], "--iterations", "8")}, TINY.datasets
)
TINY_ART = registry.Artefact(
    "test",
    "curves",
    "a tiny grid",
    (registry.Panel("a", "tiny", ("hopper-random-v2", "hopper-medium-v2"), ("grpo_dt",)),),
)


@pytest.fixture
def tiny(monkeypatch, tmp_path):
    monkeypatch.setitem(registry.SCALES, "tiny", TINY)
    monkeypatch.setitem(registry.SCALES, "tiny8", TINY8)
    monkeypatch.setitem(registry.ARTEFACTS, "tiny", TINY_ART)
    monkeypatch.setenv("PUREDT_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    return tmp_path


def last_row(run_dir):
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f][-1]


# ---------------------------------------------------------------------------------------------
# The registry covers the paper
def test_registry_covers_every_artefact_of_the_paper():
    arts = registry.ARTEFACTS
    assert {"results", "hindsight-relabel", "ablation", "additional", "exp_main", "datasets"} <= set(arts)
    results = arts["results"].panels[0]
    assert len(results.datasets) == 17 and set(results.datasets) == set(TABLE1)
    assert results.methods == ("dt", "iql", "odt", "odt_td3", "ppo_dt", "grpo_dt")
    assert [p.name for p in arts["ablation"].panels] == ["a", "b", "c", "d", "e"]
    assert [p.name for p in arts["additional"].panels] == ["a", "b", "c", "d"]
    hindsight = arts["hindsight-relabel"].panels[0]
    assert {d.split("-")[0] for d in hindsight.datasets} == {"hopper", "door"}  # paper section 3.1
    assert set(arts["datasets"].panels[0].datasets) == set(TABLE1)
    for art in arts.values():
        for panel in art.panels:
            assert all(m in registry.METHODS for m in panel.methods)
    # every figure needs its comparison: a baseline and at least one variant per panel
    for name in ("hindsight-relabel", "ablation", "additional", "exp_main"):
        assert all(len(p.methods) >= 2 for p in arts[name].panels)


def parsed(run):
    """The script's own Args, parsed by tyro from the run's flags (SystemExit on an unknown flag)."""
    return tyro.cli(load_script(run.script).Args, args=run.argv)


# (the ablation's method, the Args field it must change, the value) read from grpo_dt.py's Args
ABLATION_FIELDS = {
    "grpo_dt_relabel": ("hindsight_relabel", True),
    "grpo_dt_full": ("full_trajectory", True),
    "grpo_dt_inconsistent": ("inconsistent_states", True),
    "grpo_dt_token": ("ratio", "token"),
    "grpo_dt_uniform": ("reset_sampling", "uniform"),
    "grpo_dt_gm": ("ratio", "geometric"),
    "grpo_dt_ltraj5": ("l_traj", 5),
    "grpo_dt_leval30": ("l_eval", 30),
}


@pytest.mark.parametrize("scale", ["paper", "cpu"])
def test_each_ablation_changes_exactly_its_own_field(scale):
    plan = build_plan("ablation", scale, seeds=1)
    plan_add = build_plan("additional", scale, seeds=1)
    plan_hr = build_plan("hindsight-relabel", scale, seeds=1)
    runs = {(r.method, r.dataset): r for p in (plan, plan_add, plan_hr) for r in p.runs}
    dataset = "hopper-medium-v2"
    base = vars(parsed(runs[("grpo_dt", dataset)]))
    for method, (field, value) in ABLATION_FIELDS.items():
        args = vars(parsed(runs[(method, dataset)]))
        assert args[field] == value and base[field] != value, method
        diff = {k for k in args if args[k] != base[k]} - {"run_dir", "pretrained_path"}
        assert diff == {field}, (method, diff)


def all_registered_commands():
    """One command per (scale, method, dataset) over every artefact (seed 1; other seeds differ only in it)."""
    seen = {}
    for scale in registry.SCALES:
        for name in registry.ARTEFACTS:
            for run in build_plan(name, scale, seeds=1, check_tree=False).runs:
                seen.setdefault((scale, run.method, run.dataset), run)
    return seen


def without_pending_flags(run):
    """The run with the flags its script does not take yet (registered in PENDING) and their values dropped."""
    have = script_fields(run.script)
    argv, skipping = [], False
    for token in run.argv:
        if token.startswith("--"):
            skipping = (run.script, token) in registry.PENDING and token not in have
        if not skipping:
            argv.append(token)
    return dataclasses.replace(run, argv=argv)


@pytest.mark.parametrize("scale,method", sorted({(s, m) for s, m, _ in all_registered_commands()}))
def test_every_registered_command_parses_with_its_scripts_args(scale, method):
    """Every flag of every registered command is one its script takes, or one registered as pending; a run that
    waits for pending flags is checked on the rest of its flags (not skipped: a typo beside a pending flag fails)."""
    runs = [r for (s, m, _), r in all_registered_commands().items() if (s, m) == (scale, method)]
    for run in runs:
        assert os.path.exists(os.path.join(REPO, run.script)), run.display()
        if missing_reason(run.script, run.argv) is not None:
            run = without_pending_flags(run)
            assert missing_reason(run.script, run.argv) is None, run.display()
        try:
            args = parsed(run)
        except SystemExit:
            pytest.fail(f"{run.display()} does not parse with {run.script}'s Args")
        assert args.env_id == run.dataset and args.seed == run.seed and args.resume
        assert os.path.abspath(args.run_dir) == run.run_dir


def test_a_typo_in_a_registered_flag_fails_the_parse_check():
    run = next(r for r in build_plan("results", "cpu", seeds=1).runs if r.script == "grpo_dt.py")
    run.argv = [("--n-batchh" if a == "--n-batch" else a) for a in run.argv]
    assert missing_reason(run.script, run.argv) is None  # not a pending flag: nothing excuses it
    with pytest.raises(SystemExit):
        parsed(run)


PROTOCOL_FLAGS = ("--protocol-context", "--protocol-rtg", "--eval-stochastic")


@pytest.fixture
def protocol_flags_pending(monkeypatch):
    """The tree as it was before the finetuning scripts had the study's protocol flags: each is registered as
    pending and the scripts' Args lack it (PENDING is empty once every flag exists, so the waiting logic is
    tested on this stand-in)."""
    import repro.plan as plan

    real = plan.script_fields
    for script in ("grpo_dt.py", "ppo_dt.py", "q_grpo_dt.py", "odt_td3.py", "iql.py"):
        for flag in PROTOCOL_FLAGS:
            monkeypatch.setitem(registry.PENDING, (script, flag), "the common evaluation protocol")

    def lacking(script, repo=REPO):
        return frozenset(f for f in real(script, repo) if f not in PROTOCOL_FLAGS)

    monkeypatch.setattr(plan, "script_fields", lacking)
    monkeypatch.setattr(sys.modules[__name__], "script_fields", lacking)


def test_a_typo_beside_a_pending_flag_still_fails_the_parse_check(protocol_flags_pending):
    runs = [r for r in all_registered_commands().values() if missing_reason(r.script, r.argv) is not None]
    assert runs, "no registered command waits for a pending flag: this test has nothing to check"
    run = runs[0]
    flag = next(a for a in without_pending_flags(run).argv if a.startswith("--"))
    run = dataclasses.replace(run, argv=[a + "x" if a == flag else a for a in run.argv])
    with pytest.raises(SystemExit):
        parsed(without_pending_flags(run))


def test_a_methods_flag_wins_over_the_scales():
    # cpu runs GRPO-DT with --l-eval 100; the L_eval sweep must still run its own values
    runs = {r.method: r for r in build_plan("additional", "cpu", seeds=1).runs}
    for v in registry.L_EVAL_SWEEP:
        argv = runs[f"grpo_dt_leval{v}"].argv
        assert argv.count("--l-eval") == 1 and argv[argv.index("--l-eval") + 1] == str(v)
    assert merge_flags(["--a", "1", "--b"], ["--a", "2"]) == ["--b", "--a", "2"]


def test_pending_holds_only_flags_their_scripts_lack():
    """A flag registered as pending that its script has since gained would let a run wait for nothing."""
    for script, flag in registry.PENDING:
        have = script_fields(script)
        assert flag not in have and "--no-" + flag[2:] not in have, (script, flag)


def test_waiting_runs_are_counted_once_under_their_exact_reason(protocol_flags_pending):
    # "grpo_dt.py has no ..." is a substring of "q_grpo_dt.py has no ...": a substring count gave GRPO-DT 21 runs
    plan = build_plan("study-paper", "cpu-paper")
    counts = {}
    for line in plan.left_out:
        if " runs wait for: " in line:
            n, reason = line.split(" runs wait for: ")
            counts[reason.split()[0]] = int(n)
    assert sum(counts.values()) == len(plan.skipped) > 0
    by_script = {r.key: r.script for r in plan.runs}
    for script, n in counts.items():
        assert n == sum(by_script[k] == script for k in plan.skipped), script
    assert counts["grpo_dt.py"] == 15 and counts["q_grpo_dt.py"] == 6  # 5 GRPO-DT methods x 3 seeds, in 2 panels


def test_main_job_is_the_cpu_scales_grpo_dt_run_pretraining_its_own_dt(monkeypatch, capsys):
    """README's main job is built from the cpu scale: its GRPO-DT and pretraining arguments are the cpu study's
    hopper-random seed-1 runs' (bar the run directory and --no-cuda), and what it runs is what it prints."""
    from repro import cli
    from repro.plan import main_job_command, main_job_flags

    runs = {r.method: r for r in build_plan("study", "cpu", ["hopper-random-v2"], ["dt", "grpo_dt"], seeds=1).runs}
    grpo, pretrain = main_job_flags()
    job = vars(tyro.cli(load_script("grpo_dt.py").Args, args=grpo))
    cpu = vars(parsed(runs["grpo_dt"]))
    differ = {k for k in job if job[k] != cpu[k]}
    assert differ <= {"run_dir", "pretrained_path", "resume", "cuda"} and job["pretrained_path"] is None
    dt_job = vars(tyro.cli(load_script("pretrain_dt.py").Args, args=["--env-id", job["env_id"], "--seed",
                                                                     str(job["seed"]), *pretrain]))  # fmt: skip
    dt_cpu = vars(parsed(runs["dt"]))
    assert {k for k in dt_job if dt_job[k] != dt_cpu[k]} <= {"run_dir", "resume", "cuda"}
    assert "--no-cuda" not in grpo + pretrain  # a GPU where there is one

    started = []
    monkeypatch.setattr(os, "execv", lambda exe, argv: started.append(argv))
    assert cli.main(["main-job", "--dry-run"]) == 0 and not started
    printed = capsys.readouterr().out.strip()
    assert printed == main_job_command()
    cli.main(["main-job", "--seed", "101"])
    argv = started[0]
    assert argv[:2] == [sys.executable, os.path.join(REPO, "grpo_dt.py")]
    assert ["python", "grpo_dt.py", *argv[2:]] == shlex.split(capsys.readouterr().out.strip())
    assert argv[argv.index("--seed") + 1] == "101"


def test_cpu_scale_runs_only_data_it_has_and_finetuning_starts_from_the_dt_run():
    plan = build_plan("results", "cpu")
    datasets = {r.dataset for r in plan.runs}
    assert datasets == {"hopper-random-v2", "walker2d-random-v2", "ant-random-v2", "hopper-medium-v2"}
    assert any("door-cloned-v1" in line for line in plan.left_out)
    by_key = {r.key: r for r in plan.runs}
    for run in plan.runs:
        if registry.METHODS[run.method].pretrained:
            dt = by_key[run.after]
            assert dt.method == "dt" and (dt.dataset, dt.seed) == (run.dataset, run.seed)
            assert run.argv[run.argv.index("--pretrained-path") + 1] == os.path.join(dt.run_dir, "checkpoint.pt")
    assert {r.method for r in plan.runs if r.after is None} == {"dt", "odt", "odt_td3"}  # ODT pretrains itself
    medium_dt = next(r for r in plan.runs if r.key == "hopper-medium-v2__dt-cpu__1")
    assert medium_dt.argv[medium_dt.argv.index("--dataset-path") + 1].endswith("hopper_sac_low-v5.hdf5")


def test_track_passes_through_with_one_wandb_group_per_artefact():
    plan = build_plan("ablation", "cpu", seeds=1, track=True, wandb_project_name="p")
    assert all("--track" in r.argv and r.argv[r.argv.index("--wandb-project-name") + 1] == "p" for r in plan.runs)
    assert {r.env["WANDB_RUN_GROUP"] for r in plan.runs} == {"ablation-cpu"}
    # the run directory stays the same run with or without tracking
    untracked = {r.key: r.identity for r in build_plan("ablation", "cpu", seeds=1).runs}
    assert all(untracked[r.key] == r.identity for r in plan.runs)


def test_paper_table_matches_the_csv_parsed_from_the_latex():
    with open(os.path.join(DATA, "table1_results.csv")) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 17
    for row in rows:
        for method, (mean, std) in TABLE1[row["dataset"]].items():
            assert mean == pytest.approx(float(row[f"{method}_mean"]))
            assert (std is None) == (row[f"{method}_std"] == "")
            if std is not None:
                assert std == pytest.approx(float(row[f"{method}_std"]))


def test_a_user_mistake_is_one_line_and_a_non_zero_exit():
    out = subprocess.run([sys.executable, "-m", "repro", "run", "results", "--datasets", "hopper-medium-v9",
                          "--dry-run"], cwd=REPO, capture_output=True, text=True)  # fmt: skip
    assert out.returncode != 0
    assert out.stderr.strip().count("\n") == 0 and "hopper-medium-v9" in out.stderr


def test_dry_run_lists_the_main_table_for_all_17_datasets(tmp_path):
    runs_dir = str(tmp_path / "runs")
    out = subprocess.run([sys.executable, "-m", "repro", "run", "results", "--dry-run", "--runs-dir", runs_dir],
                         cwd=REPO, capture_output=True, text=True, check=True).stdout  # fmt: skip
    commands = [line for line in out.splitlines() if line.startswith("python ")]
    assert {c.split("--env-id ")[1].split()[0] for c in commands} == set(TABLE1)
    n_methods = len(registry.TABLE1_METHODS) - (0 if os.path.exists(os.path.join(REPO, "iql.py")) else 1)
    assert len(commands) == 17 * n_methods * registry.SCALES["paper"].seeds
    assert not os.path.exists(runs_dir)  # a dry run starts nothing and writes nothing


# ---------------------------------------------------------------------------------------------
# Launchers, skip, failure and resume, on real scripts at the tiny scale
def test_local_launcher_runs_a_grid_skips_it_again_and_reports_a_failure(tiny):
    plan = build_plan("tiny", "tiny", runs_dir=str(tiny / "runs"))
    assert len(plan.runs) == 4  # two datasets x (DT + GRPO-DT); hopper-medium's data path does not exist
    log = []

    class Out:
        def write(self, s):
            log.append(s)

        def flush(self):
            pass

    results = {r.key: r for r in launch(plan.runs, LaunchOptions(max_parallel=2), out=Out())}
    ok_dt, ok_grpo = "hopper-random-v2__dt-tiny__1", "hopper-random-v2__grpo_dt-tiny__1"
    assert results[ok_dt].status == "done" and results[ok_grpo].status == "done"
    grpo_dir = next(r.run_dir for r in plan.runs if r.key == ok_grpo)
    assert last_row(grpo_dir)["iteration"] == 3
    with open(os.path.join(grpo_dir, "config.json")) as f:  # it started from the DT run's checkpoint
        assert "hopper-random-v2__dt-tiny__1" in json.load(f)["pretrained_path"]
    failed = results["hopper-medium-v2__dt-tiny__1"]
    assert failed.status == "failed" and os.path.exists(failed.log)
    assert "/no/such.hdf5" in open(failed.log).read()  # the script's own one-line error, in the log named
    assert results["hopper-medium-v2__grpo_dt-tiny__1"].status == "blocked"
    printed = "".join(log)
    assert "FAILED hopper-medium-v2__dt-tiny__1" in printed and failed.log in printed
    assert "2/4 done, 0 running, 2 failed, 0 waiting" in printed and "ETA" in printed

    mtime = os.path.getmtime(os.path.join(grpo_dir, "metrics.jsonl"))
    again = {r.key: r for r in launch(plan.runs, LaunchOptions(max_parallel=2), out=Out())}
    assert again[ok_dt].status == "skipped" and again[ok_grpo].status == "skipped"
    assert os.path.getmtime(os.path.join(grpo_dir, "metrics.jsonl")) == mtime
    assert again["hopper-medium-v2__dt-tiny__1"].status == "failed"  # failed runs are tried again


def run_tiny8_and_kill(tiny, runs_dir):
    """Start `repro run` on the tiny8 plan (a DT, then GRPO-DT for 8 iterations) and kill the runner and its script
    once GRPO-DT's checkpoint holds iteration 2 or later, as a lost node or Ctrl-C would; returns GRPO-DT's Run."""
    driver = tiny / "driver.py"
    driver.write_text(
        "import sys\nsys.path.insert(0, sys.argv[1])\nimport tests.test_repro as t, repro.registry as r\n"
        "r.SCALES['tiny8'] = t.TINY8\nr.ARTEFACTS['tiny'] = t.TINY_ART\n"
        "import repro.execute as e\ne.CLOCK_EVERY_S = 0.2\n"  # the attempt's seconds, written 5 times a second
        "from repro.cli import main\nsys.exit(main(sys.argv[2:]))\n"
    )
    plan = build_plan("tiny", "tiny8", ["hopper-random-v2"], runs_dir=runs_dir)
    grpo = next(r for r in plan.runs if r.method == "grpo_dt")
    flags = ["--datasets", "hopper-random-v2", "--scale", "tiny8", "--runs-dir", runs_dir]
    proc = subprocess.Popen([sys.executable, str(driver), REPO, "run", "tiny", *flags], cwd=REPO,
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    ckpt = os.path.join(grpo.run_dir, "checkpoint.pt")

    def saved_iteration():
        # the checkpoint's own iteration, not metrics.jsonl's last row: the script logs an iteration's row before
        # it saves that iteration, so a kill between the two (a slow CI machine) left the checkpoint one behind.
        # save_checkpoint writes by os.replace, so a file that exists is whole.
        return torch.load(ckpt, weights_only=False)["iteration"] if os.path.exists(ckpt) else -1

    deadline = time.time() + 240
    while time.time() < deadline and saved_iteration() < 2:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    return grpo


def test_a_run_killed_in_the_middle_resumes(tiny):
    started = time.time()
    grpo = run_tiny8_and_kill(tiny, str(tiny / "runs"))
    killed_at = last_row(grpo.run_dir)["iteration"]
    assert 2 <= killed_at < 8
    # the killed attempt's seconds are on disk, though it never returned: at least from its config.json to its last
    # checkpoint, less a clock tick (0.2 s here; 1 s allowed for a loaded machine), at most the whole study's time
    mtime = lambda name: os.path.getmtime(os.path.join(grpo.run_dir, name))  # noqa: E731
    killed_wall = read_marker(grpo.run_dir)["wall_s"]
    assert max(0.0, mtime("checkpoint.pt") - mtime("config.json") - 1.0) < killed_wall < time.time() - started
    result = execute_run(grpo)
    assert result.status == "done" and result.resumed
    log = open(result.log).read()
    assert "resumed from" in log
    with open(os.path.join(grpo.run_dir, "metrics.jsonl")) as f:
        iterations = [json.loads(line)["iteration"] for line in f]
    assert iterations == list(range(9))  # each iteration once, none lost, none repeated
    marker = read_marker(grpo.run_dir)
    assert marker["finished"]
    assert marker["commits"] == [tree_commit(REPO)]  # both attempts ran from this tree: one commit recorded
    # wall time sums the attempts: the killed one's recorded seconds and the resumed one's
    assert marker["wall_s"] == pytest.approx(killed_wall + result.seconds, abs=0.05)


def tiny_dt_run(tiny):
    plan = build_plan("tiny", "tiny", ["hopper-random-v2"], methods=None, runs_dir=str(tiny / "runs"))
    return next(r for r in plan.runs if r.method == "dt")


def test_submitit_launcher_runs_a_job_through_its_local_executor(tiny):
    import submitit  # noqa: F401 -- requirements-dev.txt installs it; a missing launcher is a failure, not a skip

    run = tiny_dt_run(tiny)
    opts = LaunchOptions("slurm", submitit_cluster="local", folder=str(tiny / "submitit"), slurm_time_min=10)
    (result,) = launch([run], opts, out=open(os.devnull, "w"))
    assert result.status == "done", result.message
    assert read_marker(run.run_dir)["finished"] and read_marker(run.run_dir)["updates"] == 10
    assert os.listdir(tiny / "submitit")  # the job went through submitit's folder


def test_slurm_flags_reach_the_sbatch_script(tmp_path, monkeypatch):
    import submitit

    from repro.launch import submitit_parameters

    (tmp_path / "srun").write_text("#!/bin/sh\nexit 0\n")  # submitit looks for srun before it builds a script
    (tmp_path / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{tmp_path}{os.pathsep}{os.environ['PATH']}")
    opts = LaunchOptions("slurm", max_parallel=4, cpus_per_run=8, gpus_per_run=1, slurm_partition="gpu",
                         slurm_time_min=90, name="repro-results")  # fmt: skip
    executor = submitit.AutoExecutor(folder=str(tmp_path / "jobs"), cluster="slurm")
    executor.update_parameters(**submitit_parameters(opts))
    script = executor._executor._make_submission_file_text("cmd", "uid")
    for line in ("--partition=gpu", "--gpus-per-task=1", "--cpus-per-task=8", "--time=90", "--job-name=repro-results"):
        assert f"#SBATCH {line}" in script
    assert executor._executor.parameters["array_parallelism"] == 4


def test_ray_launcher_runs_a_job_on_a_local_ray(tiny):
    import ray  # noqa: F401 -- requirements-dev.txt installs it; a missing launcher is a failure, not a skip

    run = tiny_dt_run(tiny)
    (result,) = launch([run], LaunchOptions("ray", max_parallel=1), out=open(os.devnull, "w"))
    assert result.status == "done", result.message
    assert read_marker(run.run_dir)["finished"] and last_row(run.run_dir)["update"] == 10


def test_a_run_dir_of_another_command_is_not_touched(tiny):
    run = tiny_dt_run(tiny)
    os.makedirs(run.run_dir)
    with open(os.path.join(run.run_dir, "repro.json"), "w") as f:
        json.dump({"identity": ["--other"], "finished": True}, f)
    with open(os.path.join(run.run_dir, "metrics.jsonl"), "w") as f:
        f.write('{"update": 1, "eval/normalized_score": 5.0}\n')
    result = execute_run(run)
    assert result.status == "failed" and "another command" in result.message
    assert open(os.path.join(run.run_dir, "metrics.jsonl")).read() == '{"update": 1, "eval/normalized_score": 5.0}\n'


# ---------------------------------------------------------------------------------------------
# Report
def fake_run(run, finals, env_step=100, updates=8, finished=True, wall_s=None, extra=None, commits=None):
    """A run directory as a finetuning script leaves it: iteration 0 (pretrained) then one row per iteration
    (``extra(i)``: more metrics for iteration i >= 1)."""
    os.makedirs(run.run_dir, exist_ok=True)
    with open(os.path.join(run.run_dir, "metrics.jsonl"), "w") as f:
        for i, y in enumerate(finals):
            row = {"iteration": i, "env_steps": i * env_step, "eval/normalized_score": y}
            f.write(json.dumps({**row, **(extra(i) if extra and i else {})}) + "\n")
    with open(os.path.join(run.run_dir, "config.json"), "w") as f:
        json.dump({"dataset_source": "generated:test"}, f)
    with open(os.path.join(run.run_dir, "repro.json"), "w") as f:
        json.dump({"identity": run.identity, "finished": finished, "iteration": len(finals) - 1,
                   "updates": updates, **({"wall_s": wall_s} if wall_s is not None else {}),
                   **({"commits": commits} if commits else {})}, f)  # fmt: skip


def test_a_run_s_wall_time_is_not_less_than_the_seconds_it_logged(tmp_path):
    # a run resumed over sessions whose killed attempts never reported to the runner: its repro.json holds the last
    # attempt's 60 s, its metrics 4 iterations of 150 s (updates 100 s, evaluations 50 s): 10 minutes, not 1
    plan = build_plan("results", "paper", ["hopper-random-v2"], ["grpo_dt"], 2, str(tmp_path / "runs"),
                      check_tree=False)  # fmt: skip
    runs = {r.seed: r for r in plan.runs if r.method == "grpo_dt"}
    times = lambda i: {"time/updates": 100.0, "time/eval": 50.0}  # noqa: E731
    fake_run(runs[1], [2.0, 5.0, 6.0, 7.0, 8.0], wall_s=60.0, extra=times)
    fake_run(runs[2], [2.0, 5.0, 6.0, 7.0, 8.0], wall_s=900.0, extra=times)  # the runner's clock, when it is more
    assert [summarize_run(runs[s].run_dir)["wall_s"] for s in (1, 2)] == [600.0, 900.0]
    (md_path,) = write_report(plan, str(tmp_path / "out"))
    row = next(line for line in open(md_path).read().splitlines() if "| GRPO-DT |" in line)
    assert "| 12.5 ± 2.5 |" in row


def test_report_builds_the_table_and_figures_from_run_dirs(tmp_path):
    runs_dir = str(tmp_path / "runs")
    plan = build_plan("results", "paper", ["hopper-random-v2"], ["grpo_dt", "ppo_dt"], 2, runs_dir, check_tree=False)
    runs = {(r.method, r.seed): r for r in plan.runs}
    fake_run(runs[("grpo_dt", 1)], [2.0, 50.0, 10.0, 20.0, 30.0], env_step=100, updates=8, wall_s=120.0,
             commits=["a2359e6aaaaa", "137f79fbbbbb"])  # fmt: skip
    fake_run(runs[("grpo_dt", 2)], [2.0, 30.0, 20.0, 40.0, 60.0], env_step=300, updates=16, wall_s=240.0,
             commits=["137f79fbbbbb"])  # fmt: skip
    fake_run(runs[("ppo_dt", 1)], [2.0, 5.0, float("nan")])
    fake_run(runs[("ppo_dt", 2)], [2.0, 5.0], finished=False)
    (md_path,) = write_report(plan, str(tmp_path / "out"))
    md = open(md_path).read()
    # the code that made the numbers: each commit a run ran from (one run resumed at another commit counts twice)
    assert "ran from commit 137f79fbbbbb (2 runs), commit a2359e6aaaaa (1 run)" in md
    row = next(line for line in md.splitlines() if "| GRPO-DT |" in line)
    cells = [c.strip() for c in row.strip("|").split("|")]
    # final = mean of the last 3 evaluations: 20 and 40; best 50 and 60; env steps 400 and 1200; updates 8 and
    # 16; wall time 2 and 4 min; the paper's 99.20 +- 3.80
    assert cells[2:] == ["2.00 ± 0.00", "30.00 ± 10.00", "55.00 ± 5.00", "800 ± 400", "12 ± 4", "3.0 ± 1.0", "2",
                         "99.20 ± 3.80"]  # fmt: skip
    ppo = next(line for line in md.splitlines() if "| PPO-DT |" in line)
    assert "non-finite" in ppo and "| 1 |" in ppo  # the unfinished seed is left out, the NaN is not hidden
    assert "NON-FINITE" in md and "not finished" in md

    fig_plan = build_plan("exp_main", "paper", ["hopper-random-v2"], ["grpo_dt", "ppo_dt"], 2, runs_dir,
                          check_tree=False)  # fmt: skip
    paths = write_report(fig_plan, str(tmp_path / "out"))
    png = [p for p in paths if p.endswith(".png")]
    assert len(png) == 1 and open(png[0], "rb").read(8) == b"\x89PNG\r\n\x1a\n" and os.path.getsize(png[0]) > 10_000


def test_report_scores_every_method_under_the_common_protocol_at_equal_budgets_and_per_seed(tmp_path):
    """A study's runs log eval/protocol_score beside their own score: the report's protocol table takes start, final
    and best from it (the native score beside), the budget table reads each run at the env steps and online minutes
    every run reached (the protocol's evaluation seconds left out), and the per-seed table lists each run."""
    runs_dir = str(tmp_path / "runs")
    plan = build_plan("results", "paper", ["hopper-random-v2"], ["grpo_dt", "ppo_dt"], 1, runs_dir, check_tree=False)
    runs = {r.method: r for r in plan.runs}

    def protocol(scores, seconds):  # iteration i logs protocol score scores[i] and `seconds` of its own time
        return lambda i: {"eval/protocol_score": scores[i], "eval/stochastic_score": scores[i] / 2,
                          "time/updates": seconds, "time/protocol_eval": 1000.0}  # fmt: skip

    fake_run(runs["grpo_dt"], [2.0, 50.0, 10.0, 20.0, 30.0], env_step=100, extra=protocol([0, 60, 20, 40, 80], 60.0))
    fake_run(runs["ppo_dt"], [3.0, 5.0, 7.0], env_step=250, extra=protocol([0, 10, 30], 120.0))
    for name in ("grpo_dt", "ppo_dt"):  # iteration 0 carries the protocol's start too
        path = os.path.join(runs[name].run_dir, "metrics.jsonl")
        rows = [json.loads(line) for line in open(path)]
        rows[0]["eval/protocol_score"] = 1.0 if name == "grpo_dt" else 4.0
        open(path, "w").write("".join(json.dumps(r) + "\n" for r in rows))
    (md_path,) = write_report(plan, str(tmp_path / "out"))
    md = open(md_path).read()

    def row(table_head, label):
        table = md[md.index(table_head) :]
        return [c.strip() for c in next(line for line in table.splitlines() if f"| {label} |" in line).split("|")[3:-1]]

    # common: start 1, final mean(20, 40, 80), best 80; sampled final mean(10, 20, 40); native 2 -> mean(20, 10, 30)
    assert row("start (common)", "GRPO-DT") == ["1.00", "46.67", "80.00", "23.33", "2.00 → 20.00", "1"]
    assert row("start (common)", "PPO-DT") == ["4.00", "20.00", "30.00", "10.00", "3.00 → 6.00", "1"]
    # budgets: PPO-DT ends at 500 env steps and 4 online minutes (2 x 120 s), GRPO-DT at 400 and 4 (4 x 60 s):
    # equal env steps 400 -> GRPO-DT's iteration 4 (80), PPO-DT's iteration 1 (10, at 250); equal minutes 4 ->
    # both at their last; neither reached 60 minutes
    assert row("at equal env steps", "GRPO-DT") == ["80.00 (400)", "80.00 (4 min)", "-"]
    assert row("at equal env steps", "PPO-DT") == ["10.00 (400)", "30.00 (4 min)", "-"]
    assert row("common: start → final", "GRPO-DT") == ["1", "1.00 → 46.67", "2.00 → 20.00", "4", "400", "4.0"]
    # README's summary states one protocol: the common scores, not the native 2.00 -> 20.00 (50.00)
    summary = summary_markdown(plan, collect(plan)[0])
    assert "hopper-random-v2, common protocol: start → final (best)" in summary.splitlines()[0]
    assert "| GRPO-DT | 1.00 → 46.67 (80.00) |" in summary and "| PPO-DT | 4.00 → 20.00 (30.00) |" in summary


def test_report_fills_its_blocks_in_a_markdown_file_and_nothing_else(tmp_path):
    """`report --embed`: the copies of a table in docs/results.md and README.md are rewritten from the runs, text
    and other artefacts' blocks around them are kept; one seed shows no "± 0.00" and says it is 1 of 2."""
    runs_dir = str(tmp_path / "runs")
    plan = build_plan("results", "paper", ["hopper-random-v2"], ["grpo_dt", "ppo_dt"], 2, runs_dir, check_tree=False)
    runs = {(r.method, r.seed): r for r in plan.runs}
    fake_run(runs[("grpo_dt", 1)], [2.0, 50.0, 10.0, 20.0, 30.0])
    fake_run(runs[("grpo_dt", 2)], [4.0, 30.0, 20.0, 40.0, 60.0])
    fake_run(runs[("ppo_dt", 1)], [3.0, 5.0, 7.0, 9.0])
    doc = tmp_path / "doc.md"
    before = ("# Our results\n\nSee below.\n<!-- repro:results:summary -->\nold rows\n<!-- /repro -->\nBetween.\n"
              "<!-- repro:exp_main:table -->\nanother artefact's rows\n<!-- /repro -->\nThe end.\n")  # fmt: skip
    doc.write_text(before)
    assert str(doc) in write_report(plan, str(tmp_path / "out"), [str(doc)])
    text = doc.read_text()
    assert "old rows" not in text and "another artefact's rows" in text
    assert text.startswith("# Our results\n\nSee below.\n<!-- repro:results:summary -->\n| method |")
    assert text.endswith("<!-- /repro -->\nBetween.\n<!-- repro:exp_main:table -->\nanother artefact's rows\n"
                         "<!-- /repro -->\nThe end.\n")  # fmt: skip
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in text.splitlines() if "-DT |" in line}
    # GRPO-DT: start (2+4)/2, final (20, 40) -> 30 ± 10, best (50, 60) -> 55; PPO-DT: one seed of two, no spread
    assert rows == {"GRPO-DT": "3.00 → 30.00 ± 10.00 (55.00)", "PPO-DT": "3.00 → 7.00 (9.00), 1 of 2 seeds"}
    # a block these runs cannot fill yet (no run logs the common protocol) says so; its old numbers do not stay
    waiting = tmp_path / "waiting.md"
    waiting.write_text("<!-- repro:results:protocol -->\nold numbers\n<!-- /repro -->\n")
    write_report(plan, str(tmp_path / "out"), [str(waiting)])
    assert waiting.read_text() == "<!-- repro:results:protocol -->\n_No finished run logs this yet._\n<!-- /repro -->\n"

    # a mistake changes nothing on disk: a block this report does not make, a file without a block, a missing file
    for bad_text, why in [("<!-- repro:results:curves -->\nx\n<!-- /repro -->\n", "no block 'curves'"),
                          ("no blocks here\n", "has no <!-- repro:results:")]:  # fmt: skip
        bad = tmp_path / "bad.md"
        bad.write_text(bad_text)
        with pytest.raises(PlanError, match=why):
            write_report(plan, str(tmp_path / "out2"), [str(doc), str(bad)])
        assert bad.read_text() == bad_text and doc.read_text() == text and not os.path.exists(tmp_path / "out2")
    out = subprocess.run([sys.executable, "-m", "repro", "report", "results", "--scale", "paper", "--runs-dir",
                          runs_dir, "--out", str(tmp_path / "out3"), "--embed", str(tmp_path / "nothere.md")],
                         cwd=REPO, capture_output=True, text=True)  # fmt: skip
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0 and "nothere.md: no such file" in out.stderr
    assert not os.path.exists(tmp_path / "out3")


def test_the_published_data_sources_name_no_machines_layout():
    shared = os.path.join(os.path.dirname(REPO), "shared", "data", "hopper.hdf5")
    cache = os.path.join(os.path.expanduser("~"), ".cache", "puredt", "generated", "x.hdf5")
    assert portable(f"d4rl-hdf5:{shared}") == "d4rl-hdf5:../shared/data/hopper.hdf5"
    assert (
        portable(f"generated:{cache} (uniform-random policy)")
        == "generated:~/.cache/puredt/generated/x.hdf5 (uniform-random policy)"
    )


def test_the_diagnostics_table_averages_each_runs_last_iterations(tmp_path):
    """Per seed the mean of the last 10 iterations' value, then mean ± std over seeds; a metric the script does
    not log is '-', and PPO-DT's approx_kl fills the KL column."""
    runs_dir = str(tmp_path / "runs")
    plan = build_plan("results", "paper", ["hopper-random-v2"], ["grpo_dt", "ppo_dt"], 2, runs_dir, check_tree=False)
    runs = {(r.method, r.seed): r for r in plan.runs}
    fake_run(runs[("grpo_dt", 1)], [1.0] * 13, extra=lambda i: {"train/clip_frac": float(i)})  # last 10: 3..12
    fake_run(runs[("grpo_dt", 2)], [1.0] * 13, extra=lambda i: {"train/clip_frac": 2.0 * i})  # 6..24 -> 15
    fake_run(runs[("ppo_dt", 1)], [1.0] * 3, extra=lambda i: {"train/approx_kl": 0.01 * i})  # 0.015
    fake_run(runs[("ppo_dt", 2)], [1.0] * 3, extra=lambda i: {"train/approx_kl": 0.03 * i})  # 0.045
    md = open(write_report(plan, str(tmp_path / "out"))[0]).read()
    header = next(line for line in md.splitlines() if line.startswith("| dataset | method | clip fraction"))
    columns = [c.strip() for c in header.strip("|").split("|")]

    def cell(label, column):
        row = [line for line in md.splitlines() if f"| {label} |" in line][-1]  # the diagnostics table comes last
        return [c.strip() for c in row.strip("|").split("|")][columns.index(column)]

    assert cell("GRPO-DT", "clip fraction") == "11.250 ± 3.750" and cell("GRPO-DT", "KL") == "-"
    assert cell("PPO-DT", "KL") == "0.030 ± 0.015" and cell("PPO-DT", "clip fraction") == "-"


def test_dataset_tables_are_computed_from_the_data(tmp_path, monkeypatch):
    import h5py

    path = str(tmp_path / "hopper.hdf5")
    rewards = np.array([1000.0, 1000.0, 1000.0, 500.0, 500.0], np.float32)  # episode returns 3000 and 1000
    with h5py.File(path, "w") as f:
        f["observations"] = np.zeros((5, 11), np.float32)
        f["actions"] = np.zeros((5, 3), np.float32)
        f["rewards"] = rewards
        f["terminals"] = np.array([0, 0, 1, 0, 0], bool)
        f["timeouts"] = np.array([0, 0, 0, 0, 1], bool)
    scale = registry.Scale("a file", 1, {}, {"hopper-medium-v2": ("--dataset-path", path)})
    monkeypatch.setitem(registry.SCALES, "onefile", scale)
    plan = build_plan("datasets", "onefile", check_tree=False)
    (md_path,) = write_report(plan, str(tmp_path / "out"))
    row = next(line for line in open(md_path).read().splitlines() if line.startswith("| hopper-medium-v2 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    lo, hi = -20.272305, 3234.3  # D4RL's hopper reference returns
    scores = 100 * (np.array([3000.0, 1000.0]) - lo) / (hi - lo)
    assert cells[1] == "5" and cells[2] == f"{scores.mean():.2f} ± {scores.std():.2f}"
    assert cells[3] == "999,906" and cells[4] == "44.32 ± 12.27"  # the paper's tab:gymdataset beside it


def test_seed_band_is_the_mean_and_std_over_seeds_at_common_iterations():
    runs = [{"curve": {"iteration": [0, 1, 2], "env_steps": [0, 10, 20], "minutes": [0, 1, 2], "y": [1.0, 3.0, 5.0]}},
            {"curve": {"iteration": [0, 1], "env_steps": [0, 30], "minutes": [0, 3], "y": [3.0, 7.0]}}]  # fmt: skip
    x, x_env, x_min, mean, std = seed_band(runs)
    np.testing.assert_array_equal(x, [0, 1])
    np.testing.assert_allclose(x_env, [0, 20])
    np.testing.assert_allclose(x_min, [0, 2])
    np.testing.assert_allclose(mean, [2.0, 5.0])
    np.testing.assert_allclose(std, [1.0, 2.0])


def test_every_method_s_curve_spans_the_environment_steps_axis():
    # At equal iterations the study's methods take env steps that differ by orders of magnitude (GRPO-DT 13.6M in
    # 100 iterations, PPO-DT 0.35M, ODT 6k in 20): each curve must still cover a good part of that axis's width, or
    # the equal-env-steps comparison cannot be read off the figure. On a linear axis PPO-DT's covers 3%, ODT's 0.05%;
    # with symlog above 1000 steps ODT's covers a fifth.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from repro.report import curves_axes

    def summary(n_iter, steps_per_iter):
        it = list(range(n_iter + 1))
        return {"curve": {"iteration": it, "y": [30.0 + i for i in it], "env_steps": [i * steps_per_iter for i in it],
                          "minutes": [0.5 * i for i in it]}}  # fmt: skip

    series = [("GRPO-DT", {"d": [summary(100, 135_000)]}), ("PPO-DT", {"d": [summary(100, 3500)]}),
              ("ODT", {"d": [summary(20, 320)], "e": [summary(20, 320), summary(20, 330)]})]  # fmt: skip
    fig = curves_axes(plt, "t", ["d", "e"], series, reference={"d": 29.7})
    try:
        ax_env = fig.axes[1]
        fig.canvas.draw()
        width = ax_env.get_window_extent().width
        for line in ax_env.get_lines():
            if line.get_label() == "DT (pretrained)":
                continue
            pixels = ax_env.transData.transform(np.c_[line.get_xdata(), line.get_ydata()])[:, 0]
            assert (pixels.max() - pixels.min()) / width > 0.15, line.get_label()
        assert 0 in ax_env.get_xlim() or ax_env.get_xlim()[0] <= 0  # iteration 0 (no steps yet) stays on it
        legend = fig.axes[2].get_legend()  # one legend a row, the seeds counted in words
        assert [t.get_text() for t in legend.get_texts()] == ["GRPO-DT (1 seed)", "PPO-DT (1 seed)", "ODT (1 seed)",
                                                              "DT (pretrained)"]  # fmt: skip
        assert [t.get_text() for t in fig.axes[5].get_legend().get_texts()] == ["ODT (2 seeds)"]
    finally:
        plt.close(fig)


def test_a_panel_s_dashed_line_is_the_dt_its_runs_start_from():
    # the study's readme panel finetunes README's 300-update DT (1.58), not the shared one (8.19 on the same data)
    from repro.report import reference_dt, reference_name

    panels = {p.name: p.methods for p in registry.ARTEFACTS["study-paper"].panels}
    assert reference_dt(panels["readme"]) == "dt_readme" and reference_name("dt_readme") == "README's DT (pretrained)"
    assert reference_dt(panels["main"]) == reference_dt(panels["controls"]) == "dt"
    assert reference_name("dt") == "DT (pretrained)"
    assert reference_name("dt_reinformer") == "Reinformer (pretrained)"


def test_plot_curves_is_a_thin_entry_point_onto_the_report(tmp_path):
    for seed, ys in ((1, [1.0, 2.0]), (2, [3.0, 4.0])):
        d = tmp_path / f"hopper-random-v2__grpo_dt__{seed}"
        d.mkdir()
        rows = [{"iteration": i, "env_steps": i, "eval/normalized_score": y} for i, y in enumerate(ys)]
        (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "c.png"
    dirs = [str(tmp_path / f"hopper-random-v2__grpo_dt__{s}") for s in (1, 2)]
    subprocess.run([sys.executable, "plot_curves.py", *dirs, "--out", str(out)], cwd=REPO, check=True,
                   capture_output=True)  # fmt: skip
    assert open(out, "rb").read(4) == b"\x89PNG"
    bad = subprocess.run([sys.executable, "plot_curves.py", str(tmp_path / "nope"), "--out", str(out)], cwd=REPO,
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode != 0 and bad.stderr.strip().startswith("error:")
    source = open(os.path.join(REPO, "plot_curves.py")).read()
    assert "from repro.report import" in source and "fill_between" not in source and ".plot(" not in source


def test_progress_counts_runs_and_estimates_the_time_left():
    from repro.execute import Result
    from repro.launch import _Handle, progress_line

    class Job:  # a handle's engine object: running or not
        def __init__(self, running):
            self._running = running

        def running(self):
            return self._running

    class FakeRun:
        def __init__(self, key):
            self.key = key

    handles = [_Handle(FakeRun(f"r{i}"), "local", Job(i in (1, 2))) for i in range(4)]
    results = {"r0": Result("r0", "done", "log", 100.0), "r3": Result("r3", "failed", "log", 300.0)}
    now = time.time()
    handles[2].seen_running = now - 150  # running for 150 s of the 200 s a run takes on average
    counts, line = progress_line(handles, results, now - 400, parallel=2, n_all=6)
    assert counts == (1, 2, 1)
    # left: 2 waiting x 200 s + running ones 200 s (just seen) + 50 s, over 2 slots = 325 s
    assert "1/6 done, 2 running, 1 failed, 2 waiting" in line and "ETA 5m25s" in line


def test_report_with_no_runs_says_so_writes_nothing_and_exits_non_zero(tmp_path, capsys):
    """A report of run directories that hold no evaluation used to be a table of "-" and exit 0."""
    from repro import cli

    runs_dir, out = str(tmp_path / "runs"), str(tmp_path / "out")
    doc = tmp_path / "doc.md"
    doc.write_text("<!-- repro:results:summary -->\nold rows\n<!-- /repro -->\n")
    argv = ["report", "results", "--scale", "paper", "--datasets", "hopper-random-v2", "--runs-dir", runs_dir,
            "--out", out, "--embed", str(doc)]  # fmt: skip
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    root = os.path.join(os.path.abspath(runs_dir), "paper")
    assert err.count("\n") == 1 and err.startswith(f"error: no runs found under {root}: none of the ")
    assert not os.path.exists(out) and doc.read_text() == "<!-- repro:results:summary -->\nold rows\n<!-- /repro -->\n"

    plan = build_plan("results", "paper", ["hopper-random-v2"], None, None, runs_dir, check_tree=False)
    fake_run(plan.runs[0], [1.0, 2.0, 3.0])  # one run with evaluations is enough for a report
    assert cli.main(argv) == 0 and os.path.isfile(os.path.join(out, "results.md")) and "old rows" not in doc.read_text()


def test_dry_run_warns_once_for_each_data_file_that_does_not_exist(tmp_path, monkeypatch, capsys):
    import dataclasses

    from repro import cli

    cpu = registry.SCALES["cpu"]
    missing = str(tmp_path / "no_such.hdf5")
    scale = dataclasses.replace(cpu, datasets={**cpu.datasets, "hopper-medium-v2": ("--dataset-path", missing)})
    monkeypatch.setitem(registry.SCALES, "cpu", scale)
    argv = ["run", "results", "--scale", "cpu", "--dry-run", "--datasets", "hopper-medium-v2", "hopper-random-v2",
            "--runs-dir", str(tmp_path / "runs")]  # fmt: skip
    plan = build_plan("results", "cpu", ["hopper-medium-v2"], runs_dir=str(tmp_path / "runs"))
    readers = [r.key for r in plan.runs if "--dataset-path" in r.argv]
    assert len(readers) > 1  # several runs read the file: still one line

    assert cli.main(argv) == 0
    captured = capsys.readouterr()
    assert captured.err.splitlines() == [f"[repro] warning: data file {missing} does not exist: {len(readers)} run(s) "
                                         f"read it with --dataset-path, e.g. {readers[0]}"]  # fmt: skip
    assert "(dry run: nothing started)" in captured.out and not os.path.exists(tmp_path / "runs")

    open(missing, "wb").close()  # there now: no warning
    assert cli.main(argv) == 0 and capsys.readouterr().err == ""


# ---------------------------------------------------------------------------------------------
# The study at the paper's per-iteration configuration (scale cpu-paper)
def paper_study_runs(artefact, runs_dir):
    return build_plan(artefact, "cpu-paper", runs_dir=runs_dir, check_tree=False).runs


def without_pending(run):
    """The run's flags less those registered as pending that its script does not have yet (they wait, listed)."""
    have = script_fields(run.script)
    flags = parse_flags(run.argv)
    unknown = [f for f in flags if f not in have and "--" + f.removeprefix("--no-") not in have]
    assert all((run.script, f) in registry.PENDING for f in unknown), (run.key, unknown)  # a typo is no excuse
    return merge_flags(*[[f, *v] for f, v in flags.items() if f not in unknown])


def test_cpu_paper_dry_run_lists_every_run_of_the_study(tmp_path):
    runs_dir = str(tmp_path / "runs")
    counts = {}
    for artefact in ("study-paper", "study-paper-ablation"):
        argv = [sys.executable, "-m", "repro", "run", artefact, "--scale", "cpu-paper", "--dry-run"]
        argv += ["--runs-dir", runs_dir]
        out = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, check=True).stdout
        counts[artefact] = [line for line in out.splitlines() if line.startswith("python ")]
    # main: 2 datasets x (1 shared DT + ODT+TD3's one pretraining + 6 methods x 3 seeds); controls: 2 new methods x 3
    # seeds per dataset (ODT+TD3 and GRPO-DT are the main panel's runs); README's DT and GRPO-DT from it (3 seeds) on
    # hopper-random
    assert len(counts["study-paper"]) == 2 * (1 + 1 + 6 * 3) + 2 * 2 * 3 + (1 + 3)
    # the SAC data's shared DT, GRPO-DT and its 4 ablations, 2 seeds each
    assert len(counts["study-paper-ablation"]) == 1 + 5 * 2
    assert len(set(counts["study-paper"])) == len(counts["study-paper"])  # each run once
    assert not os.path.exists(runs_dir)


def test_cpu_paper_seeds_are_new_and_every_method_starts_from_the_one_shared_dt(tmp_path):
    runs_dir = str(tmp_path / "runs")
    old = {r.seed for a in ("study", "study-ablation") for r in build_plan(a, "cpu", check_tree=False).runs}
    assert old == {1, 2, 3}
    runs = paper_study_runs("study-paper", runs_dir) + paper_study_runs("study-paper-ablation", runs_dir)
    shared = [r for r in runs if r.script == "pretrain_dt.py" or registry.METHODS[r.method].shared]
    assert {r.method for r in shared} == {"dt", "dt_readme", "odt_td3_pretraining"}
    pretrain = {r.seed for r in shared}
    finetune = {r.seed for r in runs if r not in shared}
    assert pretrain == {registry.PAPER_PRETRAIN_SEED} and finetune == set(registry.PAPER_SEEDS)
    assert not (old & (pretrain | finetune)) and not (pretrain & finetune)
    by_key = {r.key: r for r in runs}
    for run in runs:
        if registry.METHODS[run.method].pretrained:
            dt = by_key[run.after]
            assert (dt.dataset, dt.seed) == (run.dataset, registry.PAPER_PRETRAIN_SEED)
            start_flag = registry.METHODS[run.method].start_flag
            assert run.argv[run.argv.index(start_flag) + 1] == os.path.join(dt.run_dir, "checkpoint.pt")
        if run.script in registry.DATA_SCRIPTS:  # one data file per dataset, the DT's, whatever the run's seed
            path = run.argv[run.argv.index("--dataset-path") + 1]
            assert path == {"hopper-random-v2": registry.PAPER_RANDOM, "hopper-medium-v2": registry.SHARED_HOPPER}[
                run.dataset]  # fmt: skip
    # ODT+TD3's pretraining (run once, then its runs start from it): as the DT's
    odt_td3 = [r for r in runs if r.method in ("odt_td3_pretraining", "odt_td3_shared", "odt_td3_no_rl")]
    assert {by_key[r.after].method for r in odt_td3 if r.after} == {"odt_td3_pretraining"}
    dt_args = vars(parsed(next(r for r in runs if r.method == "dt")))
    for run in odt_td3:
        flags = parse_flags(run.argv)
        assert flags["--pretrain-updates"] == [str(dt_args["num_updates"])]
        assert flags["--pretrain-seed"] == [str(registry.PAPER_PRETRAIN_SEED)]
        assert flags["--pretrain-batch-size"] == [str(dt_args["batch_size"])]
        assert float(flags["--pretrain-learning-rate"][0]) == dt_args["learning_rate"]


# what each script's runs may set beside the preset: bookkeeping, the budget, and the stated deviations (comments
# at SCALES["cpu-paper"]); everything else must be what the script's preset resolves to for the dataset
# the protocol flags add evaluations only: no training value changes
BOOKKEEPING = {"env_id", "seed", "run_dir", "resume", "pretrained_path", "pretraining_from", "cuda", "dataset_path",
               "iterations", "save_every",
               "protocol_context", "protocol_rtg", "eval_stochastic"}  # fmt: skip
PAPER_DEVIATIONS = {
    "pretrain_dt.py": {"hidden_size", "n_layer", "n_head", "batch_size", "learning_rate", "warmup_steps",
                       "num_updates", "eval_context", "eval_rtg"},
    "odt_td3.py": {"hidden_size", "n_layer", "n_head", "pretrain_updates", "warmup_steps", "pretrain_learning_rate",
                   "pretrain_batch_size", "pretrain_seed"},
}  # fmt: skip


def test_cpu_paper_runs_every_method_at_its_preset(tmp_path):
    runs = paper_study_runs("study-paper", str(tmp_path)) + paper_study_runs("study-paper-ablation", str(tmp_path))
    checked = set()
    for run in runs:
        module = load_script(run.script)
        argv = without_pending(run)
        method_flags = list(registry.METHODS[run.method].flags)
        own = {f[2:].replace("-", "_") for f in parse_flags(method_flags)}
        base = [*method_flags, "--env-id", run.dataset, "--seed", str(run.seed), "--run-dir", run.run_dir]
        for start_flag in ("--pretrained-path", "--pretraining-from"):
            if start_flag in argv:
                base += [start_flag, argv[argv.index(start_flag) + 1]]
        got = vars(module.resolve(tyro.cli(module.Args, args=argv)))
        preset = vars(module.resolve(tyro.cli(module.Args, args=base)))
        diff = {k for k in got if got[k] != preset[k]}
        assert diff <= BOOKKEEPING | PAPER_DEVIATIONS.get(run.script, set()) | own, (run.key, diff)
        if run.script != "pretrain_dt.py" and not registry.METHODS[run.method].shared:
            assert got["iterations"] >= (100 if run.script in ("grpo_dt.py", "ppo_dt.py") else 1), run.key
            assert not got["cuda"]
        checked.add(run.method)
        if run.method == "grpo_dt" and run.dataset == "hopper-medium-v2":  # the numbers the study is about
            assert got["n_traj_sample"] * got["n_reset_points"] * got["group_size"] == 512
            preset = (got["l_traj"], got["l_eval"], got["n_batch"], got["n_updates"], got["c_online"])
            assert preset == (15, 400, 256, 8, 1)
            assert (got["learning_rate"], got["sub_buffer_size"]) == (5e-5, 2048)
        if run.method == "grpo_dt_leval100":
            assert got["l_eval"] == 100
    assert checked == {m for a in ("study-paper", "study-paper-ablation") for p in registry.ARTEFACTS[a].panels
                       for m in p.methods} | {"odt_td3_pretraining"}  # fmt: skip


def test_the_runner_records_the_commit_of_the_tree_each_attempt_ran_from(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()

    def git(*argv):
        return subprocess.run(["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t", *argv],
                              capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip

    assert tree_commit(str(repo)) == "unknown"  # not a git tree
    git("init", "-q")
    (repo / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("commit", "-q", "-m", "first")
    head = git("rev-parse", "--short=12", "HEAD")
    (repo / "untracked.txt").write_text("an untracked file changes no code that ran\n")
    assert tree_commit(str(repo)) == head
    (repo / "a.py").write_text("x = 2\n")
    assert tree_commit(str(repo)) == head + "+modified"


def test_report_gives_the_shared_dts_entropy_and_its_sampled_policy_against_its_mean_action(tmp_path):
    runs_dir = str(tmp_path / "runs")
    plan = build_plan("study-paper", "cpu-paper", ["hopper-medium-v2"], ["dt", "grpo_dt"], 2, runs_dir,
                      check_tree=False)  # fmt: skip
    runs = {(r.method, r.seed): r for r in plan.runs}
    dt = runs[("dt", registry.PAPER_PRETRAIN_SEED)]
    os.makedirs(dt.run_dir)
    rows = [
        {"update": 1000, "train/entropy": 0.07},
        {"update": 1000, "eval/normalized_score": 18.0},
        {"update": 5000, "train/entropy": -1.0},
        {"update": 5000, "eval/normalized_score": 29.6},
    ]
    open(os.path.join(dt.run_dir, "metrics.jsonl"), "w").write("".join(json.dumps(r) + "\n" for r in rows))
    with open(os.path.join(dt.run_dir, "repro.json"), "w") as f:
        json.dump({"identity": dt.identity, "finished": True, "updates": 5000}, f)

    for seed, (mean_action, sampled, entropy) in zip(registry.PAPER_SEEDS, [(30.0, 20.0, -1.2), (32.0, 26.0, -1.0)]):
        fake_run(runs[("grpo_dt", seed)], [mean_action, 40.0], finished=seed == registry.PAPER_SEEDS[0])
        path = os.path.join(runs[("grpo_dt", seed)].run_dir, "metrics.jsonl")
        lines = [json.loads(line) for line in open(path)]
        lines[0].update({"eval/stochastic_score": sampled, "eval/stochastic_entropy": entropy})
        open(path, "w").write("".join(json.dumps(r) + "\n" for r in lines))
    (md_path,) = [p for p in write_report(plan, str(tmp_path / "out")) if p.endswith(".md")]
    md = open(md_path).read()
    row = next(line for line in md.splitlines() if line.startswith("| hopper-medium-v2 | 5000 |"))
    # entropy at the last update; the DT's own score 29.6; mean action (30, 32) -> 31 ± 1, sampled (20, 26) -> 23 ± 3,
    # gap 8; entropy (-1.2, -1.0) -> -1.1 ± 0.1; both seeds' iteration 0, the unfinished one's too
    assert [c.strip() for c in row.strip("|").split("|")] == ["hopper-medium-v2", "5000", "-1.00", "29.60",
                                                              "31.00 ± 1.00", "23.00 ± 3.00", "8.00",
                                                              "-1.10 ± 0.10", "2"]  # fmt: skip


def test_a_pretraining_alone_killed_inside_its_pretraining_is_not_finished(tmp_path):
    """odt_td3.py --iterations 0 saves iteration 0 inside its pretraining too (pretrain_done): the runner must resume
    it, not start ODT+TD3's seeds from half a pretraining."""
    args = {"iterations": 0, "pretrain_updates": 5000, "pretrained_path": None}
    for name, extra, finished in [("inside", {"pretrain_done": 3000}, False), ("after", {}, True)]:
        run_dir = tmp_path / name
        run_dir.mkdir()
        torch.save({"iteration": 0, "n_updates": 5000, "args": args, **extra}, run_dir / "checkpoint.pt")
        assert checkpoint_progress(str(run_dir)) == {"finished": finished, "iteration": 0, "updates": 0}


def test_cpu_paper_study_script_runs_every_run_in_its_order_and_its_dry_run_writes_nothing(tmp_path):
    runs_dir, data_dir = tmp_path / "study-runs", tmp_path / "study-data"
    env = {**os.environ, "STUDY_RUNS_DIR": str(runs_dir), "PUREDT_STUDY_DATA": str(data_dir),
           "PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"]}  # fmt: skip
    script = os.path.join(REPO, "repro", "cpu_paper_study.sh")
    out = subprocess.run(["bash", script, "--dry-run"], env=env, capture_output=True, text=True, check=True).stdout
    lines = out.splitlines()
    # the random stand-in is missing: the script would write it first, where PUREDT_STUDY_DATA says
    stand_in = os.path.join(str(data_dir), os.path.basename(registry.PAPER_RANDOM))
    assert lines[0].startswith("python -m common.datasets --env-id hopper-random-v2 --n-steps 20000 --seed 100")
    assert lines[0].endswith("--out " + stand_in)
    order = []  # each run's first appearance (every call lists the shared runs it starts from again)
    for line in lines:
        if line.startswith("python ") and "--run-dir" in line:
            argv = shlex.split(line)
            run_dir = argv[argv.index("--run-dir") + 1]
            if run_dir not in order:
                order.append(run_dir)
    planned = [r for a in ("study-paper", "study-paper-ablation") for r in build_plan(
        a, "cpu-paper", runs_dir=str(runs_dir), check_tree=False).runs]  # fmt: skip
    assert sorted(order) == sorted({r.run_dir for r in planned})  # every run of both artefacts, under STUDY_RUNS_DIR
    key = {r.run_dir: (r.dataset, r.method, r.seed) for r in planned}
    runs = [key[d] for d in order]
    assert {m for _, m, _ in runs[:2]} == {"dt"}  # the two shared DTs first
    first_random = min(i for i, (d, m, _) in enumerate(runs) if d == "hopper-random-v2" and m != "dt")
    last_sac = max(i for i, (d, _, _) in enumerate(runs) if d == "hopper-medium-v2")
    assert last_sac < first_random  # the SAC data before the stand-in
    sac = [(m, s) for d, m, s in runs if d == "hopper-medium-v2" and m != "dt"]
    assert sorted(sac[:3]) == [("grpo_dt", 101), ("ppo_dt", 101), ("q_grpo_dt", 101)]  # the paper's methods first
    seeds = [s for m, s in sac if m != "odt_td3_pretraining"]
    assert seeds == sorted(seeds)  # one seed of everything before the next
    assert not runs_dir.exists() and not data_dir.exists()  # a dry run starts and writes nothing
    bad = subprocess.run(["bash", script, "--now"], env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--now" in bad.stderr


def test_copied_logs_and_checkpoints_resume_the_study_in_an_empty_runs_folder(tiny):
    """`report --copy-logs DIR --copy-checkpoints`: on a machine that keeps only git's files between sessions, DIR
    alone (copied back into an empty runs folder) resumes an interrupted study: the unfinished GRPO-DT run goes on
    from its checkpoint, its finished DT is not trained again, and DIR drops GRPO-DT's checkpoint once it has
    finished (the DT's stays: other runs start from it)."""
    runs_dir, keep = str(tiny / "runs"), str(tiny / "kept")
    grpo = run_tiny8_and_kill(tiny, runs_dir)
    plan = build_plan("tiny", "tiny8", ["hopper-random-v2"], runs_dir=runs_dir)
    dt = next(r for r in plan.runs if r.method == "dt")
    assert grpo.after == dt.key and read_marker(dt.run_dir)["finished"] and not read_marker(grpo.run_dir)["finished"]
    saved_at = torch.load(os.path.join(grpo.run_dir, "checkpoint.pt"), weights_only=False)["iteration"]
    with open(os.path.join(grpo.run_dir, "metrics.jsonl"), "a") as f:
        f.write('{"iteration": 99, "half a ro')  # the script was appending a row when the copy was made
    copied = copy_run_logs(plan, keep, checkpoints=True)
    kept = {os.path.basename(os.path.dirname(p)) for p in copied if p.endswith("checkpoint.pt")}
    assert kept == {dt.key, grpo.key}  # the unfinished run's, and the DT it starts from
    assert open(os.path.join(keep, "tiny8", grpo.key, "metrics.jsonl")).read().endswith("}\n")  # whole rows only
    shutil.rmtree(runs_dir)  # the next session's machine: only what git kept
    shutil.copytree(os.path.join(keep, "tiny8"), os.path.join(runs_dir, "tiny8"))
    results = {r.key: r for r in launch(plan.runs, LaunchOptions(max_parallel=1), out=open(os.devnull, "w"))}
    assert results[dt.key].status == "skipped" and results[grpo.key].status == "done" and results[grpo.key].resumed
    assert "resumed from" in open(results[grpo.key].log).read()
    assert not os.path.exists(os.path.join(dt.run_dir, "repro.log"))  # the DT never started again: no log at all
    with open(os.path.join(grpo.run_dir, "metrics.jsonl")) as f:
        iterations = [json.loads(line)["iteration"] for line in f]
    assert iterations == list(range(9)) and saved_at >= 2  # from the carried checkpoint on, each iteration once
    # the study finished: the next copy drops the finetuning run's checkpoint, and keeps the DT it started from
    copy_run_logs(plan, keep, checkpoints=True)
    left = glob.glob(os.path.join(keep, "**", "*.pt"), recursive=True)
    assert left == [os.path.join(keep, "tiny8", dt.key, "checkpoint.pt")]
    assert os.path.exists(os.path.join(keep, "tiny8", grpo.key, "metrics.jsonl"))


def test_report_makes_the_same_tables_from_the_copied_logs_alone(tmp_path, capsys):
    """`report --copy-logs`: the runs' logs without their checkpoints are enough to make the report again (the
    study's logs are kept in git that way; a lost run directory loses no table)."""
    runs_dir, logs = str(tmp_path / "runs"), str(tmp_path / "logs")
    plan = build_plan("results", "paper", ["hopper-random-v2"], ["grpo_dt", "ppo_dt"], 2, runs_dir, check_tree=False)
    for k, run in enumerate(plan.runs):
        fake_run(run, [2.0 + k, 30.0, 20.0 * k, 40.0, 60.0 - k], env_step=100 * (k + 1), updates=8 * (k + 1),
                 wall_s=60.0 * (k + 1), commits=["fb2fb28aaaaa"])  # fmt: skip
        open(os.path.join(run.run_dir, "checkpoint.pt"), "wb").write(b"not a log")
    (first,) = write_report(plan, str(tmp_path / "out1"))
    copied = copy_run_logs(plan, logs)
    assert len(copied) == 3 * len(plan.runs) and not [p for p in copied if p.endswith(".pt")]
    shutil.rmtree(runs_dir)  # the run directories are gone: the copies alone
    again = build_plan("results", "paper", ["hopper-random-v2"], ["grpo_dt", "ppo_dt"], 2, logs, check_tree=False)
    (second,) = write_report(again, str(tmp_path / "out2"))
    assert open(first).read() == open(second).read() and "| GRPO-DT |" in open(first).read()
    # copying the runs onto themselves is one line and exit 2, before anything is written
    argv = ["report", "results", "--scale", "paper", "--datasets", "hopper-random-v2", "--runs-dir", logs,
            "--copy-logs", logs, "--out", str(tmp_path / "out3")]  # fmt: skip
    from repro import cli

    assert cli.main(argv) == 2 and not os.path.exists(tmp_path / "out3")
    assert capsys.readouterr().err.count("\n") == 1
    # --copy-checkpoints without --copy-logs has nowhere to keep them: one line and exit 2, nothing written
    argv = ["report", "results", "--scale", "paper", "--runs-dir", logs, "--copy-checkpoints",
            "--out", str(tmp_path / "out4")]  # fmt: skip
    assert cli.main(argv) == 2 and not os.path.exists(tmp_path / "out4")
    assert "--copy-checkpoints needs --copy-logs" in capsys.readouterr().err
