"""From an artefact and a scale to the list of runs: each one command line and one run directory.

A run is named as the scripts name their own runs, ``<dataset>__<exp-name>__<seed>`` with exp-name
``<method>-<scale>``, under ``<runs-dir>/<scale>/``; runs that several artefacts need (Table 1's
GRPO-DT runs are also Fig. exp_main's and the ablations' baseline) are the same run directory.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import shlex
import sys
from collections import Counter
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Optional

from repro.registry import ARTEFACTS, DATA_SCRIPTS, MAIN_JOB_DATASET, METHODS, PENDING, SCALES, Artefact, Scale

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class PlanError(ValueError):
    """A user mistake in what to run (unknown dataset, method, ...): one line, non-zero exit."""


@dataclass
class Run:
    key: str
    """run name, the basename of run_dir: <dataset>__<method>-<scale>__<seed>"""
    method: str
    dataset: str
    seed: int
    script: str
    argv: list[str]
    """the script's flags, --resume included (a finished run is skipped before it starts)"""
    run_dir: str
    repo: str = REPO
    python: str = sys.executable
    env: dict = field(default_factory=dict)
    """extra environment variables (the wandb group)"""
    after: Optional[str] = None
    """key of the run whose checkpoint this one starts from"""
    identity: list[str] = field(default_factory=list)
    """argv without the pass-through flags (--track, wandb names): what must match to reuse a run dir"""

    def command(self) -> list[str]:
        return [self.python, os.path.join(self.repo, self.script), *self.argv]

    def display(self) -> str:
        """The command as a user types it at the repository root (paths inside it relative)."""
        prefix = self.repo.rstrip(os.sep) + os.sep
        return shlex.join(
            ["python", self.script, *(a[len(prefix) :] if a.startswith(prefix) else a for a in self.argv)]
        )


def parse_flags(tokens) -> dict[str, list[str]]:
    """['--a', '1', '--b', '--c=x'] -> {'--a': ['1'], '--b': [], '--c': ['x']} (order kept)."""
    out: dict[str, list[str]] = {}
    key = None
    for tok in tokens:
        if tok.startswith("--"):
            key, _, value = tok.partition("=")
            out[key] = [value] if value else []
        elif key is None:
            raise PlanError(f"flag list must start with a --flag, got {tok!r}")
        else:
            out[key].append(tok)
    return out


def merge_flags(*flag_lists) -> list[str]:
    """Concatenate flag lists, a later list's value of a flag replacing an earlier one's."""
    merged: dict[str, list[str]] = {}
    for flags in flag_lists:
        for key, values in parse_flags(flags).items():
            merged.pop(key, None)
            merged[key] = values
    return [tok for key, values in merged.items() for tok in (key, *values)]


def scale_datasets(datasets, scale: Scale, substitute: bool = True) -> tuple[list[str], list[str], list[str]]:
    """(datasets the scale runs for these, in order and without repeats; those it leaves out; lines
    naming the substitutions it made)."""
    kept, dropped, swapped = [], [], []
    for name in datasets:
        if scale.datasets is not None and name not in scale.datasets:
            name_sub = scale.substitutes.get(name) if substitute else None
            if name_sub is None:
                dropped.append(name)
                continue
            swapped.append(f"{name} runs as {name_sub}")
            name = name_sub
        if name not in kept:
            kept.append(name)
    return kept, dropped, swapped


@lru_cache(maxsize=None)
def load_script(script: str, repo: str = REPO):
    """A script imported by path as a module (its ``if __name__ == "__main__":`` block does not run)."""
    path = os.path.join(repo, script)
    name = f"_repro_script_{os.path.splitext(os.path.basename(script))[0]}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the class is built
    if repo not in sys.path:
        sys.path.insert(0, repo)  # the scripts import common/ from the repository root
    spec.loader.exec_module(module)
    return module


def script_fields(script: str, repo: str = REPO) -> frozenset:
    """The fields of a script's tyro Args, as --flag names."""
    return frozenset("--" + f.name.replace("_", "-") for f in dataclasses.fields(load_script(script, repo).Args))


def missing_reason(script: str, flags, repo: str = REPO) -> Optional[str]:
    """Why a command cannot run in this tree yet (a PENDING flag its script does not have), or None."""
    if not os.path.exists(os.path.join(repo, script)):
        return f"{script} is not in this tree"
    pending = [f for f in parse_flags(flags) if (script, f) in PENDING]
    if pending:
        have = script_fields(script, repo)
        absent = [f for f in pending if f not in have and "--no-" + f[2:] not in have]
        if absent:
            why = "; ".join(dict.fromkeys(PENDING[(script, f)] for f in absent))  # each reason once, in order
            return f"{script} has no {', '.join(absent)} yet: {why}"
    return None


DATA_PATH_FLAGS = ("--dataset-path",)
"""Flags whose value is a data file a run reads (also inside a --pretrain-flags string)."""


def missing_data_paths(plan: "Plan") -> list[str]:
    """One line per data file the plan's runs name (``DATA_PATH_FLAGS``) that does not exist, with how many runs
    read it: a dry run must say so before a real run fails on it, once per run. Relative paths are read from the
    repository root, where the runs start."""
    readers: dict[str, list[str]] = {}
    for run in plan.runs:
        flags = parse_flags(run.argv)
        values = [v for f in DATA_PATH_FLAGS for v in flags.get(f, [])[:1]]
        for inner in flags.get("--pretrain-flags", [])[:1]:
            inner_flags = parse_flags(shlex.split(inner))
            values += [v for f in DATA_PATH_FLAGS for v in inner_flags.get(f, [])[:1]]
        for value in values:
            readers.setdefault(value, []).append(run.key)
    lines = []
    for path, keys in readers.items():
        full = os.path.join(plan.runs[0].repo, path)  # an absolute path stays as it is
        if not os.path.isfile(full):
            what = "is a directory, not a dataset file" if os.path.isdir(full) else "does not exist"
            lines.append(f"data file {path} {what}: {len(keys)} run(s) read it with --dataset-path, e.g. {keys[0]}")
    return lines


def main_job_flags(seed: Optional[int] = None) -> tuple[list[str], list[str]]:
    """README's main job as (grpo_dt.py's flags without --pretrain-flags, the flags of its --pretrain-flags): the cpu
    scale's GRPO-DT run on MAIN_JOB_DATASET, pretraining on demand with the cpu scale's pretraining and data flags,
    --no-cuda dropped from both. ``seed`` adds --seed (default: grpo_dt.py's own, 1)."""
    cpu = SCALES["cpu"]
    pretrain = merge_flags(cpu.flags["pretrain_dt.py"], cpu.datasets[MAIN_JOB_DATASET])
    grpo = merge_flags(
        ["--env-id", MAIN_JOB_DATASET], cpu.flags["grpo_dt.py"], [] if seed is None else ["--seed", str(seed)]
    )
    return [t for t in grpo if t != "--no-cuda"], [t for t in pretrain if t != "--no-cuda"]


def main_job_command(seed: Optional[int] = None) -> str:
    """README's main job as a user types it at the repository root (``python -m repro main-job --dry-run``)."""
    grpo, pretrain = main_job_flags(seed)
    env_id, rest = grpo[:2], grpo[2:]
    return (
        shlex.join(["python", "grpo_dt.py", *env_id])
        + f' --pretrain-flags="{shlex.join(pretrain)}" '
        + shlex.join(rest)
    )


@dataclass
class Plan:
    name: str
    """the artefact's key in ARTEFACTS"""
    artefact: Artefact
    scale_name: str
    runs: list[Run]
    """every run, each once, a pretraining before the runs that start from it"""
    panels: list[tuple]
    """(Panel, datasets, methods) as this plan reads them"""
    left_out: list[str]
    """lines saying what the scale or the tree cannot run and why"""
    skipped: dict = field(default_factory=dict)
    """run key -> reason it is not run (its script or flag is not in the tree yet)"""


def build_plan(
    artefact: str,
    scale: str = "paper",
    datasets: Optional[list[str]] = None,
    methods: Optional[list[str]] = None,
    seeds: Optional[int] = None,
    runs_dir: str = os.path.join("runs", "repro"),
    track: bool = False,
    wandb_project_name: Optional[str] = None,
    wandb_entity: Optional[str] = None,
    check_tree: bool = True,
    repo: str = REPO,
    python: str = sys.executable,
) -> Plan:
    """The runs an artefact needs at a scale, optionally narrowed to some datasets / methods / seeds."""
    if artefact not in ARTEFACTS:
        raise PlanError(f"unknown artefact '{artefact}'; known: {', '.join(ARTEFACTS)}")
    if scale not in SCALES:
        raise PlanError(f"unknown scale '{scale}'; known: {', '.join(SCALES)}")
    art, sc = ARTEFACTS[artefact], SCALES[scale]
    n_seeds = seeds if seeds is not None else (art.seeds or sc.seeds)
    if n_seeds < 1:
        raise PlanError(f"--seeds must be at least 1, got {n_seeds}")
    runs_root = os.path.abspath(os.path.join(runs_dir, scale))
    left_out: list[str] = []
    panels, all_datasets, all_methods = [], set(), set()
    for panel in art.panels:
        # only a figure's panel takes a stand-in dataset; a table's row is its dataset (and the dataset
        # tables describe the data itself), so there another dataset never stands in
        ds, dropped, swapped = scale_datasets(panel.datasets, sc, substitute=art.kind == "curves")
        if dropped:
            left_out.append(f"panel {panel.name}: the {scale} scale has no data for {', '.join(dropped)}")
        if swapped:
            left_out.append(f"panel {panel.name}: at the {scale} scale {'; '.join(swapped)}")
        all_datasets.update(ds)
        all_methods.update(panel.methods)
        ds = [d for d in ds if datasets is None or d in datasets]
        ms = [m for m in panel.methods if methods is None or m in methods]
        panels.append((panel, ds, ms))
    for name in datasets or []:
        if name not in all_datasets:
            raise PlanError(f"dataset '{name}' is not in {artefact} at the {scale} scale; its datasets: "
                            f"{', '.join(sorted(all_datasets))}")  # fmt: skip
    for name in methods or []:
        if name not in all_methods:
            raise PlanError(f"method '{name}' is not in {artefact}; its methods: {', '.join(sorted(all_methods))}")

    runs: dict[str, Run] = {}
    skipped: dict[str, str] = {}
    waits_for: dict[str, str] = {}  # run key -> the missing flag's reason it waits for, directly or through `after`
    pretrain_seed = sc.pretrain_seed  # None: each seed's runs start from the pretraining of that seed

    def add(method: str, dataset: str, seed: int) -> str:
        key = f"{dataset}__{method}-{scale}__{seed}"
        if key in runs:
            return key
        m = METHODS[method]
        after = add(m.pretrained, dataset, seed if pretrain_seed is None else pretrain_seed) if m.pretrained else None
        run_dir = os.path.join(runs_root, key)
        data_flags = sc.datasets.get(dataset, ()) if (sc.datasets and m.script in DATA_SCRIPTS) else ()
        argv = merge_flags(
            sc.flags.get(m.script, ()),
            sc.flags.get(method, ()),  # the scale's flags for this method alone (after its script's)
            data_flags,
            m.flags,
            ["--env-id", dataset, "--seed", str(seed), "--run-dir", run_dir],
            [m.start_flag, os.path.join(runs[after].run_dir, "checkpoint.pt")] if after else [],
        )
        identity = list(argv)
        passthrough = ["--track"] if track else []
        passthrough += ["--wandb-project-name", wandb_project_name] if (track and wandb_project_name) else []
        passthrough += ["--wandb-entity", wandb_entity] if (track and wandb_entity) else []
        env = {"WANDB_RUN_GROUP": f"{artefact}-{scale}", "WANDB_JOB_TYPE": method} if track else {}
        runs[key] = Run(key, method, dataset, seed, m.script, [*argv, *passthrough, "--resume"], run_dir, repo,
                        python, env, after, identity)  # fmt: skip
        if check_tree:
            reason = missing_reason(m.script, argv, repo)
            if reason is not None:
                waits_for[key] = reason
            elif after in skipped:
                reason = f"starts from {after}, which cannot run: {skipped[after]}"
                waits_for[key] = waits_for[after]
            if reason is not None:
                skipped[key] = reason
        return key

    for _, ds, ms in panels:
        for dataset in ds:
            for method in ms:
                # a scale with one shared pretraining runs the DT itself once, at its pretraining seed
                shared = pretrain_seed is not None and (METHODS[method].script == "pretrain_dt.py" or
                                                        METHODS[method].shared)  # fmt: skip
                for seed in [pretrain_seed] if shared else range(sc.first_seed, sc.first_seed + n_seeds):
                    add(method, dataset, seed)
    # counted by the exact reason: "grpo_dt.py has no ..." is also a substring of "q_grpo_dt.py has no ..."
    waiting = Counter(waits_for.values())
    left_out += [f"{waiting[reason]} runs wait for: {reason}" for reason in sorted(waiting)]
    return Plan(artefact, art, scale, list(runs.values()), panels, left_out, skipped)
