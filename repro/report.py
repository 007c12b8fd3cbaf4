"""Run directories -> the paper's table (markdown, our numbers beside the paper's) and figures (PNG).

Reads only what the scripts write: ``metrics.jsonl`` (one JSON row per iteration, or per pretraining
update for pretrain_dt.py), ``config.json``, and the counters of the last checkpoint (through the
runner's ``repro.json`` when it holds them). Over seeds, every number is the mean and the standard
deviation (numpy's, ddof=0) of the per-seed values.

- final score: the mean of the last ``FINAL_EVALS`` evaluations of a finished run after iteration 0
  (``eval/normalized_score``, the D4RL score x100; one fixed-seed evaluation swings by several points
  from one iteration to the next); for pretrain_dt.py the last evaluation, the score of the checkpoint
  the finetuning methods start from;
- start: the evaluation at iteration 0, the policy a finetuning run starts from (ODT and ODT+TD3: their own
  pretraining's; the others: the shared DT checkpoint's, on the run's evaluation seeds);
- best score: the highest evaluation after iteration 0 (iteration 0 is the pretrained policy's);
- env steps and gradient updates: what the run used online (pretrain_dt.py: its offline updates);
- wall time: the seconds the runner measured around the script, summed over its attempts (``repro.json``).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import sys
from collections import Counter
from typing import Optional, Sequence

import numpy as np

from repro.execute import checkpoint_progress, read_marker
from repro.paper import DATASET_STATS, TABLE1
from repro.plan import REPO, Plan, PlanError, merge_flags, parse_flags
from repro.registry import ADROIT, ANTMAZE, METHODS, MUJOCO, SCALES

METRIC = "eval/normalized_score"
# The study's common protocol (common/evaluation.py's protocol_evaluations): one context and target return for every
# method, and the sampled policy's score; runs without the scripts' --protocol-* flags have neither
PROTOCOL_METRIC = "eval/protocol_score"
STOCHASTIC_METRIC = "eval/stochastic_score"
# the protocol's own evaluations are the study's cost, not the method's: the wall-time axis leaves them out
STUDY_TIMES = ("time/protocol_eval", "time/stochastic_eval")
WALL_BUDGET_MIN = 60.0  # the equal-wall-time question a CPU user asks: which method is furthest after one hour?
DATA_SEED = 1  # a generated stand-in depends on the seed; the table shows seed 1's, the DT seed-1 run's data
GENERATED_STEPS = "1000000"  # the scripts' default --generated-steps
FINAL_EVALS = 3  # a run's final score: the mean of its last 3 evaluations (less noisy than the last one alone)
DIAG_ITERS = 10  # the diagnostics table averages each run's last 10 iterations
# (column, metric keys that fill it, first found): what explains a score that does not follow the paper
DIAGNOSTICS = (
    ("clip fraction", ("train/clip_frac",)),
    ("KL", ("train/kl", "train/approx_kl")),
    ("entropy", ("train/entropy",)),
    ("kept fraction", ("sub/kept_fraction",)),
    ("seq. log-ratio std", ("train/log_ratio_seq_std",)),
    ("stale share", ("train/stale_fraction",)),
    ("critic loss", ("train/critic_loss", "train/q_loss")),
    ("value expl. var.", ("gae/explained_variance",)),
    ("stochastic rollout return", ("rollout/full_return", "rollout/return")),
)


def read_rows(run_dir: str) -> list[dict]:
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} does not exist (is {run_dir} a run directory?)")
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def read_curve(run_dir: str, metric: str = METRIC, rows: Optional[list[dict]] = None) -> dict[str, list[float]]:
    """{'iteration', 'env_steps', 'y', 'minutes': lists, 'pretraining': bool} over the rows of metrics.jsonl that
    carry ``metric`` (``rows``: those rows, already read). 'minutes': the online phase's logged seconds up to that
    row (its time/* metrics from iteration 1 on, the protocol's own evaluations left out), in minutes."""
    xs, steps, ys, minutes, pretraining, spent = [], [], [], [], False, 0.0
    for row in rows if rows is not None else read_rows(run_dir):
        if row.get("iteration", 0) > 0:  # the online phase's seconds: iteration 0 holds a pretraining's, if any
            spent += sum(v for k, v in row.items() if k.startswith("time/") and k not in STUDY_TIMES)
        if metric in row:
            pretraining = "iteration" not in row  # pretrain_dt.py logs per update
            xs.append(row.get("iteration", row.get("update")))
            steps.append(row.get("env_steps", 0))
            ys.append(float(row[metric]))
            minutes.append(spent / 60)
    return {"iteration": xs, "env_steps": steps, "y": ys, "minutes": minutes, "pretraining": pretraining}


def summarize_run(run_dir: str, metric: str = METRIC) -> Optional[dict]:
    """A run's final / best score, env steps, updates and curve; None when it has no metrics yet."""
    if not os.path.exists(os.path.join(run_dir, "metrics.jsonl")):
        return None
    rows = read_rows(run_dir)
    curve = read_curve(run_dir, metric, rows)
    if not curve["y"]:
        return None
    marker = read_marker(run_dir) or {}
    progress = marker if marker.get("finished") else (checkpoint_progress(run_dir) or {})
    online = [y for x, y in zip(curve["iteration"], curve["y"]) if x and x > 0] or curve["y"]
    bad = [x for x, y in zip(curve["iteration"], curve["y"]) if not math.isfinite(y)]
    config_path = os.path.join(run_dir, "config.json")
    config = json.load(open(config_path)) if os.path.exists(config_path) else {}
    final = curve["y"][-1] if curve["pretraining"] else float(np.mean(online[-FINAL_EVALS:]))
    tail = [r for r in rows if r.get("iteration", 0) > 0][-DIAG_ITERS:]
    diag = {}
    for column, keys in DIAGNOSTICS:
        key = next((k for k in keys if any(k in r for r in tail)), None)
        if key is not None:
            diag[column] = float(np.mean([r[key] for r in tail if key in r]))
    protocol = read_curve(run_dir, PROTOCOL_METRIC, rows)
    stochastic = read_curve(run_dir, STOCHASTIC_METRIC, rows)
    return {
        "run_dir": run_dir,
        "protocol": scores(protocol) if protocol["y"] else None,
        "stochastic": scores(stochastic) if stochastic["y"] else None,
        "protocol_curve": protocol,
        "finished": bool(progress.get("finished")),
        "iteration": progress.get("iteration", curve["iteration"][-1]),
        "final": final,
        "start": None if curve["pretraining"] or curve["iteration"][0] != 0 else curve["y"][0],
        "wall_s": wall_seconds(marker, rows),
        "diag": diag,
        "best": max(online) if not bad else float("nan"),
        "env_steps": float(curve["env_steps"][-1]),
        "updates": progress.get("updates"),
        "curve": curve,
        "nonfinite": bad,
        "dataset_source": config.get("dataset_source", ""),
    }


def wall_seconds(marker: dict, rows: list[dict]) -> Optional[float]:
    """A run's wall time: the runner's clock (repro.json), or the run's own logged seconds (every time/* metric
    of every row) where those are more. Before the runner wrote its clock while an attempt ran, an attempt killed
    by a machine's shutdown recorded none of its time, and a run resumed over several sessions showed only its
    last attempt's minutes (the study's IQL seed: 17.6 of its 166 online minutes)."""
    logged = sum(v for row in rows for k, v in row.items() if k.startswith("time/"))
    clock = marker.get("wall_s")
    return None if clock is None and not logged else max(clock or 0.0, logged)


def scores(curve: dict) -> dict:
    """start (iteration 0, or None), final (mean of the last FINAL_EVALS after iteration 0) and best of a curve."""
    online = [y for x, y in zip(curve["iteration"], curve["y"]) if x and x > 0] or curve["y"]
    start = curve["y"][0] if curve["iteration"][0] == 0 and not curve["pretraining"] else None
    final = curve["y"][-1] if curve["pretraining"] else float(np.mean(online[-FINAL_EVALS:]))
    return {"start": start, "final": final, "best": max(online)}


def at_budget(curve: dict, axis: str, budget: float) -> Optional[float]:
    """The score of the last evaluation whose ``axis`` ('env_steps' or 'minutes') is within ``budget``; None when the
    run's first online evaluation is already past it."""
    inside = [y for x, b, y in zip(curve["iteration"], curve[axis], curve["y"]) if x and x > 0 and b <= budget]
    return inside[-1] if inside else None


def mean_std(values) -> tuple[float, float]:
    """Mean and std over the values given; the std is NaN for a single value (one seed has no spread to show,
    and "± 0.00" would claim one)."""
    a = np.asarray([v for v in values if v is not None], dtype=float)
    if not len(a):
        return float("nan"), float("nan")
    return float(a.mean()), (float(a.std()) if len(a) > 1 else float("nan"))


def fmt(mean: float, std: float, digits: int = 2) -> str:
    if math.isnan(mean):
        return "-"  # no finished seed
    if not math.isfinite(mean):
        return "non-finite"
    return f"{mean:,.{digits}f}" + ("" if math.isnan(std) else f" ± {std:,.{digits}f}")


def collect(plan: Plan) -> tuple[dict, list[str]]:
    """{(dataset, method): [summary per finished seed]} and lines about what is missing or wrong."""
    cells: dict[tuple, list] = {}
    notes: list[str] = []
    for run in plan.runs:
        s = summarize_run(run.run_dir)
        cells.setdefault((run.dataset, run.method), [])
        if s is None:
            notes.append(f"missing: {run.key}" + (f" ({plan.skipped[run.key]})" if run.key in plan.skipped else ""))
            continue
        if s["nonfinite"]:
            notes.append(f"NON-FINITE score in {run.run_dir} at iterations {s['nonfinite']}")
        if not s["finished"]:
            notes.append(f"not finished (left out of the table): {run.key} at iteration {s['iteration']}")
        s["seed"] = run.seed
        cells[(run.dataset, run.method)].append(s)
    return cells, notes


def table_markdown(plan: Plan, cells: dict) -> str:
    """One row per (dataset, method): our mean ± std over finished seeds, the paper's Table 1 beside."""
    lines = [
        f"| dataset | method | start (iteration 0) | final score (mean of last {FINAL_EVALS}) | best score | "
        "env steps | gradient updates | wall time (min) | seeds | paper (Table 1) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    shown = set()  # a (dataset, method) that several panels share (the GRPO-DT baseline) is one row
    for _, datasets, methods in plan.panels:
        for dataset in datasets:
            for method in methods:
                if (dataset, method) in shown:
                    continue
                shown.add((dataset, method))
                done = [s for s in cells.get((dataset, method), []) if s["finished"]]
                if any(s["nonfinite"] for s in done):
                    final = best = "non-finite"
                else:
                    final = fmt(*mean_std(s["final"] for s in done))
                    best = fmt(*mean_std(s["best"] for s in done))
                steps = fmt(*mean_std(s["env_steps"] for s in done), digits=0)
                updates = fmt(*mean_std(s["updates"] for s in done), digits=0)
                wall = fmt(*mean_std(s["wall_s"] / 60 if s["wall_s"] is not None else None for s in done), digits=1)
                paper = TABLE1.get(dataset, {}).get(method)
                paper_s = (
                    "-"
                    if paper is None
                    else (f"{paper[0]:.2f}" + (f" ± {paper[1]:.2f}" if paper[1] is not None else ""))
                )
                label = METHODS[method].label or method
                start = fmt(*mean_std(s["start"] for s in done))
                cols = (dataset, label, start, final, best, steps, updates, wall, len(done), paper_s)
                lines.append("| " + " | ".join(str(c) for c in cols) + " |")
    return "\n".join(lines)


def summary_markdown(plan: Plan, cells: dict) -> str:
    """The compact view README shows: one row per method, one column per dataset, "start → final (best)" as means
    over finished seeds, the final's ± std over seeds, and the seed count wherever it is short of the plan's. Where
    the plan's runs log the common protocol (the study), every cell is its score (``common_scores``): README states
    one protocol, and the methods' native evaluations differ in context (GRPO-DT's c_online 1 against the baselines'
    5), so a native summary would rank protocols as much as methods. A run without it is marked "(native)"."""
    datasets = list(dict.fromkeys(d for _, ds, _ in plan.panels for d in ds))
    methods = list(dict.fromkeys(m for _, _, ms in plan.panels for m in ms))
    planned = Counter((r.dataset, r.method) for r in plan.runs)
    common = any(s["finished"] and s["protocol"] for runs in cells.values() for s in runs)
    protocol = ", common protocol" if common else ""
    lines = ["| method | " + " | ".join(f"{d}{protocol}: start → final (best)" for d in datasets) + " |",
             "|---|" + "---|" * len(datasets)]  # fmt: skip
    for method in methods:
        row = []
        for dataset in datasets:
            done = [s for s in cells.get((dataset, method), []) if s["finished"]]
            if not done:
                row.append("-")
                continue
            picked = [common_scores(s) if common else None for s in done]
            native = any(p is None for p in picked) and common
            picked = [p or {"start": s["start"], "final": s["final"], "best": s["best"]} for p, s in zip(picked, done)]
            final = fmt(*mean_std(p["final"] for p in picked))
            start, best = mean_std(p["start"] for p in picked)[0], mean_std(p["best"] for p in picked)[0]
            if any(s["nonfinite"] for s in done):
                cell = "non-finite"
            elif math.isnan(start):  # a pretraining: no iteration 0, its score is the checkpoint's
                cell = f"{final} (pretrained)"
            else:
                cell = f"{start:.2f} → {final} ({best:.2f})" + (" (native)" if native else "")
            if len(done) < planned[(dataset, method)]:
                cell += f", {len(done)} of {planned[(dataset, method)]} seeds"
            row.append(cell)
        lines.append(f"| {METHODS[method].label or method} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def common_scores(s: dict) -> Optional[dict]:
    """A finished run's start / final / best under the common protocol (its eval/protocol_score); a pretraining
    logs none, and its own evaluation is at the protocol's context and target, so its own scores stand in; None for
    a finetuning run that does not log it."""
    if s["protocol"]:
        return s["protocol"]
    if s["curve"]["pretraining"]:
        return {"start": None, "final": s["final"], "best": s["best"]}
    return None


def plan_cells(plan: Plan, cells: dict):
    """(dataset, method, finished finetuning summaries) in the plan's panel order, each pair once."""
    shown = set()
    for _, datasets, methods in plan.panels:
        for dataset in datasets:
            for method in methods:
                done = [s for s in cells.get((dataset, method), []) if s["finished"]]
                if (dataset, method) not in shown and done:
                    shown.add((dataset, method))
                    yield dataset, method, done


def protocol_markdown(plan: Plan, cells: dict) -> str:
    """The common protocol's table: every method's start, final and best under one context and target return (its
    eval/protocol_score), the sampled policy's final score, and the method's native start -> final beside them."""
    lines = [
        f"| dataset | method | start (common) | final (common, mean of last {FINAL_EVALS}) | best (common) | "
        "final, sampled policy | native: start → final | seeds |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for dataset, method, done in plan_cells(plan, cells):
        common = [c for c in map(common_scores, done) if c]
        sampled = [s["stochastic"]["final"] for s in done if s["stochastic"]]
        native_start = mean_std(s["start"] for s in done)[0]
        native = fmt(*mean_std(s["final"] for s in done))
        cols = (dataset, METHODS[method].label or method, fmt(*mean_std(c["start"] for c in common)),
                fmt(*mean_std(c["final"] for c in common)), fmt(*mean_std(c["best"] for c in common)),
                fmt(*mean_std(sampled)), native if math.isnan(native_start) else f"{native_start:.2f} → {native}",
                len(done))  # fmt: skip
        lines.append("| " + " | ".join(str(c) for c in cols) + " |")
    return "\n".join(lines)


def shared_dt_markdown(plan: Plan, cells: dict) -> Optional[str]:
    """Per dataset with a finished shared DT ("dt") and GRPO-DT runs from it: the DT's updates, its entropy on the
    data at the end of pretraining (train/entropy), its mean-action score under its own evaluation, and at GRPO-DT's
    acting context and target (iteration 0 of GRPO-DT's runs, finished or not: the same weights) the mean action's
    score, the sampled policy's, the gap between them and the entropy along the sampled rollouts. None when no
    dataset has both."""
    lines = ["| dataset | DT updates | entropy on the data (nats) | mean action, DT's evaluation | at GRPO-DT's acting "
             "context: mean action | sampled | gap | entropy along the sampled rollouts | seeds |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for dataset in dict.fromkeys(d for _, datasets, _ in plan.panels for d in datasets):
        dt = [s for s in cells.get((dataset, "dt"), []) if s["finished"]]
        starts = [read_rows(s["run_dir"])[0] for s in cells.get((dataset, "grpo_dt"), [])]
        starts = [r for r in starts if r.get("iteration") == 0 and STOCHASTIC_METRIC in r]
        if not dt or not starts:
            continue
        entropy = [r["train/entropy"] for r in read_rows(dt[0]["run_dir"]) if "train/entropy" in r]
        mean_action = mean_std(r[METRIC] for r in starts)
        sampled = mean_std(r[STOCHASTIC_METRIC] for r in starts)
        cols = (dataset, dt[0]["updates"], f"{entropy[-1]:.2f}" if entropy else "-", f"{dt[0]['final']:.2f}",
                fmt(*mean_action), fmt(*sampled), f"{mean_action[0] - sampled[0]:.2f}",
                fmt(*mean_std(r["eval/stochastic_entropy"] for r in starts)), len(starts))  # fmt: skip
        lines.append("| " + " | ".join(str(c) for c in cols) + " |")
    return "\n".join(lines) if len(lines) > 2 else None


def per_seed_markdown(plan: Plan, cells: dict) -> str:
    """One row per finished run: its seed, common-protocol and native start -> final, and its budgets."""
    lines = ["| dataset | method | seed | common: start → final | native: start → final | iterations | env steps | "
             "online minutes |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for dataset, method, done in plan_cells(plan, cells):
        for s in sorted(done, key=lambda r: r["seed"]):
            p = s["protocol"]
            common = "-" if p is None else (f"{p['final']:.2f}" if p["start"] is None else
                                            f"{p['start']:.2f} → {p['final']:.2f}")  # fmt: skip
            native = f"{s['final']:.2f}" if s["start"] is None else f"{s['start']:.2f} → {s['final']:.2f}"
            minutes = s["curve"]["minutes"][-1] if s["curve"]["minutes"] else 0.0
            cols = (dataset, METHODS[method].label or method, s["seed"], common, native, s["iteration"],
                    f"{s['env_steps']:,.0f}", f"{minutes:.1f}")  # fmt: skip
            lines.append("| " + " | ".join(str(c) for c in cols) + " |")
    return "\n".join(lines)


def budget_markdown(plan: Plan, cells: dict) -> str:
    """The methods compared at equal budgets, on the common protocol's score (the native one where a run has none):
    at the env steps and the online minutes that every finetuning run of the dataset reached (the smallest final
    budget among them), and after WALL_BUDGET_MIN minutes ('-' for a run that ended before it)."""
    lines = ["| dataset | method | at equal env steps | at equal online minutes | after "
             f"{WALL_BUDGET_MIN:.0f} min |", "|---|---|---|---|---|"]  # fmt: skip
    rows = [(d, m, [s for s in done if not s["curve"]["pretraining"]]) for d, m, done in plan_cells(plan, cells)]
    rows = [(d, m, done) for d, m, done in rows if done]

    def curve(s):
        return s["protocol_curve"] if s["protocol"] else s["curve"]

    for dataset in dict.fromkeys(d for d, _, _ in rows):
        runs = [s for d, _, done in rows if d == dataset for s in done]
        steps = min(curve(s)["env_steps"][-1] for s in runs)
        minutes = min(curve(s)["minutes"][-1] for s in runs)
        for d, method, done in rows:
            if d != dataset:
                continue
            cols = [fmt(*mean_std(at_budget(curve(s), "env_steps", steps) for s in done)) + f" ({steps:,.0f})",
                    fmt(*mean_std(at_budget(curve(s), "minutes", minutes) for s in done)) + f" ({minutes:.0f} min)",
                    fmt(*mean_std(at_budget(curve(s), "minutes", WALL_BUDGET_MIN) if curve(s)["minutes"][-1]
                                  >= WALL_BUDGET_MIN else None for s in done))]  # fmt: skip
            lines.append(f"| {dataset} | {METHODS[method].label or method} | " + " | ".join(cols) + " |")
    return "\n".join(lines)


# A markdown file (docs/results.md, README.md) carries a generated table between two comments, and `report --embed`
# rewrites what is between them, so the copies there cannot drift from the runs:
#   <!-- repro:study:summary -->
#   ...
#   <!-- /repro -->
BLOCK = re.compile(
    r"(<!-- repro:(?P<artefact>[\w-]+):(?P<block>[\w-]+) -->\n)(?P<body>.*?)(?P<end><!-- /repro -->)", re.S
)


# Every block a report can make; "protocol", "budgets", "seeds", "diagnostics" and "dt" (the shared DT) only once a
# finished run logs what they show, so a study's page can carry them from its start (its runs span sessions)
BLOCKS = ("table", "summary", "protocol", "budgets", "seeds", "diagnostics", "dt")
NOT_YET = "_No finished run logs this yet._"


def embed_blocks(text: str, path: str, artefact: str, blocks: dict[str, str]) -> str:
    """``text`` with every ``artefact`` block replaced by the generated one (a known block the runs cannot fill yet:
    by NOT_YET, never left with older numbers); PlanError when it names a block no report makes, or holds none of
    this artefact's."""
    found = []

    def replace(m: re.Match) -> str:
        if m["artefact"] != artefact:
            return m.group(0)
        if m["block"] not in blocks and m["block"] not in BLOCKS:
            raise PlanError(f"{path}: no block {m['block']!r} in the {artefact} report (it has {', '.join(blocks)})")
        found.append(m["block"])
        return m.group(1) + blocks.get(m["block"], NOT_YET) + "\n" + m["end"]

    new = BLOCK.sub(replace, text)
    if not found:
        raise PlanError(f"{path} has no <!-- repro:{artefact}:<block> --> ... <!-- /repro --> block to fill")
    return new


def diagnostics_markdown(plan: Plan, cells: dict) -> str:
    """Per (dataset, method): each DIAGNOSTICS column's mean over a run's last DIAG_ITERS iterations, then over
    finished seeds; '-' where the script does not log it (pretraining rows are left out)."""
    head = "| dataset | method | " + " | ".join(c for c, _ in DIAGNOSTICS) + " |"
    lines = [head, "|" + "---|" * (len(DIAGNOSTICS) + 2)]
    shown = set()
    for _, datasets, methods in plan.panels:
        for dataset in datasets:
            for method in methods:
                done = [s for s in cells.get((dataset, method), []) if s["finished"] and not s["curve"]["pretraining"]]
                if (dataset, method) in shown or not done:
                    continue
                shown.add((dataset, method))
                row = [fmt(*mean_std(s["diag"].get(c) for s in done), digits=3) for c, _ in DIAGNOSTICS]
                lines.append(f"| {dataset} | {METHODS[method].label or method} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def reference_dt(methods: Sequence[str]) -> str:
    """The pretrained DT a panel's dashed line shows: the panel's own pretrain_dt.py method where it lists one
    (README's DT in the study's readme panel, whose GRPO-DT runs start from it), the shared DT ("dt") otherwise."""
    return next((m for m in methods if METHODS[m].script == "pretrain_dt.py"), "dt")


def reference_name(method: str) -> str:
    label = METHODS[method].label or method
    return label if "pretrained" in label else f"{label} (pretrained)"


def curves_figure(panel_title: str, datasets: list[str], series: list[tuple[str, list[dict]]], out: str,
                  reference: Optional[dict] = None, metric: str = METRIC, curve: str = "curve",
                  reference_label: str = "DT (pretrained)") -> None:  # fmt: skip
    """One row per dataset, score against iterations, env steps and online minutes: mean and a ±std band.

    series: (label, [run summaries, one per seed]) per dataset in ``datasets`` order, as a list of
    dicts {dataset: [...]} flattened by the caller. reference: {dataset: DT score}, a dashed line. ``curve``:
    the summaries' curve to draw ("protocol_curve": the common protocol's score). reference_label: the dashed
    line's name in the legend.
    """
    import matplotlib

    matplotlib.use("Agg")  # files only
    import matplotlib.pyplot as plt

    fig = curves_axes(plt, panel_title, datasets, series, reference, metric, curve, reference_label)
    fig.savefig(out, dpi=110, bbox_inches="tight")  # "tight": the legends stand right of the panels
    plt.close(fig)


def curves_axes(plt, panel_title: str, datasets: list[str], series: list[tuple[str, list[dict]]],
                reference: Optional[dict] = None, metric: str = METRIC, curve: str = "curve",
                reference_label: str = "DT (pretrained)"):  # fmt: skip
    """The figure ``curves_figure`` saves (a test reads its axes)."""
    fig, axes = plt.subplots(len(datasets), 3, figsize=(15, 3.4 * len(datasets)), squeeze=False)
    for row, dataset in enumerate(datasets):
        ax_it, ax_env, ax_min = axes[row]
        env_max = 0.0  # the most env steps a curve of this row reaches
        for k, (label, by_dataset) in enumerate(series):  # one colour per method in every panel
            runs = [s for s in by_dataset.get(dataset, []) if s[curve]["y"]]
            if not runs:
                continue
            x, x_env, x_min, mean, std = seed_band(runs, curve)
            env_max = max(env_max, float(x_env.max()))
            seeds = f"{len(runs)} seed" + ("s" if len(runs) > 1 else "")
            for ax, xs in ((ax_it, x), (ax_env, x_env), (ax_min, x_min)):
                (line,) = ax.plot(xs, mean, label=f"{label} ({seeds})", color=f"C{k % 10}")
                ax.fill_between(xs, mean - std, mean + std, color=line.get_color(), alpha=0.2, linewidth=0)
        if reference and dataset in reference:
            for ax in (ax_it, ax_env, ax_min):
                ax.axhline(reference[dataset], color="grey", linestyle="--", linewidth=1, label=reference_label)
        # The methods' env steps differ by orders of magnitude at equal iterations (the study: GRPO-DT 13.6M in 100
        # iterations, PPO-DT 0.35M, ODT 6k in 20): on a linear axis all but one curve stand on the left edge. Symlog
        # keeps iteration 0 (0 steps) on the axis: linear below 1000 steps, logarithmic above.
        if env_max > 1000:
            ax_env.set_xscale("symlog", linthresh=1000)
            # 0, then the decades from 1000: matplotlib's own ticks put 100 (linear part) on top of 0
            ax_env.set_xticks([0.0] + [10.0**k for k in range(3, int(np.floor(np.log10(env_max))) + 1)])
            ax_env.set_xlim(0, env_max * 1.3)  # the margin would otherwise reach into negative steps
        ax_it.set_xlabel("iteration")
        ax_env.set_xlabel("environment steps (log scale above 1000)")
        ax_min.set_xlabel("online minutes on this machine (mean over seeds)")
        for ax in (ax_it, ax_env, ax_min):
            ax.set_title(dataset, fontsize=9)
            ax.set_ylabel(metric)
            ax.grid(alpha=0.3)
        if ax_it.get_legend_handles_labels()[0]:  # right of the row, clear of the curves
            ax_min.legend(*ax_it.get_legend_handles_labels(), fontsize=7, loc="center left",
                          bbox_to_anchor=(1.02, 0.5))  # fmt: skip
    fig.suptitle(panel_title)
    fig.tight_layout()
    return fig


def seed_band(runs: list[dict], curve: str = "curve"):
    """(iterations, mean env steps, mean online minutes, mean score, std score) over the iterations every seed has
    logged, from each summary's ``curve``."""
    common = set(runs[0][curve]["iteration"])
    for s in runs[1:]:
        common &= set(s[curve]["iteration"])
    x = sorted(common)
    ys, envs, minutes = [], [], []
    for s in runs:
        c = s[curve]
        at = {i: (y, e, m) for i, y, e, m in zip(c["iteration"], c["y"], c["env_steps"], c["minutes"])}
        ys.append([at[i][0] for i in x])
        envs.append([at[i][1] for i in x])
        minutes.append([at[i][2] for i in x])
    ys, envs, minutes = (np.asarray(a, dtype=float) for a in (ys, envs, minutes))
    return np.asarray(x), envs.mean(0), minutes.mean(0), ys.mean(0), ys.std(0)


def dataset_stats_markdown(plan: Plan) -> str:
    """The appendix dataset tables computed from the data: total steps and normalised episode returns."""
    from common.datasets import d4rl_cache_path, generated_path, load_trajectories
    from common.envs import DatasetError, get_spec

    scale = SCALES[plan.scale_name]
    _, datasets, _ = plan.panels[0]
    out = []
    for title, group in (("tab:gymdataset (MuJoCo)", MUJOCO), ("tab:adroitdataset (Adroit)", ADROIT),
                         ("tab:antmazedataset (AntMaze)", ANTMAZE)):  # fmt: skip
        names = [d for d in datasets if d in group]
        if not names:
            continue
        out += [f"### {title}", "", "| dataset | size (ours) | normalized return (ours) | size (paper) | "
                "normalized return (paper) | source |", "|---|---|---|---|---|---|"]  # fmt: skip
        for name in names:
            flags = parse_flags(merge_flags(SCALES[plan.scale_name].flags.get("pretrain_dt.py", ()),
                                            (scale.datasets or {}).get(name, ())))  # fmt: skip
            path = flags.get("--dataset-path", [None])[0]
            steps = int(flags.get("--generated-steps", [GENERATED_STEPS])[0])
            paper = DATASET_STATS.get(name)
            paper_cells = f"{paper[0]:,} | {paper[1]:.2f} ± {paper[2]:.2f}" if paper else "- | -"
            spec = get_spec(name)
            stand_in = generated_path(name, steps, DATA_SEED)
            if ("--generated-steps" not in flags and path is None and not os.path.isfile(d4rl_cache_path(spec))
                    and "-random-" in name and not os.path.isfile(stand_in)):  # fmt: skip
                # a scale that does not ask for stand-ins (paper) reports D4RL's data, never a 1M-step generation
                out.append(f"| {name} | - | - | {paper_cells} | no D4RL file here ({d4rl_cache_path(spec)}) |")
                continue
            try:
                trajectories, source = load_trajectories(name, path, False, steps, seed=DATA_SEED)
            except DatasetError as e:
                out.append(f"| {name} | - | - | {paper_cells} | no data here: {str(e).splitlines()[0]} |")
                continue
            returns = np.array([float(np.sum(t["rewards"])) for t in trajectories])
            score = spec.normalized_score(returns)
            size = sum(len(t["rewards"]) for t in trajectories)
            out.append(f"| {name} | {size:,} | {score.mean():.2f} ± {score.std():.2f} | {paper_cells} | {source} |")
        out.append("")
    return "\n".join(out)


def portable(source: str) -> str:
    """A dataset source as a published page should show it: paths beside the repository as ``../``, the home
    directory as ``~``, so that the page names no machine's layout."""
    beside = os.path.dirname(REPO) + os.sep
    return source.replace(beside, ".." + os.sep).replace(os.path.expanduser("~") + os.sep, "~" + os.sep)


def run_commits(plan: Plan) -> list[tuple[str, int]]:
    """(commit, runs) for the commits the runner recorded in the plan's run directories, most runs first."""
    counts = Counter(c for run in plan.runs for c in (read_marker(run.run_dir) or {}).get("commits", []))
    return sorted(counts.items(), key=lambda item: (-item[1], item[0]))


def write_report(plan: Plan, out_dir: str, embed: Sequence[str] = ()) -> list[str]:
    """Write <out_dir>/<artefact>.md (and the figures' PNGs), and fill this artefact's blocks in each markdown file
    of ``embed`` (see BLOCK); returns the paths written. A missing file or a wrong block raises PlanError before
    anything is written."""
    name, art = plan.name, plan.artefact
    written = []
    blocks: dict[str, str] = {}
    md = [f"# {art.caption} ({art.label}), {plan.scale_name} scale", ""]
    if art.why:
        md += [f"Environments: {art.why}", ""]
    if plan.scale_name != "paper":
        md += ["Not the paper's setting: small model, short runs, and offline stand-in data (sources below), so "
               "the paper's numbers are beside ours for orientation only.", ""]  # fmt: skip
    if art.kind == "datasets":
        blocks["table"] = dataset_stats_markdown(plan)
        md.append(blocks["table"])
    else:
        cells, notes = collect(plan)
        if not any(cells.values()):  # a table of "-" alone would look like a report; nothing is written
            root = os.path.dirname(plan.runs[0].run_dir) if plan.runs else "the runs directory"
            raise PlanError(f"no runs found under {root}: none of the {len(plan.runs)} run directories {name} reads "
                            f"has an evaluation yet (`python -m repro run {name} --scale {plan.scale_name}` makes "
                            "them; --runs-dir says where they are)")  # fmt: skip
        blocks["table"], blocks["summary"] = table_markdown(plan, cells), summary_markdown(plan, cells)
        md += [blocks["table"], ""]
        if art.directions:
            md += ["The paper's direction, for each comparison above:", *[f"- {d}" for d in art.directions], ""]
        if any(s["finished"] and s["protocol"] for runs in cells.values() for s in runs):
            blocks["protocol"] = protocol_markdown(plan, cells)
            blocks["budgets"], blocks["seeds"] = budget_markdown(plan, cells), per_seed_markdown(plan, cells)
            md += ["One protocol for every score (each method's own evaluation in the native column):", "",
                   blocks["protocol"], "", "At equal budgets (in brackets: the budget, the least every run reached; "
                   "the online phase only, the protocol's evaluations left out of the minutes):", "",
                   blocks["budgets"], "", "Per seed:", "", blocks["seeds"], ""]  # fmt: skip
        if (shared := shared_dt_markdown(plan, cells)) is not None:
            blocks["dt"] = shared
            md += ["The shared DT: its entropy, and its sampled policy against its mean action (GRPO-DT's rollouts "
                   "sample it; every score above is the mean action's):", "", shared, ""]  # fmt: skip
        if any(s["finished"] and s["diag"] for runs in cells.values() for s in runs):
            blocks["diagnostics"] = diagnostics_markdown(plan, cells)
            md += [f"Diagnostics (mean over each run's last {DIAG_ITERS} iterations, then mean ± std over seeds):", "",
                   blocks["diagnostics"], ""]  # fmt: skip
    embedded = {}  # every embed is checked before the first file is written: a mistake leaves the disk as it was
    for path in embed:
        if not os.path.isfile(path):
            raise PlanError(f"--embed {path}: no such file")
        with open(path) as f:
            embedded[path] = embed_blocks(f.read(), path, name, blocks)
    os.makedirs(out_dir, exist_ok=True)
    if art.kind != "datasets":
        if art.kind == "curves":
            for panel, datasets, methods in plan.panels:
                if not datasets or not methods:
                    continue
                # finished finetuning runs only, as in the table: an unfinished seed would cut the band short, and a
                # pretraining's curve (per update) is the dashed DT line, not a curve over iterations
                series = [(METHODS[m].label or m, {d: [r for r in cells.get((d, m), []) if r["finished"]
                                                       and not r["curve"]["pretraining"]] for d in datasets})
                          for m in methods]  # fmt: skip
                ref_dt = reference_dt(methods)
                reference = {d: mean_std(s["final"] for s in cells.get((d, ref_dt), []) if s["finished"])[0]
                             for d in datasets if cells.get((d, ref_dt))}  # fmt: skip
                png = os.path.join(out_dir, f"{name}_{panel.name}.png")
                # the common protocol's score where the runs log it (the study), every run's own otherwise
                protocol = any(r["protocol"] for _, by in series for runs in by.values() for r in runs)
                curves_figure(
                    f"{art.label}, panel {panel.name}: {panel.title}",
                    datasets,
                    series,
                    png,
                    reference,
                    PROTOCOL_METRIC if protocol else METRIC,
                    "protocol_curve" if protocol else "curve",
                    reference_name(ref_dt),
                )
                written.append(png)
                md += [f"![{panel.title}]({os.path.basename(png)})", ""]
        sources = sorted(
            {(d, portable(s["dataset_source"])) for (d, _), runs in cells.items() for s in runs if s["dataset_source"]}
        )
        if sources:
            md += ["Data:", *[f"- {d}: {src}" for d, src in sources], ""]
        if notes:
            md += ["Notes:", *[f"- {n}" for n in notes], ""]
            for n in notes:
                if n.startswith("NON-FINITE"):
                    print(f"warning: {n}", file=sys.stderr)
    commits = run_commits(plan)
    if commits:
        md += ["Code: the runs ran from " + ", ".join(f"commit {c} ({n} run{'s' * (n > 1)})" for c, n in commits)
               + " (repro.json's `commits`; a run resumed at another commit counts under each).", ""]  # fmt: skip
    if plan.left_out:
        md += ["What this scale and tree leave out or substitute:", *[f"- {n}" for n in plan.left_out], ""]
    path = os.path.join(out_dir, f"{name}.md")
    with open(path, "w") as f:
        f.write("\n".join(md))
    for doc, text in embedded.items():
        with open(doc + ".tmp", "w") as f:
            f.write(text)
        os.replace(doc + ".tmp", doc)  # a crash mid-write leaves the old file, not half of a new one
    return [path, *written, *embedded]


def plot_run_dirs(run_dirs, out: str, metric: str = METRIC, title: str = "") -> None:
    """plot_curves.py: runs whose names differ only in their seed (``..__1``, ``..__2``) become one mean band."""
    groups: dict[str, list[dict]] = {}
    for run_dir in run_dirs:
        base = os.path.basename(os.path.normpath(run_dir))
        head, sep, seed = base.rpartition("__")
        label = head if sep and seed.isdigit() else base
        groups.setdefault(label, []).append({"curve": read_curve(run_dir, metric)})
    datasets = sorted({label.split("__")[0] for label in groups})
    series = [(label, {label.split("__")[0]: runs}) for label, runs in groups.items()]
    curves_figure(title or ", ".join(datasets), datasets, series, out, metric=metric)


# a run's logs: what the report reads of a finished run (its checkpoint's counters are in repro.json)
RUN_LOGS = ("metrics.jsonl", "config.json", "repro.json")
CHECKPOINT = "checkpoint.pt"


def carried_checkpoints(plan: Plan) -> set[str]:
    """Keys of the plan's runs whose checkpoint the study needs to go on: each unfinished run's (it resumes from
    it) and each pretraining's, i.e. each run that another run of the plan starts from (the shared DTs, ODT+TD3's
    pretraining, README's DT), kept even once all the plan's runs from it have finished: another artefact's runs at
    the same scale may start from it too (the ablations from the shared DT), and it is the study's starting point
    for anyone who reruns a finetuning run."""
    finished = {run.key: bool((read_marker(run.run_dir) or {}).get("finished")) for run in plan.runs}
    needed = {run.key for run in plan.runs if not finished[run.key]} | {run.after for run in plan.runs if run.after}
    return {run.key for run in plan.runs if run.key in needed and os.path.exists(os.path.join(run.run_dir, CHECKPOINT))}


def _copy_whole_lines(src: str, dest: str) -> None:
    """Copy a jsonl file up to its last newline: a run appending a row while it is copied leaves no half row."""
    with open(src, "rb") as f:
        data = f.read()
    with open(dest + ".tmp", "wb") as f:
        f.write(data[: data.rfind(b"\n") + 1])
    os.replace(dest + ".tmp", dest)


def copy_run_logs(plan: Plan, dest: str, checkpoints: bool = False) -> list[str]:
    """Copy the logs (RUN_LOGS) of each of the plan's runs that has any to <dest>/<scale>/<run>/; returns the
    paths written. `report --runs-dir <dest>` then makes the same tables from them alone: the study's logs fit in
    git (kilobytes a run). An unfinished run's copy without a checkpoint has nothing to say how far it got: the
    report counts its logged iterations instead.

    With ``checkpoints``, <dest> also holds the checkpoints the study needs to go on (``carried_checkpoints``; at
    the cpu-paper scale 7 MB a DT's, 12-43 MB a run's that holds a replay), and a finetuning run's is removed from
    <dest> once the run has finished, so that copying <dest>/<scale> back into an empty runs folder resumes the
    study where it was. That is how a study spans sessions on machines that keep only what git holds
    (docs/results.md, after the study's commands)."""
    pairs = [(run, os.path.join(dest, plan.scale_name, run.key)) for run in plan.runs
             if os.path.exists(os.path.join(run.run_dir, "metrics.jsonl"))]  # fmt: skip
    if any(os.path.abspath(run.run_dir) == os.path.abspath(to) for run, to in pairs):
        raise PlanError(f"--copy-logs {dest} is where the runs are (--runs-dir): nothing to copy")
    carried = carried_checkpoints(plan) if checkpoints else set()
    written = []
    for run, to in pairs:
        os.makedirs(to, exist_ok=True)
        names = [*RUN_LOGS, CHECKPOINT] if run.key in carried else RUN_LOGS
        for name in names:
            src = os.path.join(run.run_dir, name)
            if not os.path.exists(src):
                continue
            if name == "metrics.jsonl":
                _copy_whole_lines(src, os.path.join(to, name))
            else:  # a checkpoint is written atomically (save_checkpoint): the copy is one whole file
                shutil.copyfile(src, os.path.join(to, name) + ".tmp")
                os.replace(os.path.join(to, name) + ".tmp", os.path.join(to, name))
            written.append(os.path.join(to, name))
        if checkpoints and run.key not in carried and os.path.exists(os.path.join(to, CHECKPOINT)):
            os.remove(os.path.join(to, CHECKPOINT))  # carried before, not needed now: out of the tree
    return written
