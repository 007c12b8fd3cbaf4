"""Q-guided GRPO-DT: online finetuning of a Decision Transformer with GRPO, actions scored by a TD3 critic.

Section 3.3.1 ("Q-Guided GRPO-DT") of "Online Finetuning Decision Transformers with Pure RL Gradients" (Luo & Zhu):
Algorithm 1 without the reset operation of its line 6. Instead of rolling out G sub-trajectories from a reset point,
G actions sampled from the current policy at a buffered (state, RTG) are scored by a critic, R(a_i) = Q(s, a_i). The
critic is TD3's (Fujimoto et al. 2018) as ODT+TD3 trains it (the paper's appendix: "largely follows" Yan et al.).
The functions appear in the order the run calls them:

  0. before iteration 1: the critic pretrains on the offline data, the pretrained DT as its target policy
     (pretrain_critic);
  1. line 2: N_full full trajectories with the stochastic policy at g_online into a FIFO replay of 32 (run_episodes; no
     hindsight relabeling, no resets); they join the critic's offline-seeded replay and the critic trains on it
     (critic_updates: target policy smoothing, clipped double Q, Polyak targets, a' from a Polyak copy of the DT);
  2. lines 3-6 without the reset: 16 trajectories with p(tau) proportional to |tau|, K = 4 points in each by active
     sampling (choose_points), G actions at each point, R(a_i) = min(Q1, Q2)(s, a_i) (q_scored_groups);
  3. lines 7-8: Eq. (normalization), the Delta_r filter, a FIFO of 2048 one-step sub-trajectories (push_groups);
  4. line 10: GRPO updates, Eq. (grpo_advantage) (one step, so the sequence-level ratio is the token ratio), PPO
     clipping, -beta KL(pi || pi_ref) and an adaptive entropy bonus kappa * H with H >= -dim(A) (policy_updates);
  5. evaluation with the mean action (evaluate_policy; --protocol-* and --eval-stochastic add the study's).

Implementation details with where each comes from: docs/q_grpo_dt.md.

    python q_grpo_dt.py --env-id ant-medium-replay-v2           # the paper's setting, needs the D4RL file
    python q_grpo_dt.py --env-id hopper-random-v2               # offline: generated data, pretrains first
"""

from __future__ import annotations

import copy
import json
import os
import random
import sys
import time
from dataclasses import asdict, dataclass
from typing import Literal, Optional

# Set before torch loads libgomp: its idle threads then sleep instead of spinning on the cores that the
# environments' physics threads step on between policy forwards (common/state.py, BatchEnv; measured in
# docs/grpo_dt.md "Speed"). It changes no result; a value already in the environment is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch
import torch.nn.functional as F
import tyro

from common.checkpoint import check_diverged, check_finite, load_checkpoint
from common.datasets import check_dataset_file, download_d4rl, load_trajectories, returns_to_go
from common.envs import DatasetError, get_spec, transform_reward
from common.episodes import Episodes
from common.evaluation import PROTOCOL_FLAGS, check_protocol, protocol_evaluations, score_metrics
from common.model import (
    FORWARD_CHUNK,
    DecisionTransformer,
    action_variance,
    build_optimizer,
    entropy_dual_step,
    policy_on_windows,
    tanh_gaussian_entropy,
    tanh_gaussian_kl,
    tanh_gaussian_log_prob,
    tanh_gaussian_mean_action,
    tanh_gaussian_sample,
)
from common.presets import GRPO_DT, N_FULL, ODT_TD3
from common.pretrain_cache import pretrained_checkpoint
from common.replay import replay_for_checkpoint, replay_from_checkpoint
from common.runs import (
    Run,
    UserError,
    apply_learning_rate,
    check_args,
    check_checkpoint_file,
    prepare_run_dir,
    write_config,
)
from common.td3 import TwinCritic, polyak_update, td3_target
from common.video import record_episode

# The paper's GRPO-DT table (common/presets.py), as grpo_dt.py reads it. Q-guided GRPO-DT uses n_batch, c_online,
# g_online, epsilon and Delta_r from it; the columns in PRESET_UNUSED have no meaning here (no sub-trajectory
# rollouts: L_traj, L_eval and their gamma) or are replaced by the Q-guided values of the appendix (lr 1e-5,
# kappa_init 1e-2). Delta_r: the appendix names only the learning rate and kappa_init as this variant's changes, so
# it keeps the table's value (a margin on Q values here); the run logs the kept fraction (sub/kept_fraction).
PRESETS = GRPO_DT
PRESET_UNUSED = ("c_offline", "l_traj", "l_eval", "gamma", "learning_rate", "kappa_init")
# The critic's presets are ODT+TD3's (the paper's appendix: the critic "largely follows" Yan et al.'s ODT+TD3), from
# its per-dataset table (common/presets.py): learning rate, discount, and the size of the transition replay in
# trajectories, seeded with the highest-return offline ones. Critic pretraining on the offline data (decision,
# docs/q_grpo_dt.md): as many critic updates as ODT+TD3 makes in its pretraining, its actor updates there x the
# critic updates per actor update (hopper 5000 x 2, walker2d 10000 x 2, Adroit 40000 x 1, AntMaze 200000 x 1).
CRITIC_PRESETS = {name: {"critic_lr": row["critic_lr"], "critic_gamma": row["gamma"],
                         "critic_replay_size": row["replay_size"],
                         "critic_pretrain_steps": row["pretrain_updates"] * row["actor_update_interval"]}
                  for name, row in ODT_TD3.items()}  # fmt: skip
CRITIC_LAYER_NORM = {"mujoco": False, "adroit": True, "antmaze": True}  # parameter-free, hidden layers (ODT+TD3's)
EVAL_SEED_OFFSET = 10_000  # evaluation seeds are disjoint from the rollout seeds
ROLLOUT_SEED_STRIDE = 1_000_003
# Bound on |log w| before exp, as grpo_dt.py and ppo_dt.py bound theirs: the one-step log-ratio sums dim(A) terms
# and exp overflows float32 above 88.7 nats. Inside [-20, 20] nothing changes.
LOG_RATIO_BOUND = 20.0
# Divergence guard (docs/q_grpo_dt.md, "Divergence guard"): a run can diverge without a NaN, and is then as lost.
# Measured, iteration means of tiny runs: KL <= 3.5e-7, entropy >= 0.19 nats, ratio mean 1.00; at learning rate
# 1e3: KL 2.9e11 to 1.9e20, entropy -8e5 to -7.6e8, ratio mean 0.5 then 0 from the 1st iteration on. A critic at
# learning rate 1e3 overflows to inf within 5 steps (the finite check stops it), so no bound on it.
MAX_KL_PER_DIM = 100.0
"""KL(pi || pi_ref), nats per action dimension: the means ~14 sigma apart within ref_update_every updates"""
MIN_ENTROPY_PER_DIM = -20.0
"""entropy estimate, nats per action dimension (20x below rho = -dim(A)): at log sigma's floor -5 it needs
every pre-tanh mean beyond |u| ~ 9, where float32's tanh is +-1: the policy has saturated"""
RATIO_MEAN_BOUNDS = (1e-2, 1e2)
"""mean ratio pi / pi_old over the updates' batches: 1 in expectation under pi_old for any pi"""


@dataclass
class Args:
    exp_name: str = "q_grpo_dt"
    """name of this experiment (part of the run name)"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, CUDA is used when available"""
    track: bool = False
    """if toggled, the run is also logged to Weights & Biases"""
    wandb_project_name: str = "puredt"
    """the wandb project name"""
    wandb_entity: Optional[str] = None
    """the wandb entity (team)"""
    run_dir: Optional[str] = None
    """where metrics and checkpoints go (default runs/<env-id>__<exp-name>__<seed>)"""
    save_every: int = 10
    """write a resumable checkpoint every this many iterations (and at the end)"""
    resume: bool = False
    """continue run_dir's run from its checkpoint; with no checkpoint there yet, start the run there.
    Flags must match its config.json except iterations, save/eval frequency, tracking and learning rates"""
    overwrite: bool = False
    """start a new run in a run_dir that holds one: deletes its config.json, metrics.jsonl and checkpoint.pt"""

    # Algorithm specific arguments
    env_id: str = "hopper-medium-v2"
    """D4RL dataset name; selects the environment and the paper's preset"""
    pretrained_path: Optional[str] = None
    """checkpoint of pretrain_dt.py; without one, pretrain_dt.py runs first and its result is cached"""
    pretrain_flags: str = ""
    """extra flags for pretrain_dt.py when it runs here, written with '=': --pretrain-flags='--num-updates 300'"""
    dataset_path: Optional[str] = None
    """offline data the critic pretrains on and its replay starts with (default: the checkpoint's data source)"""
    minari_download: bool = False
    """allow downloading the matching Minari dataset for the offline data (needs network)"""
    download: bool = False
    """fetch D4RL's file for --env-id into ~/.d4rl/datasets first, where the pretraining reads it (needs network)"""
    generated_steps: int = 1_000_000
    """size of the generated stand-in for *-random-* names when the checkpoint's data cannot be found"""
    iterations: int = 200
    """outer iterations T (paper: unspecified; an argument)"""
    n_full: Optional[int] = None
    """full trajectories per iteration (preset: 1 MuJoCo/AntMaze, 5 Adroit)"""
    replay_size: int = 32
    """full-trajectory FIFO replay, in trajectories (paper: 32, as GRPO-DT)"""
    n_traj_sample: int = 16
    """trajectories sampled from the replay per iteration, p proportional to length (GRPO-DT: 16)"""
    n_score_points: int = 4
    """(state, RTG) points per sampled trajectory whose G actions the critic scores (GRPO-DT's K=4)"""
    point_sampling: Literal["active", "uniform"] = "active"
    """how the points are picked in a trajectory: active (softmax of action variance, section 3.2) or uniform"""
    group_size: int = 8
    """group size G: actions sampled and scored at each point (paper: 8)"""
    q_score: Literal["min", "q1"] = "min"
    """R(a) = min(Q1, Q2) (default: the pessimistic twin estimate) or Q1 (TD3's actor convention)"""
    sub_buffer_size: int = 2048
    """one-step sub-trajectory FIFO buffer (paper: 2048)"""
    n_updates: int = 8
    """policy optimizer steps per iteration, each on n_batch entries (paper, section 4: '8 x 256')"""
    n_batch: Optional[int] = None
    """entries per policy optimizer step, drawn uniformly from the buffer (preset)"""
    c_online: Optional[int] = None
    """context length of online rollouts and updates (preset)"""
    g_online: Optional[float] = None
    """initial RTG of online rollouts and evaluation, raw reward units (preset)"""
    clip_eps: Optional[float] = None
    """PPO/GRPO clip epsilon (preset)"""
    delta_r: Optional[float] = None
    """drop members whose |Q - group mean Q| <= delta_r (preset: the GRPO-DT table's; Q in transformed units)"""
    learning_rate: float = 1e-5
    """LAMB learning rate of the policy (paper appendix, Q-guided: 1e-5)"""
    kappa_init: float = 1e-2
    """initial entropy dual variable kappa (paper appendix, Q-guided: 1e-2)"""
    kappa_lr: float = 1e-4
    """Adam learning rate of log kappa (ODT's temperature learning rate; paper: unspecified)"""
    kl_beta: float = 1e-3
    """KL coefficient beta (paper's common table)"""
    ref_update_every: int = 4
    """refresh pi_ref every this many policy updates (paper section 2)"""
    weight_decay: float = 1e-4
    """policy weight decay (paper's common table)"""
    grad_clip: float = 0.5
    """policy gradient-norm clip (paper's common table)"""

    # The TD3 critic (paper appendix: "largely follows the practice of" ODT+TD3; Yan et al.'s ODT+TD3 code, main.py)
    critic_pretrain_steps: Optional[int] = None
    """critic updates on the offline data before finetuning, target policy = the pretrained DT (preset)"""
    critic_replay_size: Optional[int] = None
    """critic's transition replay in trajectories, seeded with the best offline ones (preset: ODT+TD3's)"""
    critic_steps: int = 600
    """critic gradient steps per iteration (ODT+TD3: 600)"""
    critic_batch: int = 256
    """transitions per critic step, drawn uniformly from the replay (ODT+TD3: 256)"""
    critic_hidden: int = 256
    """width of the two hidden layers of each Q-network (ODT+TD3: 256-256)"""
    critic_lr: Optional[float] = None
    """AdamW learning rate of the critic (ODT+TD3: 1e-3 MuJoCo, 2e-4 Adroit/AntMaze)"""
    critic_weight_decay: float = 1e-2
    """AdamW weight decay of the critic (torch's AdamW default; ODT+TD3 sets none explicitly)"""
    critic_gamma: Optional[float] = None
    """TD discount (ODT+TD3: 0.99, 0.998 AntMaze)"""
    tau: float = 0.005
    """Polyak rate of the critic targets and the policy target (TD3)"""
    policy_noise: float = 0.2
    """std of the target policy smoothing noise (TD3)"""
    noise_clip: float = 0.5
    """the smoothing noise is clipped to +-noise_clip (TD3)"""
    eval_episodes: int = 10
    """evaluation episodes after each iteration (mean action, g_online)"""
    protocol_context: Optional[int] = None
    """also evaluate with the mean action at this context (<= the model's K) and --protocol-rtg: eval/protocol_*"""
    protocol_rtg: Optional[float] = None
    """the target return of that evaluation, raw reward units (with --protocol-context)"""
    eval_stochastic: bool = False
    """also score the policy as its rollouts act (sampled, c_online, g_online): eval/stochastic_score, _entropy"""
    bf16: bool = False
    """bf16 autocast for rollout forwards"""
    capture_video: bool = False
    """if toggled, writes one evaluation episode of the final policy as a GIF to run_dir/videos/final.gif"""

    # filled at runtime
    rtg_scale: float = 0.0
    """RTG scale, read from the checkpoint"""


def resolve(args: Args) -> Args:
    """Fill every preset field the user left unset (the result is printed and logged)."""
    presets = {**PRESETS[args.env_id], **CRITIC_PRESETS[args.env_id], "n_full": N_FULL[get_spec(args.env_id).domain]}
    for key, value in presets.items():
        if key not in PRESET_UNUSED and getattr(args, key) is None:
            setattr(args, key, value)
    if args.run_dir is None:
        args.run_dir = os.path.join("runs", f"{args.env_id}__{args.exp_name}__{args.seed}")
    return args


def validate_args(args: Args) -> None:
    """Reject nonsense values once presets are resolved, before any work: one line each (UserError)."""
    check_args(
        args,
        positive=("iterations", "save_every", "n_full", "replay_size", "n_traj_sample", "n_score_points",
                  "sub_buffer_size", "n_updates", "n_batch", "c_online", "learning_rate", "kappa_init", "kappa_lr",
                  "ref_update_every", "grad_clip", "critic_steps", "critic_batch", "critic_hidden", "critic_lr",
                  "eval_episodes"),
        non_negative=("delta_r", "kl_beta", "weight_decay", "critic_weight_decay", "policy_noise", "noise_clip"),
        unit_open=("clip_eps",),
        unit_half_open=("critic_gamma", "tau"),
        group=("group_size",),
    )  # fmt: skip
    ckpt = None
    if args.pretrained_path is not None:
        ckpt = check_checkpoint_file(args.pretrained_path, args=args, from_checkpoint=("rtg_scale",))
    # the protocol's flags before any work; the context against the model's K here if the checkpoint is known
    if problem := check_protocol(args.protocol_context, args.protocol_rtg, ckpt and ckpt["model_config"]["max_length"]):
        raise UserError(problem)


def named_dataset_file(dataset_source: Optional[str]) -> Optional[str]:
    """The file a checkpoint's dataset_source names (``generated:<path> (...)`` and the like), or None."""
    for prefix in ("d4rl-hdf5:", "d4rl-cache:", "generated:"):
        if (dataset_source or "").startswith(prefix):
            return dataset_source[len(prefix) :].split(" (")[0]
    return None


def offline_dataset_path(dataset_path: Optional[str], dataset_source: Optional[str]) -> Optional[str]:
    """The offline data's file: --dataset-path, else the file the checkpoint was pretrained on, if it names one."""
    if dataset_path is not None:
        return dataset_path
    path = named_dataset_file(dataset_source)
    return path if path is not None and os.path.isfile(path) else None


# ALGO LOGIC: what trains: the policy and pi_ref (GRPO), the twin critic and TD3's Polyak copies, their optimisers


@dataclass
class Nets:
    """The networks of a run with their optimisers (``build_nets``), each in the checkpoint (``CHECKPOINT_PARTS``)."""

    model: DecisionTransformer  # pi_theta, the pretrained DT being finetuned
    ref_model: DecisionTransformer  # pi_ref of the KL term, refreshed every ref_update_every updates
    optimizer: torch.optim.Optimizer  # LAMB; Adam on biases and LayerNorm
    kappa_optimizer: torch.optim.Optimizer  # Adam on log kappa
    critic: TwinCritic
    critic_target: TwinCritic
    policy_target: DecisionTransformer  # TD3's Polyak copy of the actor: its mean action is a' at s'
    critic_optimizer: torch.optim.Optimizer  # AdamW


CHECKPOINT_PARTS = {"ref_model_state": "ref_model", "policy_target_state": "policy_target", "critic_state": "critic",
                    "critic_target_state": "critic_target", "optimizer": "optimizer",
                    "kappa_optimizer": "kappa_optimizer", "critic_optimizer": "critic_optimizer"}  # fmt: skip
"""checkpoint key -> the ``Nets`` field whose state_dict it holds (the policy's own weights are model_state)"""


def make_critic(env_id: str, hidden: int) -> TwinCritic:
    """The twin critic of a dataset: LayerNorm off on MuJoCo, on on Adroit and AntMaze."""
    spec = get_spec(env_id)
    return TwinCritic(spec.obs_dim, spec.act_dim, hidden, CRITIC_LAYER_NORM[spec.domain])


def build_nets(model, args: Args, device) -> Nets:
    """The pretrained DT with dropout off and kappa at kappa_init, its optimisers, pi_ref, the critic side."""
    model.set_dropout(0.0)  # paper: dropout disabled in finetuning
    with torch.no_grad():
        model.log_temperature.fill_(np.log(args.kappa_init))  # paper appendix, Q-guided: kappa_init 1e-2
    optimizer = build_optimizer(model, args.learning_rate, args.weight_decay)
    kappa_optimizer = torch.optim.Adam([model.log_temperature], lr=args.kappa_lr)
    ref_model = copy.deepcopy(model).requires_grad_(False)
    policy_target = copy.deepcopy(model).requires_grad_(False)
    critic = make_critic(args.env_id, args.critic_hidden).to(device)
    critic_target = copy.deepcopy(critic).requires_grad_(False)
    critic_optimizer = torch.optim.AdamW(critic.parameters(), lr=args.critic_lr, weight_decay=args.critic_weight_decay)
    return Nets(model, ref_model, optimizer, kappa_optimizer, critic, critic_target, policy_target, critic_optimizer)


def nets_state(nets: Nets) -> dict:
    """The checkpoint's entries for ``nets`` beside the policy's weights."""
    return {key: getattr(nets, field).state_dict() for key, field in CHECKPOINT_PARTS.items()}


def load_nets(nets: Nets, ck: dict, args: Args) -> None:
    """Restore ``nets`` from a checkpoint, with this run's learning rates, not the saved ones."""
    nets.model.load_state_dict(ck["model_state"])
    for key, field in CHECKPOINT_PARTS.items():
        getattr(nets, field).load_state_dict(ck[key])
    apply_learning_rate(nets.optimizer, args.learning_rate)
    apply_learning_rate(nets.kappa_optimizer, args.kappa_lr)
    apply_learning_rate(nets.critic_optimizer, args.critic_lr)


# ALGO LOGIC: before line 1, the critic learns the pretrained DT's Q-function on the offline data (docs/q_grpo_dt.md
# item 15): TD3 (Fujimoto et al. 2018) with the conventions of Yan et al.'s ODT+TD3 code, main.py, which the paper's
# appendix says the critic "largely follows"


def transition_record(states, actions, rtg, rewards, terminated: bool) -> dict:
    """One trajectory of the critic's replay: T transitions and the state after the last one.

    states [T+1, obs] normalised (row T: the state after the last step), actions [T, act], rtg [T+1]
    scaled RTG tokens (row T: the token after the last reward), rewards [T] transformed, terminated:
    whether the episode ended by termination (a time-out bootstraps, as in TD3).
    """
    return {"states": np.asarray(states, np.float32), "actions": np.asarray(actions, np.float32),
            "rtg": np.asarray(rtg, np.float32), "rewards": np.asarray(rewards, np.float32),
            "terminated": bool(terminated), "length": len(rewards)}  # fmt: skip


def offline_records(trajectories: list[dict], state_mean, state_std, rtg_scale: float, family: str) -> list[dict]:
    """The offline dataset as critic-replay trajectories.

    RTG tokens are the data's own returns-to-go (raw rewards, times the checkpoint's rtg_scale), which is
    what the DT was pretrained on; the critic's rewards are transformed. The state after the last step
    is the file's last next observation (its last observation where the file has none).
    """
    records = []
    for t in trajectories:
        obs = np.asarray(t["observations"], np.float32)
        last = t["next_observations"][-1] if "next_observations" in t else obs[-1]
        states = (np.concatenate([obs, np.asarray(last, np.float32)[None]]) - state_mean) / state_std
        rtg = np.concatenate([returns_to_go(t["rewards"], rtg_scale), [0.0]])
        records.append(transition_record(states, t["actions"], rtg, transform_reward(family, t["rewards"]),
                                         bool(t["terminals"][-1])))  # fmt: skip
    return records


def seed_critic_replay(records: list[dict], size: int) -> list[dict]:
    """ODT's replay seeding: the ``size`` highest-return offline trajectories, ascending (the worst leave first)."""
    returns = np.array([float(r["rewards"].sum()) for r in records])
    return [records[i] for i in np.argsort(returns, kind="stable")[-size:]]


def flatten_records(records: list[dict]) -> dict:
    """Flat rows of every trajectory (T+1 rows each) and the row index of every transition.

    states [R, obs], actions [R, act] (0 on each final row), rtg [R], timesteps [R], start [R] (the
    trajectory's first row), and per transition: rows [N] (its row; its s' is row + 1), reward [N],
    terminated [N] (True only on the last transition of a terminated trajectory).
    """
    cat = np.concatenate
    lengths = np.array([r["length"] for r in records])
    offsets = cat([[0], np.cumsum(lengths + 1)[:-1]])
    act_dim = records[0]["actions"].shape[1]
    return {
        "states": cat([r["states"] for r in records]),
        "actions": cat([cat([r["actions"], np.zeros((1, act_dim), np.float32)]) for r in records]),
        "rtg": cat([r["rtg"] for r in records]),
        "timesteps": cat([np.arange(n + 1) for n in lengths]),
        "start": np.repeat(offsets, lengths + 1),
        "rows": cat([o + np.arange(n) for o, n in zip(offsets, lengths)]),
        "reward": cat([r["rewards"] for r in records]),
        "terminated": cat([(np.arange(r["length"]) == r["length"] - 1) & r["terminated"] for r in records]),
    }


def gather_windows(flat: dict, rows: np.ndarray, context: int, device) -> dict:
    """The context window ending at each of ``rows``: [B, c, ...] tensors, left-padded and masked as ContextWindow.

    Position c-1 is the row itself; its action token is 0 (the policy acts there; the causal mask hides
    it anyway). Positions before the trajectory's first row are padding (zeros, mask False).
    """
    position = rows[:, None] - (context - 1) + np.arange(context)[None]  # [B, c]
    mask = position >= flat["start"][rows][:, None]
    idx = np.where(mask, position, 0)
    states = np.where(mask[..., None], flat["states"][idx], 0.0)
    actions = np.where(mask[..., None], flat["actions"][idx], 0.0)
    actions[:, -1] = 0.0
    rtg = np.where(mask, flat["rtg"][idx], 0.0)[..., None]
    timesteps = np.where(mask, flat["timesteps"][idx], 0)

    def to(x, dt=torch.float32):
        return torch.as_tensor(x, dtype=dt, device=device)

    return {"states": to(states), "actions": to(actions), "rtg": to(rtg), "timesteps": to(timesteps, torch.long),
            "mask": to(mask, torch.bool)}  # fmt: skip


def transition_batch(flat: dict, idx: np.ndarray, device) -> dict:
    """Transitions idx (indices into flat["rows"]): s, a, r, done and s' as tensors (the caller adds a'(s'))."""
    rows = flat["rows"][idx]

    def to(x, dt=torch.float32):
        return torch.as_tensor(x, dtype=dt, device=device)

    return {"state": to(flat["states"][rows]), "action": to(flat["actions"][rows]),
            "reward": to(flat["reward"][idx]), "terminated": to(flat["terminated"][idx], torch.bool),
            "next_state": to(flat["states"][rows + 1])}  # fmt: skip


@torch.no_grad()
def next_mean_actions(policy, flat: dict, idx: np.ndarray, context: int, device) -> torch.Tensor:
    """The target policy's mean action at s' of transitions idx, on the window that ends at s' [B, act]."""
    mu, _ = policy_on_windows(policy, gather_windows(flat, flat["rows"][idx] + 1, context, device))
    return tanh_gaussian_mean_action(mu)


def critic_step(critic, critic_target, critic_optimizer, batch: dict, gamma: float, policy_noise: float,
                noise_clip: float, noise: Optional[torch.Tensor] = None,
                where: str = "a critic step") -> dict:  # fmt: skip
    """One TD3 critic update on a batch of transitions; then the target critic's Polyak step is the caller's.

    batch: state [B, obs] (normalised), action [B, act], reward [B] (transformed), terminated [B] bool,
    next_state [B, obs], next_mean_action [B, act] (the target policy's mean action at s'). Loss:
    MSE(Q1, y) + MSE(Q2, y), y = ``td3_target``. Returns the losses, mean Q1, and y [B].
    """
    y = td3_target(critic_target, batch["next_state"], batch["next_mean_action"], batch["reward"],
                   batch["terminated"], gamma, policy_noise, noise_clip, noise)  # fmt: skip
    q1, q2 = critic(batch["state"], batch["action"])
    q1_loss, q2_loss = F.mse_loss(q1, y), F.mse_loss(q2, y)
    critic_optimizer.zero_grad(set_to_none=True)
    (q1_loss + q2_loss).backward()
    check_finite(where, q1_loss=q1_loss, q2_loss=q2_loss)  # before the step: a NaN never reaches the weights
    critic_optimizer.step()
    return {"q1_loss": q1_loss.item(), "q2_loss": q2_loss.item(), "q_mean": q1.mean().item(),
            "target_mean": y.mean().item(), "y": y}  # fmt: skip


def critic_steps(nets: Nets, flat: dict, n_steps: int, args: Args, rng, device, where: str, done: int,
                 fixed_next_action: Optional[torch.Tensor] = None) -> dict[str, list]:  # fmt: skip
    """n_steps TD3 steps (``critic_step``) on transitions drawn uniformly from ``flat``, each followed by the targets.

    a' is the policy target's mean action on the window that ends at s', and both the target critic and the policy
    target follow each step; with ``fixed_next_action`` [N, act] (a' of every transition of a policy that does not
    change) only the target critic does. Step k is named f"{where} {done + k}". Returns each step's losses and means.
    """
    stats = {"q1_loss": [], "q2_loss": [], "q_mean": [], "target_mean": []}
    nets.critic.train()
    for step in range(n_steps):
        idx = rng.integers(len(flat["rows"]), size=args.critic_batch)
        batch = transition_batch(flat, idx, device)
        if fixed_next_action is None:
            batch["next_mean_action"] = next_mean_actions(nets.policy_target, flat, idx, args.c_online, device)
        else:
            batch["next_mean_action"] = fixed_next_action[torch.as_tensor(idx, device=device)]
        out = critic_step(nets.critic, nets.critic_target, nets.critic_optimizer, batch, args.critic_gamma,
                          args.policy_noise, args.noise_clip, where=f"{where} {done + step + 1}")  # fmt: skip
        polyak_update(nets.critic_target, nets.critic, args.tau, lerp=False)
        if fixed_next_action is None:
            polyak_update(nets.policy_target, nets.model, args.tau, lerp=False)
        for key in stats:
            stats[key].append(out[key])
    nets.critic.eval()
    return stats


def pretrain_critic(nets: Nets, flat: dict, args: Args, rng, device) -> dict:
    """critic_pretrain_steps TD3 steps on the offline transitions, the pretrained DT as the target policy.

    As ODT+TD3 trains its critic during pretraining (Yan et al.'s code, main.py). The DT does not change here, so its
    Polyak copy equals it: its mean action at every s' is computed once, in chunks. Returns the mean losses of the
    last 10% of the steps (critic_pretrain/*).
    """
    n, steps = len(flat["rows"]), args.critic_pretrain_steps
    if steps == 0:
        return {}
    nets.model.eval()
    next_action = torch.cat([next_mean_actions(nets.model, flat, np.arange(i, min(i + FORWARD_CHUNK, n)), args.c_online,
                                               device) for i in range(0, n, FORWARD_CHUNK)])  # [N, act]  # fmt: skip
    stats = critic_steps(nets, flat, steps, args, rng, device, "critic pretraining step", 0, next_action)
    tail = max(steps // 10, 1)
    return {f"critic_pretrain/{k}": float(np.mean(v[-tail:])) for k, v in stats.items()}


# ALGO LOGIC: Algorithm 1 line 2, full trajectories with the current stochastic policy (no relabeling, no resets)


@torch.no_grad()
def run_episodes(model, env_id, n, seed, g_online, context, state_mean, state_std, rtg_scale, device,
                 deterministic: bool, bf16=False) -> tuple[list[dict], int]:  # fmt: skip
    """n full episodes in one batch (no resets during them); returns per-episode records and env steps.

    Each record holds, per step t: the context window the policy saw (ContextWindow.get_rows), the
    raw RTG token, the action, the raw reward; the window of the step after the last one (the
    TD target's s' there); whether the episode terminated (not truncated); return and length.
    """
    model.eval()
    eps = Episodes(env_id, n, context, g_online, state_mean, state_std, rtg_scale, device, seed)
    steps = [{"windows": [], "rtg": [], "actions": [], "rewards": []} for _ in range(n)]
    final_window, terminal = [None] * n, np.zeros(n, dtype=bool)
    env_steps = 0
    while eps.alive.any():
        alive = np.flatnonzero(eps.alive)
        rows = eps.window.get_rows(alive)  # the context the policy sees at this step
        action = eps.window.act(model, deterministic=deterministic, amp=bf16)[0].cpu().numpy()
        for k, i in enumerate(alive):
            steps[i]["windows"].append({key: v[k] for key, v in rows.items()})
            steps[i]["rtg"].append(eps.rtg[i])
            steps[i]["actions"].append(action[i])
        # every stepped row rolls on, also the ones that just ended: their rolled window is s' there
        _, _, reward, terminated, _ = eps.step(action, roll_ended=True)
        env_steps += len(alive)
        for i in alive:
            steps[i]["rewards"].append(reward[i])
        for i in alive[~eps.alive[alive]]:
            final_window[i] = {key: v[0] for key, v in eps.window.get_rows([i]).items()}
            terminal[i] = terminated[i]
    eps.close()
    episodes = []
    for i in range(n):
        rec = steps[i]
        episodes.append({
            "windows": {k: np.stack([w[k] for w in rec["windows"]]) for k in rec["windows"][0]},  # [T, c, ...]
            "final_window": final_window[i],  # {k: [c, ...]}
            "rtg": np.asarray(rec["rtg"]),  # [T] raw RTG token at each step
            "actions": np.stack(rec["actions"]).astype(np.float32),  # [T, act_dim]
            "rewards": np.asarray(rec["rewards"]),  # [T] raw
            "terminated": bool(terminal[i]),
            "return": float(np.sum(rec["rewards"])),
            "length": len(rec["rewards"]),
        })  # fmt: skip
    return episodes, env_steps


def episode_record(episode: dict, family: str) -> dict:
    """An online episode of ``run_episodes`` as a critic-replay trajectory (its stored windows' newest rows)."""
    w, fw = episode["windows"], episode["final_window"]
    states = np.concatenate([w["states"][:, -1], fw["states"][-1:]])
    rtg = np.concatenate([w["rtg"][:, -1, 0], fw["rtg"][-1:, 0]])
    return transition_record(states, episode["actions"], rtg, transform_reward(family, episode["rewards"]),
                             episode["terminated"])  # fmt: skip


# ALGO LOGIC: the critic follows the replay each iteration (TD3), so that Q_phi_t scores the current policy's actions


def critic_updates(nets: Nets, critic_replay: list[dict], args: Args, rng, device, iteration: int, done: int) -> dict:
    """critic_steps TD3 steps on the critic's replay (``done`` steps came before them in the run): critic/* means.

    a' is the mean action of the Polyak copy of the DT on the window that ends at s' (the next step's window); both
    targets follow each step (docs/q_grpo_dt.md item 7: at the critic's step rate).
    """
    flat = flatten_records(critic_replay)
    stats = critic_steps(nets, flat, args.critic_steps, args, rng, device, f"iteration {iteration}, critic step", done)
    return {**{f"critic/{k}": float(np.mean(v)) for k, v in stats.items() if v},
            "critic/replay_transitions": len(flat["rows"])}  # fmt: skip


# ALGO LOGIC: Algorithm 1 lines 3-5, the (state, RTG) points: trajectories by length, points by action variance


def active_sampling_probs(variance: np.ndarray) -> np.ndarray:
    """Paper section 3.2: p_h = softmax_h(sigma_h^2), sigma_h^2 = mean over action dims of the variance.

    variance [T, act_dim] -> p [T].
    """
    score = variance.mean(axis=1)
    z = np.exp(score - score.max())  # softmax, shifted for stability
    return z / z.sum()


@torch.no_grad()
def choose_points(model, replay, n_traj, k, rng, mode, device) -> list[tuple[int, int]]:
    """Algorithm 1 lines 3-5: trajectories with p proportional to length, then K steps in each.

    Steps are drawn i.i.d. from p_h = softmax(sigma_h^2) under the current policy (active
    sampling), or uniformly. Returns (trajectory index, step) pairs, K consecutive per trajectory.
    """
    lengths = np.array([tr["length"] for tr in replay], dtype=np.float64)
    picked = rng.choice(len(replay), size=n_traj, replace=True, p=lengths / lengths.sum())
    points = []
    for j in picked:
        tr = replay[j]
        if mode == "active":
            windows = {key: torch.as_tensor(v, device=device) for key, v in tr["windows"].items()}
            _, log_std = policy_on_windows(model, windows)
            p = active_sampling_probs(action_variance(log_std).cpu().numpy())
        else:
            p = np.full(tr["length"], 1.0 / tr["length"])
        points += [(int(j), int(h)) for h in rng.choice(tr["length"], size=k, replace=True, p=p)]
    return points


def point_windows(points, replay, device) -> dict:
    """The stored context windows of (trajectory, step) points: {k: [P, c, ...]} tensors."""
    rows = [{k: v[h] for k, v in replay[j]["windows"].items()} for j, h in points]
    return {k: torch.as_tensor(np.stack([r[k] for r in rows]), device=device) for k in rows[0]}


# ALGO LOGIC: line 6 without the reset (section 3.3.1): G actions at each point, scored R(a_i) = Q(s_h, a_i)


@torch.no_grad()
def q_scored_groups(model, critic, windows: dict, group_size: int, q_score: str) -> dict:
    """Section 3.3.1: G actions a_i ~ pi(. | s_h, g_h) at each point, R(a_i) = Q(s_h, a_i).

    windows: the P points' context windows {k: [P, c, ...]} (``point_windows``). Returns the
    group-major entries of the would-be sub-trajectory buffer: windows w_* [P*G, c, ...], actions
    [P*G, act_dim], old_logp [P*G] (log pi_old of each action on its window), and the scores q [P, G].
    """
    P = windows["states"].shape[0]
    mu, log_std = policy_on_windows(model, windows)  # [P, act_dim]
    mu_g = mu[:, None].expand(P, group_size, -1)  # [P, G, act_dim]
    log_std_g = log_std[:, None].expand(P, group_size, -1)
    actions, _ = tanh_gaussian_sample(mu_g, log_std_g)
    # log pi_old of the stored action as the update will compute it (same clamp before atanh)
    old_logp = tanh_gaussian_log_prob(mu_g, log_std_g, actions)  # [P, G]
    state = windows["states"][:, -1][:, None].expand(P, group_size, -1)  # [P, G, obs] normalised s_h
    q1, q2 = critic(state, actions)
    q = torch.minimum(q1, q2) if q_score == "min" else q1  # [P, G]
    return {
        **{f"w_{k}": v.repeat_interleave(group_size, dim=0) for k, v in windows.items()},  # [P*G, c, ...]
        "actions": actions.reshape(P * group_size, -1),
        "old_logp": old_logp.reshape(-1),
        "q": q.cpu().numpy().astype(np.float64),
    }


def scored_groups(model, critic, replay: list[dict], args: Args, rng, device) -> dict:
    """Lines 3-6 of an iteration: ``choose_points`` in the replay, then ``q_scored_groups`` at their windows."""
    model.eval()
    points = choose_points(model, replay, args.n_traj_sample, args.n_score_points, rng, args.point_sampling, device)
    return q_scored_groups(model, critic, point_windows(points, replay, device), args.group_size, args.q_score)


# ALGO LOGIC: lines 7-8, the group advantages (Eq. normalization), the Delta_r filter and the sub-trajectory FIFO;
# group_advantages, active_sampling_probs, append_fifo and clipped_objective are grpo_dt.py's, copied so that this
# script reads alone (tests/test_common_pieces.py holds the copies equal)


def group_advantages(rewards: np.ndarray, delta_r: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (normalization): A = (r - group mean) / group std, per group; and the Delta_r filter.

    rewards [n_groups, G] (here R(a_i) = Q(s, a_i)) -> (advantages [n_groups, G], keep [n_groups, G]
    bool). A member is kept when |r - mean| > delta_r. The std is the unbiased sample std, as in
    grpo_dt.py. A group with zero spread gets advantage 0 (no NaN) and is dropped whole.
    """
    mean = rewards.mean(axis=1, keepdims=True)
    std = rewards.std(axis=1, ddof=1, keepdims=True)
    centred = rewards - mean
    adv = np.divide(centred, std, out=np.zeros_like(centred), where=std > 0)
    keep = np.abs(centred) > delta_r
    return adv, keep


def append_fifo(buffer: Optional[dict], new: dict, capacity: int) -> dict:
    """FIFO of dict-of-tensors: append rows, keep the newest ``capacity``."""
    if buffer is None:
        return {k: v[-capacity:] for k, v in new.items()}
    return {k: torch.cat([buffer[k], new[k]])[-capacity:] for k in buffer}


def push_groups(sub_buffer: Optional[dict], groups: dict, delta_r: float, capacity: int,
                device) -> tuple[Optional[dict], dict]:  # fmt: skip
    """Lines 7-8 on ``q_scored_groups``' output: advantages, the Delta_r filter, the kept entries into the FIFO.

    Returns the buffer and the iteration's sub/* statistics.
    """
    group_q = groups["q"]  # [n_points, G] raw Q values
    adv, keep = group_advantages(group_q, delta_r)  # [n_points, G]
    keep_idx = torch.as_tensor(np.flatnonzero(keep.reshape(-1)), device=device)
    entries = {k: v for k, v in groups.items() if k != "q"}
    entries["advantage"] = torch.as_tensor(adv.reshape(-1), dtype=torch.float32, device=device)
    if len(keep_idx):
        sub_buffer = append_fifo(sub_buffer, {k: v[keep_idx] for k, v in entries.items()}, capacity)
    return sub_buffer, {
        "sub/q_mean": float(group_q.mean()), "sub/q_group_std": float(group_q.std(1, ddof=1).mean()),
        "sub/kept_fraction": float(keep.mean()), "sub/filtered_fraction": 1.0 - float(keep.mean()),
        "sub/advantage_abs_mean": float(np.abs(adv[keep]).mean()) if keep.any() else 0.0,
        "sub/buffer_size": 0 if sub_buffer is None else int(sub_buffer["advantage"].shape[0]),
    }  # fmt: skip


def probe_groups(model, critic, offline_flat: dict, args: Args, rng, device) -> dict:
    """Row 0's sub/* statistics: lines 6-7 on groups the pretrained critic scores at as many offline points as an
    iteration scores (n_traj_sample x n_score_points)."""
    n_points = args.n_traj_sample * args.n_score_points
    probe = offline_flat["rows"][rng.integers(len(offline_flat["rows"]), size=n_points)]
    windows = gather_windows(offline_flat, probe, args.c_online, device)
    q = q_scored_groups(model, critic, windows, args.group_size, args.q_score)["q"]
    _, keep = group_advantages(q, args.delta_r)
    return {"sub/kept_fraction": float(keep.mean()), "sub/q_mean": float(q.mean()),
            "sub/q_group_std": float(q.std(1, ddof=1).mean())}  # fmt: skip


# ALGO LOGIC: line 10, the GRPO policy updates (Eq. grpo_advantage; one step, so sequence ratio = token ratio)


def entry_policy(model, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """(mu, log_std) [B, act_dim] of the model on the buffer entries' windows."""
    return policy_on_windows(model, {k[2:]: v for k, v in batch.items() if k.startswith("w_")})


def clipped_objective(ratio, adv, clip_eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO's clipped surrogate min(w A, clip(w, 1-eps, 1+eps) A), averaged; and the clip fraction.

    One-step sub-trajectories: the sequence-level ratio of Eq. (grpo_advantage) is the ratio of
    the single action, ratio [B].
    """
    surrogate = torch.minimum(ratio * adv, ratio.clamp(1 - clip_eps, 1 + clip_eps) * adv)
    clipped = ((ratio - 1).abs() > clip_eps).float()
    return surrogate.mean(), clipped.mean()


def grpo_policy_step(model, ref_model, optimizer, kappa_optimizer, batch: dict, clip_eps: float, kl_beta: float,
                     target_entropy: float, grad_clip: float, where: str = "a policy update") -> dict:  # fmt: skip
    """One GRPO policy update on buffer entries (Eq. grpo_advantage with one-step sub-trajectories).

    loss = -surrogate + beta KL(pi || pi_ref) - kappa.detach() H; the policy's gradient-norm clip covers
    the optimizer's parameters only (not kappa). Then kappa's dual step: kappa grows while H < rho and
    shrinks while H > rho (loss kappa * (H - rho).detach()), and its gradient is cleared afterwards.
    """
    mu, log_std = entry_policy(model, batch)  # [B, act_dim]
    logp = tanh_gaussian_log_prob(mu, log_std, batch["actions"])  # [B]
    ratio = torch.exp((logp - batch["old_logp"]).clamp(-LOG_RATIO_BOUND, LOG_RATIO_BOUND))  # [B], bounded log w
    surrogate, clip_frac = clipped_objective(ratio, batch["advantage"], clip_eps)
    with torch.no_grad():
        mu_ref, log_std_ref = entry_policy(ref_model, batch)
    kl = tanh_gaussian_kl(mu, log_std, mu_ref, log_std_ref).mean()  # KL(pi || pi_ref)
    entropy = tanh_gaussian_entropy(mu, log_std).mean()
    kappa = model.temperature
    loss = -surrogate + kl_beta * kl - kappa.detach() * entropy
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_([p for g in optimizer.param_groups for p in g["params"]], grad_clip)
    check_finite(where, loss=loss, grad_norm=grad_norm)
    optimizer.step()
    entropy_dual_step(kappa, kappa_optimizer, entropy, target_entropy)
    return {"ratio_mean": ratio.mean().item(), "clip_frac": clip_frac.item(), "kl": kl.item(),
            "entropy": entropy.item(), "kappa": kappa.item(), "loss": loss.item(),
            "surrogate": surrogate.item()}  # fmt: skip


def policy_updates(nets: Nets, sub_buffer: Optional[dict], args: Args, target_entropy: float, rng, device,
                   iteration: int, done: int) -> tuple[dict, int]:  # fmt: skip
    """Line 10: n_updates steps, each on n_batch entries drawn uniformly without replacement from the buffer.

    pi_ref <- pi after every ref_update_every-th update of the run (paper section 2; ``done`` updates before these).
    Returns the train/* means and the run's update count.
    """
    nets.model.train()  # dropout is 0, so train() and eval() compute the same function
    upd: dict[str, list] = {}
    for _ in range(args.n_updates if sub_buffer is not None else 0):
        size = sub_buffer["advantage"].shape[0]
        idx = torch.as_tensor(rng.choice(size, size=min(args.n_batch, size), replace=False), device=device)
        batch = {k: v[idx] for k, v in sub_buffer.items()}
        out = grpo_policy_step(nets.model, nets.ref_model, nets.optimizer, nets.kappa_optimizer, batch, args.clip_eps,
                               args.kl_beta, target_entropy, args.grad_clip,
                               where=f"iteration {iteration}, update {done + 1}")  # fmt: skip
        done += 1
        if done % args.ref_update_every == 0:  # the slow reference
            nets.ref_model.load_state_dict(nets.model.state_dict())
        for key, val in out.items():
            upd.setdefault(key, []).append(val)
    return {f"train/{k}": float(np.mean(v)) for k, v in upd.items() if v}, done


def divergence_bounds(stats: dict, target_entropy: float) -> dict:
    """``check_diverged``'s (value, low, high) for one iteration's logged statistics (None: no update ran)."""
    act_dim = -target_entropy
    return {"train/kl": (stats.get("train/kl"), None, MAX_KL_PER_DIM * act_dim),
            "train/entropy": (stats.get("train/entropy"), MIN_ENTROPY_PER_DIM * act_dim, None),
            "train/ratio_mean": (stats.get("train/ratio_mean"), *RATIO_MEAN_BOUNDS)}  # fmt: skip


# ALGO LOGIC: evaluation after each iteration's updates (mean action at g_online, c_online)


def evaluate_policy(model, args: Args, spec, state_mean, state_std, device, where: str) -> dict:
    """The logged evaluation: eval_episodes with the mean action at (g_online, c_online) from seeds seed +
    EVAL_SEED_OFFSET, ..., through the rollouts' own ``run_episodes`` (common.evaluation.evaluate's protocol;
    tests/test_common_pieces.py holds the two equal)."""
    episodes, _ = run_episodes(model, args.env_id, args.eval_episodes, args.seed + EVAL_SEED_OFFSET, args.g_online,
                               args.c_online, state_mean, state_std, args.rtg_scale, device, deterministic=True,
                               bf16=args.bf16)  # fmt: skip
    returns = np.array([e["return"] for e in episodes])
    return score_metrics(returns, spec.normalized_score, where)


def protocol_metrics(model, args: Args, spec, state_mean, state_std, device, iteration: int) -> dict:
    """The study's protocol (common/evaluation.py), {} without its flags: the mean action at (protocol_context,
    protocol_rtg) and the sampled policy at (c_online, g_online), on the native evaluation's episode seeds."""
    stochastic = (args.c_online, args.g_online) if args.eval_stochastic else None
    return protocol_evaluations(model, args.env_id, spec.normalized_score, args.eval_episodes,
                                args.seed + EVAL_SEED_OFFSET, iteration, state_mean, state_std, args.rtg_scale, device,
                                args.protocol_context, args.protocol_rtg, stochastic, bf16=args.bf16)  # fmt: skip


def capture_video(model, args: Args, state_mean, state_std, device) -> None:
    """--capture-video: the first evaluation episode of the final policy, rendered offscreen, as videos/final.gif."""
    video = record_episode(model, args.env_id, os.path.join(args.run_dir, "videos", "final.gif"), args.g_online,
                           args.c_online, state_mean, state_std, args.rtg_scale, args.seed + EVAL_SEED_OFFSET,
                           device)  # fmt: skip
    print(f"video: {video['path']} (return {video['return']:.1f}, {video['length']} steps)")


if __name__ == "__main__":
    args = tyro.cli(Args)
    try:
        args = resolve(args)
        validate_args(args)
        prepare_run_dir(args, may_change=PROTOCOL_FLAGS, runtime=("rtg_scale",))  # refuses to lose a run
        spec = get_spec(args.env_id)
        if args.dataset_path is not None:
            check_dataset_file(args.dataset_path)  # before minutes of pretraining: a directory, a missing file
        if args.download:
            download_d4rl(args.env_id)  # before the pretraining's cache key, which names the data the pretraining finds
        ckpt_file = pretrained_checkpoint(args.env_id, args.seed, args.pretrain_flags, args.pretrained_path, args.cuda)
        pre_source = torch.load(ckpt_file, map_location="cpu", weights_only=False).get("dataset_source")
        # the offline data: the critic pretrains on it and its replay starts with it (docs/q_grpo_dt.md item 15)
        offline, offline_source = load_trajectories(args.env_id, offline_dataset_path(args.dataset_path, pre_source),
                                                    args.minari_download, args.generated_steps, args.seed)  # fmt: skip
    except (DatasetError, UserError) as e:
        sys.exit(f"error: {e}")

    # TRY NOT TO MODIFY: seeding, device, run directory
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    rng = np.random.default_rng(args.seed)
    run = Run(args)  # metrics.jsonl, checkpoint.pt and wandb in args.run_dir

    # ALGO LOGIC: the pretrained policy, pi_ref, the critic and TD3's targets, their optimizers
    model, pre = load_checkpoint(ckpt_file, device)
    if pre["dataset"] != args.env_id:
        sys.exit(f"error: checkpoint {ckpt_file} was pretrained on {pre['dataset']}, not {args.env_id}")
    if model.cfg.backbone != "dt":  # the critic's windows and RTG tokens are the DT's (grpo_dt.py takes a Reinformer)
        sys.exit(f"error: {ckpt_file} holds a {model.cfg.backbone} model; Q-guided GRPO-DT finetunes DTs only")
    if problem := check_protocol(args.protocol_context, args.protocol_rtg, model.cfg.max_length):
        sys.exit(f"error: {problem}")  # the model pretrained here: its K is known now
    state_mean = np.asarray(pre["state_mean"], dtype=np.float32)
    state_std = np.asarray(pre["state_std"], dtype=np.float32)
    args.rtg_scale = float(pre["rtg_scale"])
    nets = build_nets(model, args, device)
    target_entropy = -float(spec.act_dim)  # rho = -dim(A)
    print("resolved config:", json.dumps(asdict(args)))
    write_config(args)  # the resolved configuration, logged, with the script that runs it (a resume checks it)
    print(f"pretrained checkpoint: {ckpt_file} (dataset source: {pre.get('dataset_source')})")
    print(f"offline data for the critic: {offline_source}")
    if args.dataset_path is None and (named := named_dataset_file(pre_source)) and not os.path.isfile(named):
        # the same command reads other data where the pretraining's file is gone: say so (--dataset-path fixes it)
        print(f"note: the checkpoint was pretrained on {named}, which is not on this machine; the critic reads the "
              "data above instead (--dataset-path names the file)")  # fmt: skip

    # the critic's FIFO of transitions, in trajectories, seeded with the best offline ones (ODT+TD3's replay)
    records = offline_records(offline, state_mean, state_std, args.rtg_scale, spec.family)
    critic_replay = seed_critic_replay(records, args.critic_replay_size)
    seeded = list(critic_replay)  # what a checkpoint's critic replay names by index instead of holding (replay.py)
    offline_flat = flatten_records(records)  # the critic's pretraining data
    del offline, records
    replay: list[dict] = []  # FIFO of full online trajectories (the GRPO side's points)
    sub_buffer: Optional[dict] = None  # FIFO of one-step sub-trajectories
    env_steps, n_policy_updates, n_critic_updates = 0, 0, 0

    # TRY NOT TO MODIFY: resume (buffers, critic, targets, optimizers, RNG and counters included)
    start_iter, ck = run.start(rng, device)
    if ck is not None:
        load_nets(nets, ck, args)
        replay, sub_buffer = ck["replay"], ck["sub_buffer"]
        try:  # its offline trajectories come from this start's dataset
            critic_replay = replay_from_checkpoint(ck["critic_replay"], seeded)
        except UserError as e:
            sys.exit(f"error: {e}")
        env_steps, n_policy_updates, n_critic_updates = ck["env_steps"], ck["n_policy_updates"], ck["n_critic_updates"]

    if start_iter == 0:  # row 0: the pretrained policy's score, the critic pretrained on the offline data
        evaluation = evaluate_policy(model, args, spec, state_mean, state_std, device, "iteration 0")
        print(f"pretrained policy: normalized score {evaluation['eval/normalized_score']:.2f}, "
              f"return {evaluation['eval/return']:.1f}")  # fmt: skip
        # ALGO LOGIC: the critic learns the pretrained DT's Q on the offline data first (docs/q_grpo_dt.md item 15)
        t0 = time.time()
        critic_stats = pretrain_critic(nets, offline_flat, args, rng, device)
        n_critic_updates += args.critic_pretrain_steps
        critic_stats.update(probe_groups(model, nets.critic, offline_flat, args, rng, device))
        critic_stats["time/critic_pretrain"] = time.time() - t0
        print(f"critic pretrained on the offline data ({args.critic_pretrain_steps} steps, {time.time() - t0:.0f}s): "
              + "  ".join(f"{k} {v:.4f}" for k, v in critic_stats.items()))  # fmt: skip
        run.log({"iteration": 0, "env_steps": 0, **evaluation, **critic_stats,
                 **protocol_metrics(model, args, spec, state_mean, state_std, device, 0)})  # fmt: skip
    del offline_flat

    for iteration in range(start_iter + 1, args.iterations + 1):
        times, stats = {}, {}

        # ALGO LOGIC: Algorithm 1 line 2, full trajectories into the FIFO replay (no relabeling, no resets)
        t0 = time.time()
        seed = args.seed * ROLLOUT_SEED_STRIDE + iteration * args.n_full
        new_trajs, steps = run_episodes(model, args.env_id, args.n_full, seed, args.g_online, args.c_online,
                                        state_mean, state_std, args.rtg_scale, device, deterministic=False,
                                        bf16=args.bf16)  # fmt: skip
        replay = (replay + new_trajs)[-args.replay_size :]
        env_steps += steps  # the only environment interaction of an iteration
        times["full_rollouts"] = time.time() - t0

        # ALGO LOGIC: the TD3 critic on its replay: offline trajectories first, the online ones pushed after them
        t0 = time.time()
        online = [episode_record(e, spec.family) for e in new_trajs]
        critic_replay = (critic_replay + online)[-args.critic_replay_size :]
        stats.update(critic_updates(nets, critic_replay, args, rng, device, iteration, n_critic_updates))
        n_critic_updates += args.critic_steps
        times["critic"] = time.time() - t0

        # ALGO LOGIC: lines 3-8 with Q in place of resets: points, G scored actions each, advantages, buffer
        t0 = time.time()
        groups = scored_groups(model, nets.critic, replay, args, rng, device)
        sub_buffer, sub_stats = push_groups(sub_buffer, groups, args.delta_r, args.sub_buffer_size, device)
        stats.update(sub_stats)
        times["scoring"] = time.time() - t0

        # ALGO LOGIC: line 10, GRPO updates (Eq. grpo_advantage; one step, so sequence ratio = token ratio)
        t0 = time.time()
        upd, n_policy_updates = policy_updates(nets, sub_buffer, args, target_entropy, rng, device, iteration,
                                               n_policy_updates)  # fmt: skip
        stats.update(upd)
        times["updates"] = time.time() - t0
        check_finite(f"iteration {iteration}", policy=model, critic=nets.critic)
        check_diverged(f"iteration {iteration}", **divergence_bounds(stats, target_entropy))  # finite garbage

        # ALGO LOGIC: evaluation after the iteration's updates (mean action, g_online)
        t0 = time.time()
        evaluation = evaluate_policy(model, args, spec, state_mean, state_std, device, f"iteration {iteration}")
        times["eval"] = time.time() - t0
        # after the native evaluation: it logs the same values with the flags as without
        study = protocol_metrics(model, args, spec, state_mean, state_std, device, iteration)

        # TRY NOT TO MODIFY: logging and checkpoints
        row = {"iteration": iteration, "env_steps": env_steps, **evaluation,
               "rollout/full_return": float(np.mean([t["return"] for t in new_trajs])),
               "rollout/full_length": float(np.mean([t["length"] for t in new_trajs])),
               "rollout/env_steps": int(steps), **stats, **{f"time/{k}": v for k, v in times.items()},
               **study}  # fmt: skip
        run.log(row)
        print(
            f"iter {iteration}/{args.iterations}  score {evaluation['eval/normalized_score']:6.2f}  "
            f"return {evaluation['eval/return']:8.1f}  env_steps {env_steps}  "
            f"q_loss {stats.get('critic/q1_loss', float('nan')):.3f}  "
            f"Q {stats['sub/q_mean']:.2f}  kept {stats['sub/kept_fraction']:.2f}  "
            f"ratio {stats.get('train/ratio_mean', float('nan')):.3f}  clip {stats.get('train/clip_frac', 0):.2f}  "
            f"kl {stats.get('train/kl', 0):.4f}  H {stats.get('train/entropy', float('nan')):.2f}  "
            f"kappa {stats.get('train/kappa', float('nan')):.3f}  "
            f"time " + " ".join(f"{k} {v:.1f}s" for k, v in times.items())
        )
        if iteration % args.save_every == 0 or iteration == args.iterations:
            run.save(
                iteration, model, state_mean=state_mean, state_std=state_std, rtg_scale=args.rtg_scale,
                eval_rtg=args.g_online, eval_context=args.c_online, dataset=args.env_id,
                dataset_source=pre.get("dataset_source"), pretrained_from=ckpt_file, env_steps=env_steps,
                n_policy_updates=n_policy_updates, n_critic_updates=n_critic_updates, **nets_state(nets),
                replay=replay, sub_buffer=sub_buffer, critic_replay=replay_for_checkpoint(critic_replay, seeded),
            )  # fmt: skip
    print(f"checkpoint: {run.checkpoint}")
    if args.capture_video:
        capture_video(model, args, state_mean, state_std, device)
    run.finish()
