"""python -m repro run|report|list|main-job: every table and figure of the paper as one command.

python -m repro main-job                                # README's main job (--dry-run: print its command)
python -m repro run results --scale cpu                 # Table 1's runs on this machine
python -m repro run results --dry-run                   # the commands, nothing started
python -m repro run ablation --launcher slurm --slurm-partition gpu --gpus-per-run 1
python -m repro run additional --launcher ray --ray-address auto
python -m repro report results --scale cpu              # runs/repro/cpu/report/results.md
"""

from __future__ import annotations

import os
import shlex
import sys
from dataclasses import dataclass
from typing import Literal, Optional

import tyro

from repro.plan import REPO, PlanError, build_plan, main_job_command, main_job_flags, missing_data_paths
from repro.registry import ARTEFACTS, SCALES

ArtefactName = Literal[tuple(ARTEFACTS)]  # type: ignore[valid-type]
ScaleName = Literal[tuple(SCALES)]  # type: ignore[valid-type]


@dataclass
class RunArgs:
    """Run (or continue) every run an artefact needs; finished runs are skipped."""

    artefact: tyro.conf.Positional[ArtefactName]
    """the paper's table or figure (python -m repro list shows them)"""
    scale: ScaleName = "paper"
    """paper: the paper's settings; cpu: small model, short runs, offline data"""
    datasets: Optional[tuple[str, ...]] = None
    """only these datasets of the artefact"""
    methods: Optional[tuple[str, ...]] = None
    """only these methods of the artefact (keys of repro/registry.py's METHODS)"""
    seeds: Optional[int] = None
    """seeds 1..N (default: the scale's, 3 for paper as in the paper, 2 for cpu)"""
    runs_dir: str = os.path.join("runs", "repro")
    """run directories go to <runs-dir>/<scale>/<dataset>__<method>-<scale>__<seed>"""
    dry_run: bool = False
    """print the commands and what is finished, start nothing"""
    launcher: Literal["local", "slurm", "ray"] = "local"
    """local: this machine's cores; slurm: a submitit job array per stage; ray: one Ray task per run"""
    max_parallel: int = 1
    """runs at once (local pool size; the SLURM array's parallelism; a local Ray's size)"""
    cpus_per_run: int = 1
    """CPUs of each SLURM job / Ray task"""
    gpus_per_run: int = 0
    """GPUs of each SLURM job / Ray task"""
    slurm_partition: Optional[str] = None
    """SLURM partition"""
    slurm_time_min: int = 24 * 60
    """SLURM time limit of each job, minutes (a job cut by it resumes on the next `run`)"""
    submitit_cluster: Literal["slurm", "local"] = "slurm"
    """slurm, or submitit's local executor (a machine without SLURM; the tests)"""
    ray_address: Optional[str] = None
    """address of a running Ray cluster (e.g. auto); default: start a local Ray"""
    track: bool = False
    """log every run to Weights & Biases, one group per artefact (<artefact>-<scale>)"""
    wandb_project_name: Optional[str] = None
    """wandb project (default: the scripts' own, puredt)"""
    wandb_entity: Optional[str] = None
    """wandb entity (team)"""


@dataclass
class ReportArgs:
    """Write an artefact's markdown table and PNG figures from its run directories."""

    artefact: tyro.conf.Positional[ArtefactName]
    """the paper's table or figure"""
    scale: ScaleName = "paper"
    """the scale whose runs to read"""
    datasets: Optional[tuple[str, ...]] = None
    """only these datasets"""
    methods: Optional[tuple[str, ...]] = None
    """only these methods"""
    seeds: Optional[int] = None
    """seeds 1..N (default: the scale's)"""
    runs_dir: str = os.path.join("runs", "repro")
    """where `run` put the run directories"""
    out: Optional[str] = None
    """folder for the report (default <runs-dir>/<scale>/report)"""
    embed: tuple[str, ...] = ()
    """markdown files whose `<!-- repro:<artefact>:<table|summary|diagnostics> -->` ... `<!-- /repro -->` blocks get
    this report's tables (docs/results.md and README.md carry the study's)"""
    copy_logs: Optional[str] = None
    """also copy the runs' logs (metrics.jsonl, config.json, repro.json; no checkpoint) to <copy-logs>/<scale>/<run>/,
    from which `report --runs-dir <copy-logs>` makes the same tables (docs/results/logs holds the study's)"""
    copy_checkpoints: bool = False
    """with --copy-logs: also keep there the checkpoints the study needs to go on (unfinished runs', and the
    pretrained DTs runs start from), removing a finetuning run's once it has finished; copying <copy-logs>/<scale>
    back into an empty --runs-dir then resumes the study (how it spans sessions on machines that keep only git's)"""


@dataclass
class ListArgs:
    """List the artefacts, their panels, datasets and methods."""


@dataclass
class MainJobArgs:
    """README's main job: grpo_dt.py on generated hopper-random data at the cpu scale (repro/registry.py),
    pretraining its small DT first (cached); prints the command, then runs it in this process."""

    seed: Optional[int] = None
    """the run's --seed (default: grpo_dt.py's, 1)"""
    dry_run: bool = False
    """print the command, start nothing"""


def cmd_main_job(args: MainJobArgs) -> int:
    print(main_job_command(args.seed), flush=True)
    if args.dry_run:
        return 0
    grpo, pretrain = main_job_flags(args.seed)
    script = os.path.join(REPO, "grpo_dt.py")
    # the script replaces this process: its output, Ctrl-C, exit status and run directory are a direct run's
    os.execv(sys.executable, [sys.executable, script, *grpo[:2], f"--pretrain-flags={shlex.join(pretrain)}", *grpo[2:]])


def cmd_run(args: RunArgs) -> int:
    from repro.execute import run_state
    from repro.launch import LaunchOptions, launch

    plan = build_plan(args.artefact, args.scale, args.datasets, args.methods, args.seeds, args.runs_dir,
                      args.track, args.wandb_project_name, args.wandb_entity)  # fmt: skip
    for line in plan.left_out:
        print(f"[repro] note: {line}")
    for line in missing_data_paths(plan):  # each run that reads it would fail on it
        print(f"[repro] warning: {line}", file=sys.stderr)
    runs = [r for r in plan.runs if r.key not in plan.skipped]
    if plan.artefact.kind == "datasets":
        print(
            f"[repro] {args.artefact} runs nothing: `python -m repro report {args.artefact}` computes it from the data"
        )
        return 0
    if args.dry_run:
        for run in runs:
            state, why = run_state(run)
            print(run.display() + ("" if state == "new" else f"  # {state} {why}".rstrip()))
        for run in plan.runs:  # the rest of the plan too: a run that waits for a script or flag is still planned
            if run.key in plan.skipped:
                print(run.display() + f"  # waits: {plan.skipped[run.key]}")
        waiting = f", {len(plan.skipped)} more wait for the tree" if plan.skipped else ""
        print(f"[repro] {len(runs)} runs{waiting} (dry run: nothing started)")
        return 0
    opts = LaunchOptions(
        args.launcher, args.max_parallel, args.cpus_per_run, args.gpus_per_run, args.slurm_partition,
        args.slurm_time_min, args.submitit_cluster, args.ray_address,
        os.path.join(args.runs_dir, "submitit"), f"repro-{args.artefact}",
    )  # fmt: skip
    results = launch(runs, opts)
    failed = [r for r in results if not r.ok]
    print(f"[repro] {args.artefact} ({args.scale}): {sum(r.status == 'done' for r in results)} ran, "
          f"{sum(r.status == 'skipped' for r in results)} were finished before, {len(failed)} failed")  # fmt: skip
    for r in failed:
        print(f"[repro]   {r.status} {r.key}: {r.message} (log: {r.log})")
    return 1 if failed else 0


def cmd_report(args: ReportArgs) -> int:
    from repro.report import write_report

    plan = build_plan(args.artefact, args.scale, args.datasets, args.methods, args.seeds, args.runs_dir,
                      check_tree=False)  # fmt: skip
    out = args.out or os.path.join(args.runs_dir, args.scale, "report")
    if args.copy_checkpoints and args.copy_logs is None:
        raise PlanError("--copy-checkpoints needs --copy-logs DIR (where to keep them)")
    if args.copy_logs is not None and os.path.abspath(args.copy_logs) == os.path.abspath(args.runs_dir):
        raise PlanError(f"--copy-logs {args.copy_logs} is where the runs are (--runs-dir): nothing to copy")
    for path in write_report(plan, out, args.embed):
        print(f"wrote {path}")
    if args.copy_logs is not None:
        from repro.report import copy_run_logs

        copied = copy_run_logs(plan, args.copy_logs, args.copy_checkpoints)
        n_pt = sum(p.endswith(".pt") for p in copied)
        checkpoints = f" and {n_pt} checkpoints" if args.copy_checkpoints else ""
        print(f"copied {len(copied) - n_pt} log files{checkpoints} to {os.path.join(args.copy_logs, args.scale)}")
    return 0


def cmd_list(_: ListArgs) -> int:
    for name, art in ARTEFACTS.items():
        print(f"{name}  ({art.label}, {art.kind}): {art.caption}")
        for panel in art.panels:
            print(f"  {panel.name}: {panel.title}; datasets {', '.join(panel.datasets)}")
            print(f"     methods {', '.join(panel.methods) or '-'}")
    return 0


def main(argv=None) -> int:
    args = tyro.extras.subcommand_cli_from_dict(
        {"run": RunArgs, "report": ReportArgs, "list": ListArgs, "main-job": MainJobArgs},
        args=argv,
        prog="python -m repro",
    )
    try:
        if isinstance(args, MainJobArgs):
            return cmd_main_job(args)
        if isinstance(args, RunArgs):
            return cmd_run(args)
        if isinstance(args, ReportArgs):
            return cmd_report(args)
        return cmd_list(args)
    except PlanError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
