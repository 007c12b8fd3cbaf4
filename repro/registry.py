"""Every table and figure of the paper as data: which runs each needs and how its result is read.

Read top to bottom: the 17 datasets, the methods (a script and its flags), the artefacts (named as
the paper's LaTeX labels them, each a list of panels: datasets x methods), and the two scales
(``paper`` and ``cpu``: named sets of flag overrides, not copies of the grid).

A method whose ``pretrained`` names another method starts from that method's checkpoint
(``--pretrained-path``): the DT is pretrained once per (dataset, seed) by ``pretrain_dt.py`` and
every finetuning method of that (dataset, seed) reuses it. So the table's DT column is the score of
the very checkpoint the other columns start from, and no two runs pretrain into the same cache
folder at once (the scripts' own pretraining cache is keyed by flags, not locked).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Optional

# ---------------------------------------------------------------------------------------------
# Datasets, in the order of the paper's Table 1 (tab:results)
MUJOCO = [f"{env}-{q}-v2" for q in ("random", "medium", "medium-replay") for env in ("hopper", "walker2d", "ant")]
ADROIT = ["door-cloned-v1", "door-human-v1", "pen-cloned-v1", "pen-human-v1", "hammer-cloned-v1", "hammer-human-v1"]
ANTMAZE = ["antmaze-umaze-v2", "antmaze-umaze-diverse-v2"]
ALL_DATASETS = [
    "hopper-random-v2", "walker2d-random-v2", "ant-random-v2",
    "hopper-medium-v2", "hopper-medium-replay-v2", "walker2d-medium-v2", "walker2d-medium-replay-v2",
    "ant-medium-v2", "ant-medium-replay-v2",
    *ADROIT, *ANTMAZE,
]  # fmt: skip

# Scripts that load the offline data themselves (the data flags of a scale go to these only; the
# finetuning scripts read everything they need from the pretrained checkpoint).
DATA_SCRIPTS = ("pretrain_dt.py", "odt_td3.py", "iql.py")


@dataclass(frozen=True)
class Method:
    script: str
    """the script, relative to the repository root"""
    flags: tuple[str, ...] = ()
    """flags that make this method (after the scale's, so they win over them)"""
    label: str = ""
    """name in tables and legends (the paper's)"""
    pretrained: Optional[str] = None
    """the method whose checkpoint this one finetunes (given with start_flag), run first"""
    start_flag: str = "--pretrained-path"
    """the flag that gives this method its ``pretrained`` run's checkpoint"""
    shared: bool = False
    """a pretraining that finetuning runs start from: at a scale with a pretraining seed it runs once, at that seed
    (pretrain_dt.py's runs always are)"""


# Sweeps of Fig. additional (c), (d) on hopper-medium-v2, whose preset is L_traj 15, L_eval 400
# (paper Table domain-specific). The paper does not list the values it swept; these bracket the
# preset on both sides, and L_eval spans the paper's stated range "from 30 to 400".
L_TRAJ_SWEEP = (5, 15, 30, 60)
L_EVAL_SWEEP = (30, 100, 200, 400)

METHODS: dict[str, Method] = {
    # The pretrained DT: its score is Table 1's DT column (paper section 4.1: "the offline pretrained DT").
    "dt": Method("pretrain_dt.py", label="DT"),
    "dt_reinformer": Method("pretrain_dt.py", ("--backbone", "reinformer"), label="Reinformer (pretrained)"),
    # Baselines. ODT and ODT+TD3 run as in Yan et al.'s code, pretraining included (paper appendix
    # "Hyperparameters": their codebase and defaults); IQL's pretraining length matches the others',
    # so it starts from the same DT checkpoint.
    "iql": Method("iql.py", label="IQL", pretrained="dt"),
    "odt": Method("odt_td3.py", ("--mode", "odt"), label="ODT"),
    "odt_td3": Method("odt_td3.py", ("--mode", "odt_td3"), label="ODT+TD3"),
    # The paper's methods
    "ppo_dt": Method("ppo_dt.py", label="PPO-DT", pretrained="dt"),
    "grpo_dt": Method("grpo_dt.py", label="GRPO-DT", pretrained="dt"),
    "q_grpo_dt": Method("q_grpo_dt.py", label="Q-guided GRPO-DT", pretrained="dt"),
    "grpo_dt_reinformer": Method("grpo_dt.py", ("--backbone", "reinformer"), "GRPO-DT (Reinformer)", "dt_reinformer"),
    # Ablations of GRPO-DT, one flag each (grpo_dt.py's "Ablations" arguments)
    "grpo_dt_relabel": Method("grpo_dt.py", ("--hindsight-relabel",), "GRPO-DT + hindsight relabeling", "dt"),
    "grpo_dt_full": Method("grpo_dt.py", ("--full-trajectory",), "full trajectory", "dt"),
    "grpo_dt_inconsistent": Method("grpo_dt.py", ("--inconsistent-states",), "inconsistent states", "dt"),
    "grpo_dt_token": Method("grpo_dt.py", ("--ratio", "token"), "token-level ratio", "dt"),
    "grpo_dt_uniform": Method("grpo_dt.py", ("--reset-sampling", "uniform"), "random reset points", "dt"),
    "grpo_dt_gm": Method("grpo_dt.py", ("--ratio", "geometric"), "with geometric mean", "dt"),
    **{f"grpo_dt_ltraj{v}": Method("grpo_dt.py", ("--l-traj", str(v)), f"L_traj = {v}", "dt") for v in L_TRAJ_SWEEP},
    **{f"grpo_dt_leval{v}": Method("grpo_dt.py", ("--l-eval", str(v)), f"L_eval = {v}", "dt") for v in L_EVAL_SWEEP},
    # The CPU study's sweeps (docs/results.md): L_traj in {3, 15, 50} and L_eval in {10, 100, 400}; the middle
    # values are the cpu scale's GRPO-DT run itself (preset L_traj 15, --l-eval 100), so only the ends are new
    **{f"grpo_dt_ltraj{v}": Method("grpo_dt.py", ("--l-traj", str(v)), f"L_traj = {v}", "dt") for v in (3, 50)},
    "grpo_dt_leval10": Method("grpo_dt.py", ("--l-eval", "10"), "L_eval = 10", "dt"),
}

# Flags a registered command needs that its script does not have yet, as {(script, flag): what it is}: such a run
# waits, listed by the dry run and not started, until the flag is in the tree. Empty now: every flag exists.
PENDING: dict[tuple[str, str], str] = {}


# ---------------------------------------------------------------------------------------------
# Artefacts
@dataclass(frozen=True)
class Panel:
    name: str
    """file-name part of the panel (a, b, ...)"""
    title: str
    """the paper's sub-caption"""
    datasets: tuple[str, ...]
    methods: tuple[str, ...]
    """keys of METHODS, drawn in this order"""


@dataclass(frozen=True)
class Artefact:
    label: str
    """the paper's LaTeX label"""
    kind: str
    """table (markdown of final scores), curves (PNG learning curves) or datasets (statistics of the data)"""
    caption: str
    panels: tuple[Panel, ...] = field(default_factory=tuple)
    why: str = ""
    """where the paper does not name the environments: what we chose, and why"""
    seeds: Optional[int] = None
    """seeds 1..seeds for this artefact (default: the scale's); --seeds still wins"""
    directions: tuple[str, ...] = ()
    """the paper's claims this artefact checks (who wins, which ablation hurts), printed under its table"""


TABLE1_METHODS = ("dt", "iql", "odt", "odt_td3", "ppo_dt", "grpo_dt")
ABLATION_DATASETS = ("hopper-medium-v2", "walker2d-medium-v2")
SWEEP_DATASET = ("hopper-medium-v2",)

ARTEFACTS: dict[str, Artefact] = {
    "results": Artefact(
        "tab:results",
        "table",
        "Average normalized final return of each method (Table 1)",
        (Panel("main", "Table 1", tuple(ALL_DATASETS), TABLE1_METHODS),),
    ),
    "exp_main": Artefact(
        "fig:exp_main",
        "curves",
        "Performance comparison across different RL environments (learning curves)",
        (Panel("main", "all methods", tuple(ALL_DATASETS), TABLE1_METHODS[1:]),),
        why="The paper's figure shows Table 1's runs over iterations; the same runs, so no extra compute.",
    ),
    "hindsight-relabel": Artefact(
        "fig:hindsightrelabel",
        "curves",
        "GRPO-DT with and without hindsight return relabeling",
        (
            Panel(
                "main",
                "with vs without hindsight relabeling",
                ("hopper-medium-v2", "door-human-v1"),
                ("grpo_dt", "grpo_dt_relabel"),
            ),
        ),
        why="Section 3.1 names MuJoCo Hopper and Adroit Door but not the datasets; medium and human are the "
        "datasets both methods of the figure have presets and published scores for.",
    ),
    "ablation": Artefact(
        "fig:ablation",
        "curves",
        "Ablation studies of GRPO-DT's design choices",
        (
            Panel("a", "Sub-trajectory vs full trajectory", ABLATION_DATASETS, ("grpo_dt", "grpo_dt_full")),
            Panel("b", "Consistent vs inconsistent states", ABLATION_DATASETS, ("grpo_dt", "grpo_dt_inconsistent")),
            Panel("c", "Sequence vs token", SWEEP_DATASET, ("grpo_dt", "grpo_dt_token")),
            Panel("d", "Active vs random", SWEEP_DATASET, ("grpo_dt", "grpo_dt_uniform")),
            Panel("e", "Removing geometric mean in sequence-level ratio", ABLATION_DATASETS, ("grpo_dt", "grpo_dt_gm")),
        ),
        why="The paper shows two environments in (a), (b), (e) and one in (c), (d) without naming them: "
        "Hopper and Walker2d medium, the cheapest reset-based environments with D4RL scores on both.",
    ),
    "additional": Artefact(
        "fig:ablation_relabeling",
        "curves",
        "Additional analyses and ablations (Fig. additional)",
        (
            Panel("a", "GRPO on Reinformer", SWEEP_DATASET, ("grpo_dt", "grpo_dt_reinformer")),
            Panel("b", "Q-guided GRPO-DT", SWEEP_DATASET, ("grpo_dt", "q_grpo_dt")),
            Panel("c", "Ablation on L_traj", SWEEP_DATASET, tuple(f"grpo_dt_ltraj{v}" for v in L_TRAJ_SWEEP)),
            Panel("d", "Ablation on L_eval", SWEEP_DATASET, tuple(f"grpo_dt_leval{v}" for v in L_EVAL_SWEEP)),
        ),
        why="One environment per panel in the paper, unnamed: hopper-medium-v2, whose preset (L_traj 15, "
        "L_eval 400) the sweeps bracket.",
    ),
    "datasets": Artefact(
        "tab:gymdataset, tab:adroitdataset, tab:antmazedataset",
        "datasets",
        "Dataset size (total steps) and normalized return statistics, computed from the data",
        (Panel("main", "MuJoCo, Adroit, AntMaze", tuple(MUJOCO + ADROIT + ANTMAZE), ()),),
    ),
}


# The CPU-scale study (docs/results.md): the paper's comparisons on the two Hopper datasets that exist offline,
# the generated random stand-in and the SAC-collected data as hopper-medium (scale "cpu" maps them).
STUDY_DATASETS = ("hopper-random-v2", "hopper-medium-v2")
SAC = ("hopper-medium-v2",)  # the SAC data stands in for hopper-medium at the cpu scale
STUDY_METHODS = ("dt", "iql", "odt", "odt_td3", "ppo_dt", "grpo_dt", "q_grpo_dt")
ARTEFACTS["study"] = Artefact(
    "Table 1 and Fig. exp_main at CPU scale",
    "curves",
    "Every method on the offline Hopper datasets (CPU scale)",
    (Panel("main", "all methods", STUDY_DATASETS, STUDY_METHODS),),
    why="The two Hopper datasets the machine has offline: generated hopper-random and the SAC data (hopper-medium).",
    seeds=3,
    directions=(
        "hopper-random (Table 1): PPO-DT 106.97 > GRPO-DT 99.20 > ODT+TD3 83.32 > IQL 41.02 > ODT 30.43 > DT 2.13",
        "hopper-medium (Table 1): GRPO-DT 108.81 > PPO-DT 105.65 > ODT+TD3 101.47 > ODT 98.02 > IQL 74.19 > DT 46.46",
        'Q-guided GRPO-DT (Fig. additional (b)): close to reset-based GRPO-DT ("maintains strong performance")',
    ),
)
ARTEFACTS["study-ablation"] = Artefact(
    "Figs. hindsightrelabel, ablation and additional (c), (d) at CPU scale",
    "curves",
    "GRPO-DT's design choices on the SAC Hopper data (CPU scale)",
    (
        Panel("relabel", "with vs without hindsight relabeling", SAC, ("grpo_dt", "grpo_dt_relabel")),
        Panel("full", "sub-trajectory vs full trajectory", SAC, ("grpo_dt", "grpo_dt_full")),
        Panel("states", "consistent vs inconsistent states", SAC, ("grpo_dt", "grpo_dt_inconsistent")),
        Panel("ratio", "sequence vs token vs geometric mean", SAC, ("grpo_dt", "grpo_dt_token", "grpo_dt_gm")),
        Panel("reset", "active vs uniform reset points", SAC, ("grpo_dt", "grpo_dt_uniform")),
        Panel("ltraj", "L_traj in {3, 15, 50}", SAC, ("grpo_dt_ltraj3", "grpo_dt", "grpo_dt_ltraj50")),
        Panel("leval", "L_eval in {10, 100, 400}", SAC, ("grpo_dt_leval10", "grpo_dt", "grpo_dt_leval400")),
    ),  # fmt: skip
    why="The SAC-collected Hopper data (hopper-medium at the cpu scale); GRPO-DT is L_traj 15, L_eval 100 there.",
    seeds=2,
    directions=(
        "hindsight relabeling hurts (Fig. hindsightrelabel: unstable, lower)",
        "full trajectories hurt (Fig. ablation (a): slower, lower)",
        "inconsistent states hurt (Fig. ablation (b): less stable)",
        "token-level ratio hurts (Fig. ablation (c)); the geometric mean hurts (Fig. ablation (e))",
        "uniform reset points learn slower than active ones (Fig. ablation (d))",
        "L_traj: both 3 and 50 worse than the middle (Fig. additional (c))",
        "L_eval: 10 unstable or collapses, larger is better (Fig. additional (d))",
    ),
)


# ---------------------------------------------------------------------------------------------
# Scales: named sets of flag overrides applied to every run of an artefact
@dataclass(frozen=True)
class Scale:
    description: str
    seeds: int
    """how many finetuning seeds (from first_seed) unless --seeds says otherwise"""
    flags: dict = field(default_factory=dict)
    """script -> flags added to each of its runs; method -> flags added to that method's runs after its script's
    (a method's own flags win over both)"""
    datasets: Optional[dict] = None
    """the datasets this scale can run -> flags that point the data scripts at their data (None: all)"""
    substitutes: dict = field(default_factory=dict)
    """a dataset this scale cannot run -> the one it runs instead"""
    first_seed: int = 1
    """finetuning seeds are first_seed .. first_seed + seeds - 1 (a new study's seeds need not repeat an old one's)"""
    pretrain_seed: Optional[int] = None
    """the seed of the one pretraining (pretrain_dt.py) per dataset that every run of the scale starts from;
    None: each finetuning seed starts from the pretraining of its own seed"""


# The project's shared data folder (next to the checkout; PUREDT_SHARED_DATA moves it), relative paths
# being read from the repository root, where every run starts.
SHARED_DATA = os.environ.get("PUREDT_SHARED_DATA", os.path.join("..", "shared", "data"))
SHARED_HOPPER = os.path.join(SHARED_DATA, "hopper_sac_low-v5.hdf5")  # SAC-low Hopper data, D4RL layout (its README)
CPU_DT = ("--hidden-size", "128", "--n-layer", "3", "--n-head", "1", "--batch-size", "64")
CPU_GRPO = ("--iterations", "40", "--n-traj-sample", "4", "--n-reset-points", "2", "--group-size", "8",
            "--l-eval", "100", "--n-batch", "64", "--sub-buffer-size", "256", "--no-cuda")  # fmt: skip
CPU_DATA = ("--generated-steps", "20000")

SCALES: dict[str, Scale] = {
    # The paper's settings: every script's defaults are the paper's (presets from its appendix tables);
    # needs D4RL's files in ~/.d4rl/datasets (or Minari's) and a GPU to finish in reasonable time.
    "paper": Scale("the paper's settings (D4RL data, a GPU per run)", seeds=3),
    # Minutes per run on 2 CPU cores: the small DT and short runs of the scripts' docs, on the data
    # that exists offline (generated random stand-ins, the shared Hopper SAC data as hopper-medium).
    "cpu": Scale(
        "small model, short runs, offline data (2 CPU cores)",
        seeds=2,
        flags={
            # README's CPU pretraining: LAMB lr 1e-3 with a 10% warmup (docs/pretrain_dt.md, detail 6)
            "pretrain_dt.py": (
                *CPU_DT,
                "--num-updates",
                "300",
                "--learning-rate",
                "1e-3",
                "--warmup-steps",
                "30",
                "--no-cuda",
            ),  # fmt: skip
            "grpo_dt.py": CPU_GRPO,
            "q_grpo_dt.py": (
                "--iterations",
                "40",
                "--critic-steps",
                "100",
                "--critic-pretrain-steps",
                "1000",
                "--n-batch",
                "64",
                "--no-cuda",
            ),  # fmt: skip
            "ppo_dt.py": ("--iterations", "40", "--n-batch", "64", "--no-cuda"),
            "odt_td3.py": (
                *CPU_DT,
                "--iterations",
                "40",
                "--pretrain-updates",
                "300",
                "--warmup-steps",
                "30",
                # the cpu pretraining's lr (pretrain_dt.py above), so ODT's own 300-update pretraining matches
                # the DT the other methods start from; their code has one optimiser, so it stays 1e-3 online
                "--learning-rate",
                "1e-3",
                "--actor-steps",
                "30",
                "--no-cuda",
            ),  # fmt: skip
            "iql.py": (
                "--iterations",
                "40",
                "--critic-pretrain-steps",
                "300",
                "--updates-per-iter",
                "30",
                "--batch-size",
                "64",
                "--no-cuda",
            ),  # fmt: skip
        },
        datasets={
            "hopper-random-v2": CPU_DATA,
            "walker2d-random-v2": CPU_DATA,
            "ant-random-v2": CPU_DATA,
            "hopper-medium-v2": ("--dataset-path", SHARED_HOPPER),
        },
        substitutes={"walker2d-medium-v2": "walker2d-random-v2", "door-human-v1": "hopper-random-v2"},
    ),
}

# README's main job (`python -m repro main-job`; `--dry-run` prints it): grpo_dt.py on this dataset with the cpu
# scale's GRPO-DT flags, pretraining its DT on demand (--pretrain-flags) with the cpu scale's pretraining and data
# flags. Built from the scale, so the job, the cpu study and the docs cannot drift apart; without --no-cuda, so that
# it uses a GPU where there is one.
MAIN_JOB_DATASET = "hopper-random-v2"


# ---------------------------------------------------------------------------------------------
# The study at the paper's per-iteration configuration (scale "cpu-paper"). The first CPU study (scale "cpu")
# ran GRPO-DT far below the paper's configuration (64 sub-trajectories per iteration instead of 512, L_eval 100
# instead of 400, 40 iterations) from a DT pretrained for 300 updates and scored each method at its own context,
# so its ranking measured the scale and the protocol, not the methods. This scale fixes, before any of its runs:
# one converged pretrained DT per dataset, every method at its published per-iteration configuration, one
# evaluation protocol for every method, seeds that no earlier run used. A decision changed after seeing its
# results is a new scale, not an edit of this one.
#
# Pretraining (docs/pretrain_dt.md, "Pretraining curve"): the small model (width 128, 3 layers, 1 head; the
# paper's 512 x 4 makes 0.1 updates/s on this CPU), batch 64, LAMB lr 1e-3 with a warmup fixed at 500 updates
# (10% of ODT's 5000 hopper updates), for PAPER_PRETRAIN_UPDATES updates: read off the curve measured by
# benchmarks/pretrain_curve.py, whose checkpoint at k updates is bitwise this pretraining at k updates.
# Settled on the SAC data's curve (seed 100, docs/pretrain_dt.md "Pretraining curve"): best mean-action score over
# contexts 1/5/20 and targets 1800/3600/7200 18.5 at 1000 updates, 37.1 at 2000, 31.4 at 3000, 30.6 at 4000, 30.8 at
# 5000, where the curve's rule stopped it (no context's best rose by more than 2 points over 3 checkpoints); at 5000
# the DT (29.4-30.8 at every context) is above MLP behaviour cloning at equal updates (25.0 at batch 64, 15.7 at
# 256; BC's own scores range 15-57 between checkpoints). 5000 is also ODT's hopper length.
PAPER_PRETRAIN_UPDATES = "5000"
PAPER_PRETRAIN_SEED = 100
PAPER_SEEDS = (101, 102, 103)  # the finetuning seeds; the cpu study used 1-3, its probes 11 (none here)
# The common evaluation protocol (every method, every iteration, beside its native score): mean action, the
# scripts' evaluation seeds (finetuning seed + 10000: the same episodes for every method of a seed), context
# PROTOCOL_CONTEXT and target return PROTOCOL_RTG (raw reward units), chosen from the pretraining curve: context 5
# and target 3600 are ODT's, ODT+TD3's and IQL's own evaluation (Yan et al.'s --eval_context_length 5 and
# --eval_rtg 3600), so their native and common scores coincide; on the converged DT's curve (5000 updates) every
# context and target scores within 1.5 points of each other (context 5, target 3600: 29.6), so this choice costs
# the DT nothing. Its sampled policy scores 21.3-26.5 there (entropy on the data -1.00 for 3 action dims).
PROTOCOL_CONTEXT = "5"
PROTOCOL_RTG = "3600"
# Every method logs the common protocol (--protocol-context, --protocol-rtg) and the sampled policy's score
# (--eval-stochastic) beside its native evaluation; common/evaluation.py's protocol_evaluations.
PROTOCOL = ("--protocol-context", PROTOCOL_CONTEXT, "--protocol-rtg", PROTOCOL_RTG, "--eval-stochastic")
SMALL_MODEL = ("--hidden-size", "128", "--n-layer", "3", "--n-head", "1")
# Where a published per-iteration setting costs too much on 2 CPU cores, the budget is cut in iterations (never
# in per-iteration work) and the cost measured is stated here. Measured on an idle machine after the speed work
# (docs/grpo_dt.md "Speed", benchmarks/bench_iteration.py, commit e4b851d): one GRPO-DT iteration at the hopper
# preset with a policy whose episodes last 722 steps 19.7 s (two runs at once: 26.4 s each), about 35 min per 100
# iterations; one PPO-DT iteration 8.8 s; one ODT+TD3 iteration (300 actor updates of batch 256 at context 20, with
# their critic updates, Yan et al.'s) 6.2-6.4 min, almost all updates. 100 ODT+TD3 iterations would be 10.5 h per run
# and the 24 ODT / ODT+TD3 / control / IQL runs about 250 h, so the baselines run BASELINE_ITERATIONS = 20 of their
# published iterations (about 2.1 h per ODT+TD3 run, 6000 actor updates): 4x the wall time of GRPO-DT's 100, so the
# equal-wall-time comparison lies inside every baseline's curve, and the equal-iteration one is read at 20. The
# whole study: GRPO-DT 15 runs ~9 h, PPO-DT 6 ~1.5 h, Q-guided 6 (not measured; ~GRPO-DT's), the 2 shared DTs
# and README's ~2.5 h, the 24 baseline runs ~50 h (ODT and IQL assumed as costly as ODT+TD3): ~70 core-hours,
# about 35-40 h on 2 cores running two at a time; study-paper-ablation 8 more GRPO-DT runs ~5 h.
PAPER_ITERATIONS = "100"  # GRPO-DT, PPO-DT, Q-guided GRPO-DT (the study needs >= 100 or a flat curve)
BASELINE_ITERATIONS = "20"  # ODT, ODT+TD3, IQL: 300 updates of 256 at context 20 per iteration (published)

METHODS.update(
    {
        # ODT+TD3's own pretraining (its DT is deterministic and its critic trains in it), run once per dataset at
        # the pretraining seed; ODT+TD3 and its control start from its checkpoint (--pretraining-from), which is
        # bitwise the run that pretrains itself with the same --pretrain-seed (tests/test_odt_td3.py), so the 6 runs
        # of a dataset pretrain once instead of 6 times (about 1.5 h each here)
        "odt_td3_pretraining": Method(
            "odt_td3.py", ("--mode", "odt_td3", "--iterations", "0"), "ODT+TD3 (pretrained)", shared=True
        ),  # fmt: skip
        "odt_td3_shared": Method(
            "odt_td3.py", ("--mode", "odt_td3"), "ODT+TD3", "odt_td3_pretraining", "--pretraining-from"
        ),  # fmt: skip
        # ODT from the shared DT (ODT's own pretraining is this DT's objective): odt_td3.py's odt mode finetunes a
        # pretrain_dt.py checkpoint; that DT uses SiLU, ODT's GPT-2 ReLU, so the activation follows the checkpoint
        "odt_shared": Method("odt_td3.py", ("--mode", "odt", "--activation", "silu"), "ODT", "dt"),
        # Controls. ODT+TD3 with the RL term off: the same updates on the same replay (83% offline steps), so what
        # ODT+TD3 gains over it is the RL term's, not more supervised training on a DT that was not converged
        "odt_td3_no_rl": Method(
            "odt_td3.py",
            ("--mode", "odt_td3", "--alpha", "0"),
            "ODT+TD3, RL term off",
            "odt_td3_pretraining",
            "--pretraining-from",
        ),
        # GRPO-DT acting at context 5 instead of the preset's 1 (the shared DT scores higher there)
        "grpo_dt_c5": Method("grpo_dt.py", ("--c-online", "5"), "GRPO-DT, c_online 5", "dt"),
        # README's own random-data DT (300 updates, lr 1e-3, warmup 30), and GRPO-DT at the paper's configuration
        # from it: does any of the paper's configuration lift the DT README's main job finetunes?
        "dt_readme": Method("pretrain_dt.py", ("--num-updates", "300", "--warmup-steps", "30"), "README's DT"),
        "grpo_dt_readme": Method("grpo_dt.py", (), "GRPO-DT from README's DT", "dt_readme"),
    }
)
PAPER_STUDY_METHODS = ("dt", "iql", "odt_shared", "odt_td3_shared", "ppo_dt", "grpo_dt", "q_grpo_dt")
PAPER_CONTROLS = ("odt_td3_shared", "odt_td3_no_rl", "grpo_dt", "grpo_dt_c5")
ARTEFACTS["study-paper"] = Artefact(
    "Table 1 and Fig. exp_main at the paper's per-iteration configuration, on 2 CPU cores",
    "curves",
    "Every method from one converged DT, at its published per-iteration configuration, under one protocol",
    (
        Panel("main", "all methods", STUDY_DATASETS, PAPER_STUDY_METHODS),
        Panel("controls", "ODT+TD3 without its RL term; GRPO-DT at c_online 1 and 5", STUDY_DATASETS, PAPER_CONTROLS),
        Panel("readme", "GRPO-DT from README's 300-update DT", ("hopper-random-v2",), ("dt_readme", "grpo_dt_readme")),
    ),  # fmt: skip
    why="The two Hopper datasets the machine has offline: the generated hopper-random stand-in and the SAC data "
    "(hopper-medium).",
    seeds=3,
    directions=ARTEFACTS["study"].directions,
)
ARTEFACTS["study-paper-ablation"] = Artefact(
    "Figs. hindsightrelabel, ablation (c), (d) and additional (d) at the paper's per-iteration configuration",
    "curves",
    "GRPO-DT's design choices on the SAC Hopper data, at the hopper preset (2 seeds)",
    (
        Panel("relabel", "with vs without hindsight relabeling", SAC, ("grpo_dt", "grpo_dt_relabel")),
        Panel("ratio", "sequence vs token ratio", SAC, ("grpo_dt", "grpo_dt_token")),
        Panel("leval", "L_eval 100 vs 400", SAC, ("grpo_dt_leval100", "grpo_dt")),
        Panel("reset", "active vs uniform reset points", SAC, ("grpo_dt", "grpo_dt_uniform")),
    ),
    # the SAC data only: on the random stand-in every method settled at 2-6 in the cpu study, where an ablation
    # has nothing to move; the baseline GRPO-DT runs are the study's own (same seeds, same iterations)
    why="The SAC-collected Hopper data (hopper-medium); GRPO-DT at the hopper preset (L_traj 15, L_eval 400).",
    seeds=2,
    directions=(
        "hindsight relabeling hurts (Fig. hindsightrelabel: unstable, lower)",
        "token-level ratio hurts (Fig. ablation (c))",
        "L_eval: larger is better, 400 above 100 (Fig. additional (d))",
        "uniform reset points learn slower than active ones (Fig. ablation (d))",
    ),
)
# The generated hopper-random stand-in, written once before the study and read by every run (pretraining,
# ODT+TD3, IQL, Q-guided GRPO-DT's critic) as a file: the scripts generate a stand-in from their own --seed, so
# finetuning seeds 101-103 would otherwise read three other datasets than the DT's. Written by
#   python -m common.datasets --env-id hopper-random-v2 --n-steps 20000 --seed 100 --out <this path>
# (20000 steps: README's main job and the cpu scale; seed 100: the pretraining seed); repro/cpu_paper_study.sh writes
# it when it is missing. It lives in the study's tree (data/, ignored by git; ../shared/data is read-only), or where
# PUREDT_STUDY_DATA says.
PAPER_RANDOM = os.path.join(os.environ.get("PUREDT_STUDY_DATA", "data"),
                            "hopper-random-v2_uniform-random_20000steps_seed100.hdf5")  # fmt: skip
# the shared DT; its eval flags make the DT row the common protocol's score (it logs context 20 beside it)
PAPER_DT = (*SMALL_MODEL, "--batch-size", "64", "--learning-rate", "1e-3", "--warmup-steps", "500",
            "--num-updates", PAPER_PRETRAIN_UPDATES, "--eval-context", PROTOCOL_CONTEXT, "--eval-rtg", PROTOCOL_RTG,
            "--no-cuda")  # fmt: skip
# ODT+TD3 pretrains itself (its DT is deterministic and its critic trains during pretraining), once per dataset
# (odt_td3_pretraining, at the pretraining seed; its runs continue from it): the shared DT's
# length, data, model and recipe (batch 64, lr 1e-3, warmup 500, the pretraining seed), online at Yan et al.'s
# per-iteration settings (odt_td3.py's presets: 300 actor updates of batch 256 at context 20, one trajectory, eval
# context 5, lr 1e-4). ODT (odt_shared) finetunes the shared DT instead; the pretraining flags do not apply to it.
# A baseline's iteration takes about 6 minutes here: a checkpoint after each (the default, every 10, would lose up to
# an hour of a 2-hour run to an interruption; a checkpoint changes no number: tests/test_run_dirs.py)
BASELINE_SAVE = ("--save-every", "1")
PAPER_ODT_TD3 = ("--iterations", BASELINE_ITERATIONS, *BASELINE_SAVE, *SMALL_MODEL, *PROTOCOL, "--no-cuda")  # every run
# the odt_td3.py runs with ODT+TD3's pretraining: the pretraining itself and the runs started from it, which must
# name the same flags (not odt_shared, which finetunes the shared DT: there is no pretraining to set)
PAPER_ODT_TD3_PRETRAIN = ("--pretrain-updates", PAPER_PRETRAIN_UPDATES, "--pretrain-batch-size", "64",
                          "--pretrain-learning-rate", "1e-3", "--warmup-steps", "500",
                          "--pretrain-seed", str(PAPER_PRETRAIN_SEED))  # fmt: skip
SCALES["cpu-paper"] = Scale(
    "the paper's per-iteration configuration, small model, one converged shared DT, one protocol (2 CPU cores)",
    seeds=len(PAPER_SEEDS),
    first_seed=PAPER_SEEDS[0],
    pretrain_seed=PAPER_PRETRAIN_SEED,
    flags={
        "pretrain_dt.py": PAPER_DT,
        # the hopper presets unchanged: 16 x 4 x 8 = 512 sub-trajectories, L_traj 15, L_eval 400, n_batch 256,
        # 8 updates, sub-buffer 2048, lr 5e-5, c_online 1 (GRPO-DT); PPO-DT's and Q-guided GRPO-DT's likewise,
        # the latter with its default critic pretraining (10000 critic updates on hopper)
        "grpo_dt.py": ("--iterations", PAPER_ITERATIONS, *PROTOCOL, "--no-cuda"),
        "ppo_dt.py": ("--iterations", PAPER_ITERATIONS, *PROTOCOL, "--no-cuda"),
        "q_grpo_dt.py": ("--iterations", PAPER_ITERATIONS, *PROTOCOL, "--no-cuda"),
        "odt_td3.py": PAPER_ODT_TD3,
        "odt_td3_pretraining": PAPER_ODT_TD3_PRETRAIN,
        "odt_td3_shared": PAPER_ODT_TD3_PRETRAIN,  # a run --pretraining-from another must set its pretraining flags
        "odt_td3_no_rl": PAPER_ODT_TD3_PRETRAIN,
        # Yan et al.'s IQL per iteration (300 critic steps, each followed by an actor step, batch 256); its critic
        # pretrains for as many steps as the DT did (iql.py's default: the checkpoint's update count)
        "iql.py": ("--iterations", BASELINE_ITERATIONS, *BASELINE_SAVE, *PROTOCOL, "--no-cuda"),
    },
    datasets={
        "hopper-random-v2": ("--dataset-path", PAPER_RANDOM),
        "hopper-medium-v2": ("--dataset-path", SHARED_HOPPER),
    },
)
