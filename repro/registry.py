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
    """the method whose checkpoint this one finetunes (--pretrained-path), run first"""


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
    # The CPU study's sweeps (issue 13): L_traj in {3, 15, 50} and L_eval in {10, 100, 400}; the middle
    # values are the cpu scale's GRPO-DT run itself (preset L_traj 15, --l-eval 100), so only the ends are new
    **{f"grpo_dt_ltraj{v}": Method("grpo_dt.py", ("--l-traj", str(v)), f"L_traj = {v}", "dt") for v in (3, 50)},
    "grpo_dt_leval10": Method("grpo_dt.py", ("--l-eval", "10"), "L_eval = 10", "dt"),
}

# Scripts and flags that other helpers are adding now: a registered command that needs one of
# them is skipped (by the runner and by the parse test) with this reason until it is in the tree.
PENDING = {
    "iql.py": "issue 10 (iql.py, being written)",
    ("pretrain_dt.py", "--backbone"): "issue 11 (Reinformer backbone, being added)",
    ("grpo_dt.py", "--backbone"): "issue 11 (Reinformer backbone, being added)",
    ("iql.py", "--dataset-path"): "issue 10 (iql.py reads the data itself)",
    ("iql.py", "--generated-steps"): "issue 10 (iql.py reads the data itself)",
}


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


# The CPU-scale study (issue 13): the paper's comparisons on the two Hopper datasets that exist offline,
# the generated random stand-in and the SAC-collected data as hopper-medium (scale "cpu" maps them).
STUDY_DATASETS = ("hopper-random-v2", "hopper-medium-v2")
SAC = ("hopper-medium-v2",)  # the SAC data stands in for hopper-medium at the cpu scale
STUDY_METHODS = ("dt", "iql", "odt", "odt_td3", "ppo_dt", "grpo_dt", "q_grpo_dt")
ARTEFACTS["study"] = Artefact(
    "issue 13: Table 1 and Fig. exp_main at CPU scale",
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
    "issue 13: Figs. hindsightrelabel, ablation and additional (c), (d) at CPU scale",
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
    """seeds 1..seeds unless --seeds says otherwise"""
    flags: dict = field(default_factory=dict)
    """script -> flags added to each of its runs (a method's own flags win)"""
    datasets: Optional[dict] = None
    """the datasets this scale can run -> flags that point the data scripts at their data (None: all)"""
    substitutes: dict = field(default_factory=dict)
    """a dataset this scale cannot run -> the one it runs instead"""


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
