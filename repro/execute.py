"""One run, as a user would start it: skip it when finished, continue it with --resume, log its output.

``execute_run`` is what every launcher calls (in a thread, a submitit job or a Ray task), so it takes
and returns plain picklable data. A run directory made by the runner holds, besides what the
script writes (config.json, metrics.jsonl, checkpoint.pt):

- ``repro.json``: the command the run belongs to, written before it starts, and ``finished`` with the
  counters read from its last checkpoint once it has finished; ``wall_s``, the seconds of its attempts,
  written every CLOCK_EVERY_S while one runs (an attempt killed with the runner, as a machine's shutdown kills
  it, keeps all but its last CLOCK_EVERY_S);
  ``commits``, the git commit of the tree each attempt ran from (``+modified`` when tracked files differed from
  it), so that the report can say what code made the numbers;
- ``repro.log``: the script's output, appended over restarts.

"Finished" is what the scripts record in checkpoint.pt: pretrain_dt.py's ``finished`` flag, or the
finetuning scripts' ``iteration`` equal to their ``--iterations``.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from dataclasses import dataclass
from typing import Optional

MARKER = "repro.json"
LOG = "repro.log"
# Counters a checkpoint may hold, by script: gradient updates of the policy and the iteration reached.
UPDATE_KEYS = ("n_policy_updates", "n_updates", "update")
# How often a running attempt's seconds are written to repro.json: only the end of a run used to write them, so
# the study's runs, which a session's end kills and the next resumes, reported a tenth of their wall time.
CLOCK_EVERY_S = 60.0


@dataclass
class Result:
    key: str
    status: str
    """done (ran to its end now), skipped (finished before), failed, or blocked (its pretraining failed)"""
    log: str
    seconds: float = 0.0
    message: str = ""
    resumed: bool = False
    """it continued from a checkpoint an earlier, interrupted attempt left"""

    @property
    def ok(self) -> bool:
        return self.status in ("done", "skipped")


def checkpoint_progress(run_dir: str) -> Optional[dict]:
    """{finished, iteration, updates} from run_dir/checkpoint.pt, or None when there is none."""
    path = os.path.join(run_dir, "checkpoint.pt")
    if not os.path.exists(path):
        return None
    import torch  # only here: planning and dry runs need no torch

    ck = torch.load(path, map_location="cpu", weights_only=False)
    args = ck.get("args") or {}
    if "iteration" in ck:  # finetuning scripts: finished when the last iteration is saved
        iteration = int(ck["iteration"])
        finished = bool(ck.get("finished", iteration >= int(args.get("iterations", float("inf")))))
        # odt_td3.py's checkpoints inside its pretraining are iteration 0 too: a pretraining alone (--iterations 0)
        # killed there is not finished
        finished = finished and "pretrain_done" not in ck
    else:  # pretrain_dt.py
        iteration = int(ck.get("update", 0))
        finished = bool(ck.get("finished", False))
    updates = next((int(ck[k]) for k in UPDATE_KEYS if k in ck), None)
    if updates is not None and "n_updates" in ck and "n_policy_updates" not in ck and "pretrain_updates" in args:
        # odt_td3.py counts its own pretraining's actor updates too; the table reports the online ones
        updates -= int(args["pretrain_updates"] or 0) if args.get("pretrained_path") is None else 0
    return {"finished": finished, "iteration": iteration, "updates": updates}


def read_marker(run_dir: str) -> Optional[dict]:
    path = os.path.join(run_dir, MARKER)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def write_marker(run_dir: str, marker: dict) -> None:
    tmp = os.path.join(run_dir, MARKER + ".tmp")
    with open(tmp, "w") as f:
        json.dump(marker, f, indent=1)
    os.replace(tmp, os.path.join(run_dir, MARKER))


def run_state(run) -> tuple[str, str]:
    """(new | partial | finished | conflict, why) for a Run, from its directory alone."""
    if not os.path.isdir(run.run_dir) or not os.listdir(run.run_dir):
        return "new", ""
    marker = read_marker(run.run_dir)
    if marker is None:
        return "conflict", f"{run.run_dir} exists but was not made by repro (no {MARKER}); move it away"
    if marker.get("identity") != run.identity:
        return "conflict", (
            f"{run.run_dir} holds a run of another command ({' '.join(marker.get('identity', []))}); "
            "move it away or use another --runs-dir"
        )
    if marker.get("finished"):
        return "finished", ""
    progress = checkpoint_progress(run.run_dir)
    if progress is None:
        return "new", ""
    if progress["finished"]:
        return "finished", ""
    return "partial", f"at iteration {progress['iteration']}"


def execute_run(run) -> Result:
    """Run one registered command to its end (or skip it); never raises for the run's own failure."""
    log = os.path.join(run.run_dir, LOG)
    t0 = time.time()
    try:
        state, why = run_state(run)
        if state == "conflict":
            return Result(run.key, "failed", log, 0.0, why)
        if state == "finished":
            finish_marker(run)
            return Result(run.key, "skipped", log)
        os.makedirs(run.run_dir, exist_ok=True)
        previous = read_marker(run.run_dir) or {}
        commits = list(previous.get("commits", []))
        if (commit := tree_commit(run.repo)) not in commits:
            commits.append(commit)
        write_marker(run.run_dir, {"identity": run.identity, "command": run.display(), "finished": False,
                                   "wall_s": float(previous.get("wall_s", 0.0)), "commits": commits})  # fmt: skip
        env = {**os.environ, **run.env}
        with open(log, "a") as f:
            f.write(f"\n# repro {time.strftime('%Y-%m-%d %H:%M:%S')} ({f'{state} {why}'.strip()}): {run.display()}\n")
            f.flush()
            rc = run_with_clock(run, env, f, float(previous.get("wall_s", 0.0)), t0)
        seconds = time.time() - t0
        if rc != 0:
            return Result(run.key, "failed", log, seconds, f"exit status {rc}", state == "partial")
        progress = checkpoint_progress(run.run_dir)
        if progress is None or not progress["finished"]:
            return Result(run.key, "failed", log, seconds, "exited 0 but its checkpoint is not finished")
        finish_marker(run, progress)
        return Result(run.key, "done", log, seconds, "", state == "partial")
    except Exception as e:  # a launcher must hear of every failure, whatever it is
        return Result(run.key, "failed", log, time.time() - t0, f"{type(e).__name__}: {e}")


def run_with_clock(run, env: dict, log, wall_s: float, t0: float) -> int:
    """Run ``run``'s command to its end, writing ``wall_s`` (the earlier attempts') plus this attempt's seconds
    into repro.json every CLOCK_EVERY_S and at the end; returns its exit status.

    The child is killed if the runner is interrupted here, as ``subprocess.run`` would do."""

    def clock():
        write_marker(run.run_dir, {**(read_marker(run.run_dir) or {}), "wall_s": wall_s + time.time() - t0})

    with subprocess.Popen(run.command(), cwd=run.repo, env=env, stdout=log, stderr=subprocess.STDOUT) as process:
        try:
            while True:
                try:
                    rc = process.wait(timeout=CLOCK_EVERY_S)
                    break
                except subprocess.TimeoutExpired:
                    clock()
        except BaseException:
            process.kill()
            raise
    clock()
    return rc


def tree_commit(repo: str) -> str:
    """The commit ``repo`` is at, with ``+modified`` when a tracked file differs from it; "unknown" outside git."""

    def git(*argv):
        return subprocess.run(["git", "-C", repo, *argv], capture_output=True, text=True, check=True).stdout.strip()

    try:
        commit = git("rev-parse", "--short=12", "HEAD")
        return commit + ("+modified" if git("status", "--porcelain", "--untracked-files=no") else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def finish_marker(run, progress: Optional[dict] = None) -> None:
    """Record a finished run and its counters, so that later checks need not load its checkpoint."""
    marker = read_marker(run.run_dir) or {"identity": run.identity, "command": run.display()}
    if marker.get("finished"):
        return
    progress = progress or checkpoint_progress(run.run_dir) or {}
    write_marker(run.run_dir, {**marker, "finished": True, **progress})
