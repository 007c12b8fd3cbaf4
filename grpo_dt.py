"""GRPO-DT: online finetuning of a Decision Transformer with GRPO on reset sub-trajectories.

Algorithm 1 of "Online Finetuning Decision Transformers with Pure RL Gradients" (Luo & Zhu, section 3.2); the
functions below follow its lines. Each iteration:

  line 2     roll out N_full full trajectories with the stochastic policy at g_online into a FIFO replay of 32,
             no hindsight return relabeling (section 3.1);
  lines 3-5  sample 16 of them with p(tau) ~ |tau|, in each K reset points with p ~ softmax(action variance);
  line 6     restore G environments to each reset point (same state, context and RTG), roll out L_traj sampled
             then L_eval mean-action steps; the reward is the gamma-discounted sum;
  lines 7-8  group-normalised advantages (Eq. normalization), the Delta_r filter, a FIFO of 2048;
  line 10    updates with the sequence-level ratio (Eq. grpo_advantage), PPO clipping, -beta KL(pi || pi_ref) and
             an entropy bonus kappa * H whose dual step keeps H >= -dim(A).

The paper's ablations are flags (see Args); implementation details and their sources: docs/grpo_dt.md.

    python grpo_dt.py --env-id hopper-medium-v2                # paper settings, needs the D4RL file
    python grpo_dt.py --env-id hopper-random-v2                # offline: generated data, pretrains first
    python grpo_dt.py --env-id hopper-random-v2 --backbone reinformer   # on Reinformer (section "beyond DTs")

With ``--backbone reinformer`` the policy is Reinformer (common/model.py): at every step it first
predicts R_hat_t and conditions the action on it instead of g_online; the rollouts store the
R_hat values with the context, so the update's log-probs condition on what the policy saw.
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
import tyro

from common.checkpoint import check_diverged, check_finite, load_checkpoint
from common.datasets import download_d4rl
from common.envs import DatasetError, get_spec
from common.episodes import Episodes
from common.evaluation import PROTOCOL_FLAGS, check_protocol, protocol_evaluations, score_metrics
from common.model import (
    action_variance,
    build_optimizer,
    entropy_dual_step,
    fill_predicted_return,
    masked_mean,
    policy_on_windows,
    tanh_gaussian_entropy,
    tanh_gaussian_kl,
    tanh_gaussian_log_prob,
)
from common.presets import GRPO_DT, N_FULL
from common.pretrain_cache import pretrained_checkpoint
from common.runs import (
    Run,
    UserError,
    apply_learning_rate,
    check_args,
    check_checkpoint_file,
    prepare_run_dir,
    write_config,
)
from common.state import BatchEnv
from common.video import record_episode

PRESETS = GRPO_DT  # the paper's GRPO-DT table, one row per dataset name (common/presets.py)
EVAL_SEED_OFFSET = 10_000  # evaluation seeds are disjoint from the rollout seeds
# Reset seeds of seed s: its full rollouts reset from s * ROLLOUT_SEED_STRIDE + iteration * n_full, the full-trajectory
# ablation's group starts from s * ROLLOUT_SEED_STRIDE + FULL_TRAJECTORY_SEED_OFFSET + iteration * n_traj_sample: apart
# while iterations * n_full stays below the offset, and apart from seed s + 1's (the stride exceeds both ranges)
ROLLOUT_SEED_STRIDE = 1_000_003
FULL_TRAJECTORY_SEED_OFFSET = 500_000
# Bound on |log w| before exp: a sequence log-ratio sums L_traj x dim(A) terms and exp overflows float32 above
# 88.7 nats. Beyond +-20 only A < 0 with w > e^20 changes (A > 0 there is clipped already, w < e^-20 has a gradient
# below 2e-9 |A|): a constant -e^20 |A| with no gradient, as dual-clip PPO (Ye et al. 2020) treats such terms.
LOG_RATIO_BOUND = 20.0
# Divergence guard, per action dimension: a run can diverge without a NaN. Measured iteration means on hopper
# (docs/grpo_dt.md, "Divergence guard"): healthy runs KL <= 4.4e-5, entropy >= -0.27; at learning rate 1e3 KL 1.6e12
# to 2.5e16, entropy -1.8e6 to -4.3e8. The bounds (300, -60 for dim(A) 3) sit far from both.
MAX_KL_PER_DIM = 100.0  # nats of KL(pi || pi_ref): the means ~14 sigma apart within ref_update_every updates
# nats of entropy, 20x below rho = -dim(A): at log sigma's floor -5 it needs every pre-tanh mean beyond |u| ~ 9,
# where float32's tanh is +-1: the policy has saturated
MIN_ENTROPY_PER_DIM = -20.0


@dataclass
class Args:
    exp_name: str = "grpo_dt"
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
    """continue run_dir's run from its checkpoint (buffers included); with no checkpoint yet, start it there.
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
    download: bool = False
    """first fetch D4RL's file for --env-id into ~/.d4rl/datasets unless there (needs network); pretraining reads it"""
    iterations: int = 200
    """outer iterations T of Algorithm 1 (paper: unspecified; an argument)"""
    n_full: Optional[int] = None
    """full trajectories per iteration (preset: 1 MuJoCo/AntMaze, 5 Adroit)"""
    replay_size: int = 32
    """full-trajectory FIFO replay, in trajectories (paper: 32)"""
    n_traj_sample: int = 16
    """trajectories sampled from the replay per iteration, p proportional to length (paper: 16)"""
    n_reset_points: int = 4
    """reset points K per sampled trajectory (paper: 4)"""
    group_size: int = 8
    """group size G: environments restored to each reset point (paper: 8)"""
    sub_buffer_size: int = 2048
    """sub-trajectory FIFO buffer (paper: 2048)"""
    n_updates: int = 8
    """policy optimizer steps per iteration, each on n_batch sub-trajectories (paper, Experiments: '8 x 256')"""
    n_batch: Optional[int] = None
    """sub-trajectories per optimizer step, drawn uniformly from the buffer (preset)"""
    c_online: Optional[int] = None
    """context length of online rollouts and updates (preset)"""
    g_online: Optional[float] = None
    """initial RTG of online rollouts and evaluation, raw reward units (preset)"""
    l_traj: Optional[int] = None
    """sub-trajectory length L_traj, sampled actions, trained on (preset)"""
    l_eval: Optional[int] = None
    """extra mean-action steps L_eval that only score the sub-trajectory (preset)"""
    gamma: Optional[float] = None
    """discount of the sub-trajectory reward over L_traj + L_eval steps (preset)"""
    clip_eps: Optional[float] = None
    """PPO/GRPO clip epsilon (preset)"""
    delta_r: Optional[float] = None
    """drop sub-trajectories whose |r - group mean| <= delta_r (preset)"""
    learning_rate: Optional[float] = None
    """LAMB learning rate of the policy (preset)"""
    kappa_init: Optional[float] = None
    """initial entropy dual variable kappa (preset)"""
    kappa_lr: float = 1e-4
    """Adam learning rate of log kappa (ODT's temperature learning rate; paper: unspecified)"""
    kl_beta: float = 1e-3
    """KL coefficient beta (paper's common table)"""
    ref_update_every: int = 4
    """refresh pi_ref every this many policy updates (paper section 2)"""
    weight_decay: float = 1e-4
    """weight decay (paper's common table)"""
    grad_clip: float = 0.5
    """gradient-norm clip (paper's common table)"""
    eval_episodes: int = 10
    """evaluation episodes after each iteration (mean action, g_online)"""
    protocol_context: Optional[int] = None
    """with --protocol-rtg: a second mean-action evaluation at this context (at most the model's K), on the same
    episodes, at iteration 0 too: the study's common protocol (eval/protocol_*). Default off"""
    protocol_rtg: Optional[float] = None
    """target return of the --protocol-context evaluation, raw reward units"""
    eval_stochastic: bool = False
    """also score the policy as its rollouts act (sampled at c_online, g_online): eval/stochastic_score, _entropy"""
    num_workers: int = 0
    """worker processes for the sub-trajectory environments (0: all in this process)"""
    bf16: bool = False
    """bf16 autocast for rollout forwards (the stored old log-probs always come from the update's fp32 forward)"""
    capture_video: bool = False
    """if toggled, an evaluation episode as a GIF in run_dir/videos: pretrained, best (at each new best), final"""

    # Ablations (paper Figs. hindsight-relabel and ablation); defaults are the paper's choices
    hindsight_relabel: bool = False
    """ablation: relabel RTG tokens with the achieved return (rolls each sub-trajectory to the episode end)"""
    full_trajectory: bool = False
    """ablation: groups of G full trajectories from one initial state instead of sub-trajectories"""
    inconsistent_states: bool = False
    """ablation: every member of a group starts from a different reset point"""
    ratio: Literal["sequence", "token", "geometric"] = "sequence"
    """importance ratio: sequence (paper), token (standard GRPO), geometric (GSPO's geometric mean)"""
    reset_sampling: Literal["active", "uniform"] = "active"
    """reset points: active (softmax of action variance, paper) or uniform"""
    dual_clip: Optional[float] = None
    """not the paper's: bound A < 0 terms below by dual_clip * A (dual-clip PPO, e.g. 3); see docs/grpo_dt.md"""

    # Backbone (paper section "Online finetuning beyond DTs", Fig. additional (a))
    backbone: Literal["dt", "reinformer"] = "dt"
    """the pretrained model: the DT, or Reinformer (pretrained here with --backbone, or the checkpoint's)"""
    reinformer_return_grad: bool = False
    """Reinformer: recompute R_hat_t in the update so the RL gradient reaches the return head (default: detached)"""

    # filled at runtime
    rtg_scale: float = 0.0
    """RTG scale, read from the checkpoint"""


def resolve(args: Args) -> Args:
    """Fill every preset field the user left unset (the result is printed and logged)."""
    spec = get_spec(args.env_id)
    for key, value in PRESETS[args.env_id].items():
        if key != "c_offline" and getattr(args, key) is None:
            setattr(args, key, value)
    if args.n_full is None:
        args.n_full = N_FULL[spec.domain]
    if args.run_dir is None:
        args.run_dir = os.path.join("runs", f"{args.env_id}__{args.exp_name}__{args.seed}")
    return args


def validate_args(args: Args) -> None:
    """Reject nonsense values once presets are resolved, before any work: one line each (UserError)."""
    check_args(
        args,
        positive=("iterations", "save_every", "n_full", "replay_size", "n_traj_sample", "n_reset_points",
                  "sub_buffer_size", "n_updates", "n_batch", "c_online", "l_traj", "learning_rate", "kappa_init",
                  "kappa_lr", "ref_update_every", "grad_clip", "eval_episodes"),
        non_negative=("l_eval", "delta_r", "kl_beta", "weight_decay", "num_workers"),
        unit_open=("clip_eps",),
        unit_half_open=("gamma",),
        group=("group_size",),
    )  # fmt: skip
    n_sub = args.n_traj_sample * args.n_reset_points * args.group_size  # the sub-trajectory environments
    if args.num_workers > n_sub:
        raise UserError(f"--num-workers {args.num_workers} is more than the {n_sub} environments it splits "
                        "(--n-traj-sample x --n-reset-points x --group-size)")  # fmt: skip
    if args.backbone == "reinformer" and args.hindsight_relabel:
        raise UserError("--hindsight-relabel cannot be used with --backbone reinformer (it predicts its RTG)")
    if args.reinformer_return_grad and args.backbone != "reinformer":
        raise UserError("--reinformer-return-grad needs --backbone reinformer")
    context = None  # the model's K, known here with --pretrained-path (else checked once the pretraining is done)
    if args.pretrained_path is not None:
        ckpt = check_checkpoint_file(args.pretrained_path, args=args, from_checkpoint=("rtg_scale",))
        context = ckpt["model_config"]["max_length"]
    if problem := check_protocol(args.protocol_context, args.protocol_rtg, context):
        raise UserError(problem)


# ALGO LOGIC: the pieces of Algorithm 1, in its order, as plain functions
# ---- Algorithm 1 line 2: full trajectories with the current policy (rollout steps every kind of episode)
def discounted_sum(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """sum_t gamma^t r_t along the last axis (rewards after an episode ended are 0)."""
    return (rewards * gamma ** np.arange(rewards.shape[-1])).sum(-1)


def rollout(model, eps: Episodes, n_steps, n_sampled, gamma, bf16=False, record_snapshots=False, until_done=False):
    """Step the episodes of ``eps`` (their windows hold each context) together: n_sampled sampled, then mean steps.

    One batched forward per step for the environments still alive; n_steps steps, or until every episode has ended
    with ``until_done``. Returns the records of the sampled steps (windows, actions, log-probs, step mask, raw RTG
    tokens, obs; snapshots with ``record_snapshots``), the discounted reward [n] of the first n_steps steps, the
    return [n], the raw RTG after the last step [n] and the env steps.
    """
    n = eps.n
    rec = {"windows": [], "actions": [], "logp": [], "step_mask": [], "rtg": [], "snapshots": [], "obs": []}
    rewards, env_steps, t = [], 0, 0
    while eps.alive.any() and (until_done or t < n_steps):
        alive = np.flatnonzero(eps.alive)
        sampled = t < n_sampled
        if sampled:
            rec["step_mask"].append(eps.alive.copy())
            rec["rtg"].append(eps.rtg.copy())
            rec["obs"].append(eps.obs.copy())
            if record_snapshots:  # {environment index: snapshot} of the state before this step's action
                rec["snapshots"].append(dict(zip(alive.tolist(), eps.envs.snapshots(alive))))
        # forward only the environments still alive (early in training most Hopper groups fall)
        alive_action, alive_logp, _, _ = eps.window.act(model, deterministic=not sampled, amp=bf16, rows=alive)
        if sampled:  # read after act: a Reinformer's act wrote the R_hat_t it conditioned on into the window
            rec["windows"].append(eps.window.get_rows(np.arange(n)))
        action = np.zeros((n, eps.envs.act_dim), dtype=np.float32)
        action[alive] = alive_action.cpu().numpy()
        if sampled:
            logp = np.zeros(n, dtype=np.float32)
            logp[alive] = alive_logp.cpu().numpy()
            rec["actions"].append(action)
            rec["logp"].append(logp)
        was_alive = eps.alive.copy()
        _, _, reward, _, _ = eps.step(action)  # the RTG drops by the reward, the windows of the live rows roll
        rewards.append(np.where(was_alive, reward, 0.0))
        env_steps += len(alive)
        t += 1
    rewards = np.stack(rewards, axis=1) if rewards else np.zeros((n, 0))
    # the score covers the first n_steps steps even when the rollout went on (hindsight ablation)
    rec["discounted"] = discounted_sum(rewards[:, :n_steps] if n_steps else rewards, gamma)
    rec["return"] = rewards.sum(1)
    rec["final_rtg"] = eps.rtg.copy()
    rec["env_steps"] = env_steps
    return rec


def collect_full_trajectories(model, env_id, n, seed, g_online, context, state_mean, state_std, rtg_scale, device,
                              bf16=False) -> tuple[list[dict], int]:  # fmt: skip
    """Algorithm 1 line 2: n full trajectories with the current stochastic policy at g_online.

    Each keeps, per step, what a reset needs: the environment snapshot, the context window the policy saw, the raw
    RTG token used (g_online minus rewards so far) and the action.
    """
    eps = Episodes(env_id, n, context, g_online, state_mean, state_std, rtg_scale, device, seed)
    rec = rollout(model, eps, 0, 10**9, 1.0, bf16, record_snapshots=True, until_done=True)
    eps.close()
    trajectories = []
    for i in range(n):
        steps = [t for t, m in enumerate(rec["step_mask"]) if m[i]]
        trajectories.append(
            {
                "windows": {k: np.stack([rec["windows"][t][k][i] for t in steps]) for k in rec["windows"][0]},
                "snapshots": [rec["snapshots"][t][i] for t in steps],
                "rtg": np.array([rec["rtg"][t][i] for t in steps]),
                "actions": np.stack([rec["actions"][t][i] for t in steps]),
                "obs": np.stack([rec["obs"][t][i] for t in steps]),
                "return": float(rec["return"][i]),
                "length": len(steps),
            }
        )
    return trajectories, rec["env_steps"]


# ---- Algorithm 1 lines 3-5: trajectories from the replay, reset points in each (active sampling)
def active_sampling_probs(variance: np.ndarray) -> np.ndarray:
    """Section 3.2: p_h = softmax_h(sigma_h^2), sigma_h^2 the mean over action dims of the variance [T, act_dim]."""
    score = variance.mean(axis=1)
    z = np.exp(score - score.max())  # softmax, shifted for stability
    return z / z.sum()


@torch.no_grad()
def choose_reset_points(model, replay, n_traj, k, rng, mode, device) -> list[tuple[int, int]]:
    """Algorithm 1 lines 3-5: trajectories with p proportional to length, then K reset steps in each.

    Reset steps are drawn i.i.d. from p_h = softmax(sigma_h^2) under the current policy (active sampling), or
    uniformly. Returns (trajectory index, step) pairs, K consecutive per trajectory.
    """
    lengths = np.array([tr["length"] for tr in replay], dtype=np.float64)
    picked = rng.choice(len(replay), size=n_traj, replace=True, p=lengths / lengths.sum())
    points, probs = [], {}  # p_h per trajectory: one forward per distinct trajectory (picks repeat: with replacement)
    for j in picked:
        tr = replay[j]
        if j not in probs and mode == "active":
            windows = {key: torch.as_tensor(v, device=device) for key, v in tr["windows"].items()}
            _, log_std = policy_on_windows(model, windows)
            probs[j] = active_sampling_probs(action_variance(log_std).cpu().numpy())
        elif j not in probs:
            probs[j] = np.full(tr["length"], 1.0 / tr["length"])
        points += [(int(j), int(h)) for h in rng.choice(tr["length"], size=k, replace=True, p=probs[j])]
    return points


# ---- Algorithm 1 line 6: G sub-trajectories from each reset point, scored over L_traj + L_eval steps
def generate_groups(model, envs, points, replay, args, state_mean, state_std, device):
    """Algorithm 1 line 6: G sub-trajectories from each reset point, scored over L_traj + L_eval steps.

    Every member of a group is restored to the same snapshot with the same context window and RTG (the paper's
    state consistency); with ``inconsistent_states`` each member gets its own point. Returns the records of
    ``rollout`` (one row per environment of ``envs``) and the env steps used.
    """
    G = args.group_size
    if args.inconsistent_states:
        member_points = points  # already one point per environment
    else:
        member_points = [p for p in points for _ in range(G)]  # [n_groups * G], group-major
    n = len(member_points)
    eps = Episodes(args.env_id, n, args.c_online, 0.0, state_mean, state_std, args.rtg_scale, device, envs=envs)
    eps.obs = envs.restore(np.arange(n), [replay[j]["snapshots"][h] for j, h in member_points])
    rows = [{k: v[h] for k, v in replay[j]["windows"].items()} for j, h in member_points]
    eps.window.set_rows(np.arange(n), {k: np.stack([r[k] for r in rows]) for k in rows[0]})
    eps.rtg = np.array([replay[j]["rtg"][h] for j, h in member_points], dtype=np.float64)
    rec = rollout(model, eps, args.l_traj + args.l_eval, args.l_traj, args.gamma, args.bf16,
                  until_done=args.hindsight_relabel)  # fmt: skip
    return rec, rec["env_steps"]


def records_to_entries(rec, device, length: Optional[int] = None) -> dict:
    """Per-step rollout records -> one buffer entry per environment: windows [n, L, c, ...] etc.

    With ``length``, entries are padded to L = length steps (zeros, step mask False): a rollout stops early when
    every environment has finished, and buffer entries must share one length.
    """

    def stack(per_step: list) -> torch.Tensor:  # L arrays [n, ...] -> [n, length, ...]
        x = np.stack(per_step, axis=1)
        if length is not None and x.shape[1] < length:
            x = np.concatenate([x, np.zeros((x.shape[0], length - x.shape[1], *x.shape[2:]), x.dtype)], axis=1)
        return torch.as_tensor(x, device=device)

    windows = {k: stack([w[k] for w in rec["windows"]]) for k in rec["windows"][0]}
    return {
        **{f"w_{k}": v for k, v in windows.items()},  # [n, L, c, ...] the context at each step
        "actions": stack(rec["actions"]),  # [n, L, act_dim]
        "rollout_logp": stack(rec["logp"]),  # [n, L] log-probs of the rollout's own forward (diagnostic only)
        "step_mask": stack(rec["step_mask"]),  # [n, L]
    }


def hindsight_relabel(window_rtg: torch.Tensor, final_rtg: np.ndarray, rtg_scale: float) -> torch.Tensor:
    """Ablation (section 3.1): replace every RTG token by the return actually achieved from that step.

    A token is (g_online - rewards received so far) * scale, so the achieved return-to-go at step t is token_t -
    the token after the episode's end. window_rtg [n, L, c, 1] (scaled), final_rtg [n] (raw).
    """
    shift = torch.as_tensor(final_rtg * rtg_scale, dtype=window_rtg.dtype, device=window_rtg.device)
    return window_rtg - shift.view(-1, *([1] * (window_rtg.dim() - 1)))


def sub_trajectory_groups(model, envs, replay, rng, args, state_mean, state_std, device):
    """Algorithm 1 lines 3-6: reset points from the replay, G sub-trajectories from each, as buffer entries.

    Ablations: ``inconsistent_states`` gives every member its own reset point; ``hindsight_relabel`` (Fig.
    hindsight-relabel) makes every RTG token the achieved return-to-go, so pi_old(a | s, g_actual) is stored:
    the mismatch of section 3.1. Returns (group rewards [n_groups, G], entries [n, L_traj, ...], env steps,
    entries per member: 1).
    """
    k_points = args.n_reset_points * (args.group_size if args.inconsistent_states else 1)
    points = choose_reset_points(model, replay, args.n_traj_sample, k_points, rng, args.reset_sampling, device)
    if args.inconsistent_states:
        rng.shuffle(points)  # groups of G members from different reset points
    rec, steps = generate_groups(model, envs, points, replay, args, state_mean, state_std, device)
    entries = records_to_entries(rec, device, length=args.l_traj)
    if args.hindsight_relabel:
        entries["w_rtg"] = hindsight_relabel(entries["w_rtg"], rec["final_rtg"], args.rtg_scale)
    return rec["discounted"].reshape(-1, args.group_size), entries, steps, 1


def full_trajectory_groups(model, args, iteration, state_mean, state_std, device):
    """Ablation (Fig. ablation a) in place of lines 3-6: groups of G whole episodes from one initial state.

    The episode's return is every step's reward; each episode is cut into L_traj chunks that share its advantage,
    so only the credit assignment differs from GRPO-DT. The n_traj_sample initial states come from reset seeds
    apart from the full rollouts' (FULL_TRAJECTORY_SEED_OFFSET). Returns (group rewards [n_traj_sample, G],
    entries [n * n_chunks, L_traj, ...], env steps, entries per member: n_chunks, member i's rows i * n_chunks...).
    """
    probe = BatchEnv(args.env_id, args.n_traj_sample)
    probe.reset(args.seed * ROLLOUT_SEED_STRIDE + FULL_TRAJECTORY_SEED_OFFSET + iteration * args.n_traj_sample)
    starts = [snap for snap in probe.snapshots() for _ in range(args.group_size)]
    probe.close()
    n = len(starts)
    eps = Episodes(args.env_id, n, args.c_online, args.g_online, state_mean, state_std, args.rtg_scale, device)
    eps.obs = eps.envs.restore(np.arange(n), starts)
    eps.window.start(np.arange(n), eps.normalize(eps.obs), eps.rtg * args.rtg_scale)
    rec = rollout(model, eps, 0, 10**9, 1.0, args.bf16, until_done=True)
    eps.close()
    n_chunks = -(-len(rec["windows"]) // args.l_traj)  # ceil(T / L_traj)
    whole = records_to_entries(rec, device, length=n_chunks * args.l_traj)  # padded to whole chunks
    chunks = {k: v.reshape(v.shape[0] * n_chunks, args.l_traj, *v.shape[2:]) for k, v in whole.items()}
    return rec["return"].reshape(-1, args.group_size), chunks, rec["env_steps"], n_chunks


# ---- Algorithm 1 line 7: group-normalised advantages (Eq. normalization) and the Delta_r filter
def group_advantages(rewards: np.ndarray, delta_r: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (normalization): A = (r - group mean) / group std with the unbiased std (as common GRPO code), per group.

    rewards [n_groups, G] -> (advantages, keep), both [n_groups, G]. A member is kept when |r - mean| > delta_r
    (appendix: "discard those whose raw rewards are within an additive margin Delta_r of the group-average
    reward"); a group with zero spread gets A = 0 (no NaN) and, since |r - mean| = 0 <= delta_r, is dropped whole.
    """
    mean = rewards.mean(axis=1, keepdims=True)
    std = rewards.std(axis=1, ddof=1, keepdims=True)
    centred = rewards - mean
    adv = np.divide(centred, std, out=np.zeros_like(centred), where=std > 0)
    keep = np.abs(centred) > delta_r
    return adv, keep


# ---- Algorithm 1 line 8: the sub-trajectory FIFO, each entry with its pi_old
@torch.no_grad()
def store_old_log_probs(model, entries: dict) -> float:
    """log pi_old of the stored sub-trajectories [n, L] as entries["old_logp"], by the update's own function.

    The update recomputes ``step_log_probs`` on the stored windows and actions, so pi_old must be that function of
    those inputs, or the ratio is not 1 before any update: the rollout's pre-tanh sample log-prob and a float32
    action's atanh differ by many nats once |mu| > ~6, which NLL pretraining on actions at +-1 reaches
    (docs/grpo_dt.md, detail 11). Drops entries["rollout_logp"]; returns the largest |rollout - stored log-prob|
    over valid steps (diag/rollout_logp_mismatch).
    """
    entries["old_logp"] = step_log_probs(model, entries)[0]
    rollout_logp = entries.pop("rollout_logp", None)
    m = entries["step_mask"]
    if rollout_logp is None or not bool(m.any()):
        return 0.0
    return float((rollout_logp[m] - entries["old_logp"][m]).abs().max())


def append_fifo(buffer: Optional[dict], new: dict, capacity: int) -> dict:
    """FIFO of dict-of-tensors: append rows, keep the newest ``capacity``."""
    if buffer is None:
        return {k: v[-capacity:] for k, v in new.items()}
    return {k: torch.cat([buffer[k], new[k]])[-capacity:] for k in buffer}


def update_sub_buffer(model, sub_buffer, entries, group_rewards, rows_per_member, iteration, args):
    """Algorithm 1 lines 7-8: pi_old, advantages and the Delta_r filter, then the kept entries into the FIFO.

    ``rows_per_member`` entries belong to each group member (all share its advantage); entries without a valid
    step are dropped too. Returns (the buffer, the iteration's sub/* statistics).
    """
    device = entries["step_mask"].device
    logp_mismatch = store_old_log_probs(model, entries)  # pi_old by the update's own function
    entries["born"] = torch.full((entries["step_mask"].shape[0],), iteration, dtype=torch.long, device=device)
    adv, keep = group_advantages(group_rewards, args.delta_r)  # [n_groups, G]
    adv_rows, keep_rows = np.repeat(adv.reshape(-1), rows_per_member), np.repeat(keep.reshape(-1), rows_per_member)
    has_step = entries["step_mask"].any(1).cpu().numpy()
    keep_idx = torch.as_tensor(np.flatnonzero(keep_rows & has_step), device=device)
    entries["advantage"] = torch.as_tensor(adv_rows, dtype=torch.float32, device=device)
    if len(keep_idx):
        sub_buffer = append_fifo(sub_buffer, {k: v[keep_idx] for k, v in entries.items()}, args.sub_buffer_size)
    return sub_buffer, {
        "sub/reward_mean": float(group_rewards.mean()), "sub/reward_group_std": float(group_rewards.std(1).mean()),
        "sub/kept_fraction": float(keep.mean()), "sub/filtered_fraction": 1.0 - float(keep.mean()),
        "sub/advantage_abs_mean": float(np.abs(adv[keep]).mean()) if keep.any() else 0.0,
        "sub/buffer_size": 0 if sub_buffer is None else int(sub_buffer["advantage"].shape[0]),
        "diag/rollout_logp_mismatch": logp_mismatch,
    }  # fmt: skip


# ---- Algorithm 1 line 10: policy updates with the sequence-level ratio (Eq. grpo_advantage), KL and kappa
def step_log_probs(model, entries: dict, return_grad: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """log pi(a_t | context_t) [B, L] for stored sub-trajectories, with the policy's (mu, log_std) [B, L, act_dim].

    A Reinformer's stored windows hold the R_hat values it conditioned on: data, by default (the policy gradient
    trains the action path only). With ``return_grad`` the newest R_hat_t is predicted again in the graph, so the
    gradient reaches the return head too (equal to the stored value before an update: the ratio still starts at 1).
    """
    B, L = entries["step_mask"].shape
    windows = {k[2:]: v.flatten(0, 1) for k, v in entries.items() if k.startswith("w_")}  # [B*L, c, ...]
    if return_grad:
        mask = None if bool(windows["mask"].all()) else windows["mask"]
        windows["rtg"] = fill_predicted_return(model, windows["states"], windows["actions"], windows["rtg"],
                                               windows["timesteps"], mask)  # fmt: skip
    mu, log_std = policy_on_windows(model, windows)
    mu, log_std = mu.view(B, L, -1), log_std.view(B, L, -1)
    return tanh_gaussian_log_prob(mu, log_std, entries["actions"]), mu, log_std


def log_importance_ratio(logp_new, logp_old, step_mask, kind: str) -> torch.Tensor:
    """log w of ``importance_ratio``, bounded to [-LOG_RATIO_BOUND, LOG_RATIO_BOUND]: [B] or [B, L]."""
    m = step_mask.to(logp_new.dtype)
    diff = (logp_new - logp_old) * m
    if kind == "sequence":
        log_w = diff.sum(-1)
    elif kind == "geometric":
        log_w = diff.sum(-1) / m.sum(-1).clamp(min=1.0)
    elif kind == "token":
        log_w = diff
    else:
        raise ValueError(f"unknown ratio kind {kind}")
    return log_w.clamp(-LOG_RATIO_BOUND, LOG_RATIO_BOUND)


def importance_ratio(logp_new, logp_old, step_mask, kind: str) -> torch.Tensor:
    """The importance ratio of each sub-trajectory, from per-step log-probs [B, L] and mask [B, L].

    sequence  (Eq. grpo_advantage): exp(sum_t log pi - sum_t log pi_old)             -> [B]
    geometric (GSPO's geometric mean): exp(mean_t (log pi - log pi_old))              -> [B]
    token     (standard GRPO, Eq. originegrpoadv): exp(log pi_t - log pi_old_t)       -> [B, L]
    The log-ratio is clamped to +-LOG_RATIO_BOUND before exp, so no ratio is inf or 0 (see the constant).
    """
    return torch.exp(log_importance_ratio(logp_new, logp_old, step_mask, kind))


def clipped_objective(ratio, adv, clip_eps: float, step_mask, dual_clip: Optional[float] = None):
    """PPO's clipped surrogate min(w A, clip(w, 1-eps, 1+eps) A), averaged; and the clip fraction.

    A sequence-level ratio [B] is one term per sub-trajectory; a token-level one [B, L] is averaged over each
    sub-trajectory's valid steps, then over the batch (Eq. originegrpoadv). With ``dual_clip`` c (not the paper's:
    dual-clip PPO, Ye et al. 2020) a term with A < 0 is bounded below by c A, so an entry whose ratio grew past c
    (a stale FIFO entry, typically) adds no gradient instead of one of size w |A|.
    """
    a = adv if ratio.dim() == 1 else adv[:, None]
    surrogate = torch.minimum(ratio * a, ratio.clamp(1 - clip_eps, 1 + clip_eps) * a)
    if dual_clip is not None:
        surrogate = torch.where(a < 0, torch.maximum(surrogate, dual_clip * a), surrogate)
    if ratio.dim() == 1:
        clipped = ((ratio - 1).abs() > clip_eps).float()
        return surrogate.mean(), clipped.mean()
    m = step_mask.to(ratio.dtype)
    per_traj = (surrogate * m).sum(-1) / m.sum(-1).clamp(min=1.0)
    clipped = (((ratio - 1).abs() > clip_eps).float() * m).sum() / m.sum()
    return per_traj.mean(), clipped


def grpo_update_step(model, ref_model, optimizer, kappa_optimizer, batch: dict, args: Args, target_entropy: float,
                     iteration: Optional[int] = None, where: str = "an update") -> dict:  # fmt: skip
    """Algorithm 1 line 10, one optimizer step on a batch of stored sub-trajectories; returns its statistics.

    loss = -surrogate + beta KL(pi || pi_ref) - kappa H: the ratio of kind args.ratio (Eq. grpo_advantage:
    "sequence"), PPO clipping at clip_eps, H the mean entropy over the sub-trajectory steps, kappa detached; the
    gradient norm is clipped over the policy's own parameters (not kappa). Then the dual step (ODT's temperature
    loss): log kappa descends kappa (H - rho), so kappa grows while H < rho; its gradient is cleared afterwards.
    With ``iteration`` and the batch's "born", entries from earlier iterations (stale) are reported apart.
    """
    step_mask = batch["step_mask"]  # [B, L]
    m = step_mask.float()
    logp, mu, log_std = step_log_probs(model, batch, args.reinformer_return_grad)  # [B, L], [B, L, act_dim] x 2
    log_w = log_importance_ratio(logp, batch["old_logp"], step_mask, args.ratio)  # [B] or [B, L]
    ratio = torch.exp(log_w)
    surrogate, clip_frac = clipped_objective(ratio, batch["advantage"], args.clip_eps, step_mask, args.dual_clip)
    with torch.no_grad():
        _, mu_ref, log_std_ref = step_log_probs(ref_model, batch, args.reinformer_return_grad)
    kl = masked_mean(tanh_gaussian_kl(mu, log_std, mu_ref, log_std_ref), m)  # KL(pi || pi_ref)
    entropy = masked_mean(tanh_gaussian_entropy(mu, log_std), m)  # H: mean over the sub-trajectory steps
    kappa = model.temperature
    loss = -surrogate + args.kl_beta * kl - kappa.detach() * entropy
    # diagnostics: d surrogate / d log_std and d (kappa H) / d log_std per valid step and action dim
    # (> 0: ascending that term widens the policy)
    (d_log_std,) = torch.autograd.grad(surrogate, log_std, retain_graph=True)
    (d_log_std_entropy,) = torch.autograd.grad(kappa.detach() * entropy, log_std, retain_graph=True)

    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    policy_params = [p for group in optimizer.param_groups for p in group["params"]]  # kappa is not among them
    grad_norm = torch.nn.utils.clip_grad_norm_(policy_params, args.grad_clip)
    check_finite(where, loss=loss, grad_norm=grad_norm)  # before the step: a NaN never reaches the weights
    optimizer.step()
    entropy_dual_step(kappa, kappa_optimizer, entropy, target_entropy)  # dual step on kappa (section 3.2, ODT)

    with torch.no_grad():
        seq_log_w = log_importance_ratio(logp, batch["old_logp"], step_mask, "sequence")  # [B]
        token_log_w = (logp - batch["old_logp"])[step_mask]  # the L_traj x 1 per-step terms of seq_log_w
        n_terms = mu.shape[-1] * m.sum().clamp(min=1.0)  # valid steps x dim(A)
        stats = {
            "loss": loss, "surrogate": surrogate, "kl": kl, "kl_term": args.kl_beta * kl, "entropy": entropy,
            "kappa": kappa, "kappa_entropy_term": kappa * entropy, "clip_frac": clip_frac, "grad_norm": grad_norm,
            "ratio_mean": ratio[step_mask].mean() if ratio.dim() == 2 else ratio.mean(),
            "log_ratio_seq_std": seq_log_w.std(correction=0), "log_ratio_seq_abs_max": seq_log_w.abs().max(),
            "log_ratio_token_std": token_log_w.std(correction=0) if token_log_w.numel() else torch.zeros(()),
            "surrogate_dlogstd": (d_log_std * m[..., None]).sum() / n_terms,
            "kappa_entropy_dlogstd": (d_log_std_entropy * m[..., None]).sum() / n_terms,
            "log_std_mean": (log_std * m[..., None]).sum() / n_terms,
        }  # fmt: skip
        # PPO's min does not clip A < 0 with w > 1 + eps: those terms keep a gradient of size w |A|
        adv, w = batch["advantage"], seq_log_w.exp()
        neg_high = (adv < 0) & (w > 1 + args.clip_eps)
        active = ~(((adv > 0) & (w > 1 + args.clip_eps)) | ((adv < 0) & (w < 1 - args.clip_eps)))  # unclipped
        weight = w * adv.abs() * active
        stats["neg_unclipped_frac"] = neg_high.float().mean()
        stats["neg_unclipped_weight_share"] = (weight * neg_high).sum() / weight.sum().clamp(min=1e-12)
        if iteration is not None and "born" in batch:
            stale = batch["born"] < iteration
            for name, sel in (("stale", stale), ("fresh", ~stale)):
                if bool(sel.any()):
                    stats[f"{name}_log_ratio_abs_mean"] = seq_log_w[sel].abs().mean()
                    stats[f"{name}_clip_frac"] = ((seq_log_w[sel].exp() - 1).abs() > args.clip_eps).float().mean()
            stats["stale_fraction"] = stale.float().mean()
    return {k: float(v.detach()) for k, v in stats.items()}


def policy_updates(model, ref_model, optimizer, kappa_optimizer, sub_buffer, rng, args, target_entropy, iteration,
                   n_done: int) -> tuple[dict, int]:  # fmt: skip
    """Algorithm 1 line 10: n_updates steps, each on n_batch entries drawn uniformly without replacement.

    pi_ref becomes the policy every ref_update_every updates (paper section 2), counted over the run (``n_done``
    so far). Returns (the iteration's means as train/*, diag/first_* of its first step, the updates done).
    """
    model.train()  # dropout is 0, so train() and eval() compute the same function
    upd: dict[str, list] = {}
    stats = {}
    for update in range(args.n_updates if sub_buffer is not None else 0):
        size = sub_buffer["advantage"].shape[0]
        idx = torch.as_tensor(rng.choice(size, size=min(args.n_batch, size), replace=False),
                              device=sub_buffer["advantage"].device)  # fmt: skip
        batch = {k: v[idx] for k, v in sub_buffer.items()}
        out = grpo_update_step(model, ref_model, optimizer, kappa_optimizer, batch, args, target_entropy, iteration,
                               where=f"iteration {iteration}, update {n_done + 1}")  # fmt: skip
        n_done += 1
        if n_done % args.ref_update_every == 0:
            ref_model.load_state_dict(model.state_dict())
        for key, val in out.items():
            upd.setdefault(key, []).append(val)
        if update == 0:  # the first step sees the buffer as the rollouts left it
            stats.update({f"diag/first_{k}": out[k] for k in ("log_ratio_seq_abs_max", "clip_frac") if k in out})
    stats.update({f"train/{k}": float(np.mean(v)) for k, v in upd.items()})
    return stats, n_done


def divergence_bounds(stats: dict, target_entropy: float) -> dict:
    """``check_diverged``'s (value, low, high) for one iteration's logged statistics (None: no update ran)."""
    act_dim = -target_entropy
    return {"train/kl": (stats.get("train/kl"), None, MAX_KL_PER_DIM * act_dim),
            "train/entropy": (stats.get("train/entropy"), MIN_ENTROPY_PER_DIM * act_dim, None)}  # fmt: skip


# ---- Evaluation: the mean action at g_online
@torch.no_grad()
def evaluate(model, env_id, n_episodes, target_return, context, state_mean, state_std, rtg_scale, seed, device, bf16):
    """n_episodes in parallel with the mean action at target_return; returns (returns [n], env steps in all)."""
    model.eval()
    eps = Episodes(env_id, n_episodes, context, target_return, state_mean, state_std, rtg_scale, device, seed)
    rec = rollout(model, eps, 0, 0, 1.0, bf16, until_done=True)
    eps.close()
    return rec["return"], rec["env_steps"]


def evaluate_policy(model, args, spec, state_mean, state_std, device, iteration: int) -> dict:
    """The logged evaluation: ``evaluate`` at (g_online, c_online) from seeds seed + EVAL_SEED_OFFSET, ...; with
    their flags also the study's protocol (common/evaluation.py) on the same episodes: the mean action at
    (protocol_context, protocol_rtg) and the sampled policy at (c_online, g_online). No training RNG is used."""
    t0 = time.time()
    returns, steps = evaluate(model, args.env_id, args.eval_episodes, args.g_online, args.c_online, state_mean,
                              state_std, args.rtg_scale, args.seed + EVAL_SEED_OFFSET, device, args.bf16)  # fmt: skip
    row = score_metrics(returns, spec.normalized_score, f"iteration {iteration}", steps / args.eval_episodes)
    row["time/eval"] = time.time() - t0
    stochastic = (args.c_online, args.g_online) if args.eval_stochastic else None
    return {**row, **protocol_evaluations(model, args.env_id, spec.normalized_score, args.eval_episodes,
                                          args.seed + EVAL_SEED_OFFSET, iteration, state_mean, state_std,
                                          args.rtg_scale, device, args.protocol_context, args.protocol_rtg,
                                          stochastic, bf16=args.bf16)}  # fmt: skip


def capture_video(model, args, name, state_mean, state_std, device) -> None:
    """--capture-video: the first evaluation episode, rendered offscreen, as run_dir/videos/<name>.gif."""
    video = record_episode(model, args.env_id, os.path.join(args.run_dir, "videos", f"{name}.gif"), args.g_online,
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
        flags = args.pretrain_flags + (f" --backbone {args.backbone}" if args.backbone != "dt" else "")
        if args.download:
            download_d4rl(args.env_id)  # before the pretraining's cache key, which names the data the pretraining finds
        ckpt_file = pretrained_checkpoint(args.env_id, args.seed, flags.strip(), args.pretrained_path, args.cuda)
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

    # ALGO LOGIC: the pretrained policy, its fixed state statistics, optimizers
    model, pre = load_checkpoint(ckpt_file, device)
    if pre["dataset"] != args.env_id:
        sys.exit(f"error: checkpoint {ckpt_file} was pretrained on {pre['dataset']}, not {args.env_id}")
    if model.cfg.backbone != args.backbone:
        sys.exit(f"error: checkpoint {ckpt_file} holds a {model.cfg.backbone} model, not --backbone {args.backbone}")
    state_mean = np.asarray(pre["state_mean"], dtype=np.float32)
    state_std = np.asarray(pre["state_std"], dtype=np.float32)
    if problem := check_protocol(args.protocol_context, args.protocol_rtg, model.cfg.max_length):
        sys.exit(f"error: {problem}")
    args.rtg_scale = float(pre["rtg_scale"])
    model.set_dropout(0.0)  # paper: dropout disabled in finetuning
    with torch.no_grad():
        model.log_temperature.fill_(np.log(args.kappa_init))  # kappa starts at the preset's kappa_init
    optimizer = build_optimizer(model, args.learning_rate, args.weight_decay)  # LAMB; Adam on biases and LayerNorm
    kappa_optimizer = torch.optim.Adam([model.log_temperature], lr=args.kappa_lr)
    ref_model = copy.deepcopy(model).requires_grad_(False)  # pi_ref, refreshed every ref_update_every updates
    target_entropy = -float(spec.act_dim)  # rho = -dim(A)
    print("resolved config:", json.dumps(asdict(args)))
    write_config(args)  # the resolved configuration, logged, with the script that runs it (a resume checks it)
    print(f"pretrained checkpoint: {ckpt_file} (dataset source: {pre.get('dataset_source')})")

    replay: list[dict] = []  # FIFO of full trajectories
    sub_buffer: Optional[dict] = None  # FIFO of sub-trajectories
    env_steps, n_policy_updates = 0, 0

    # TRY NOT TO MODIFY: resume (buffers, optimizers, RNG and counters included)
    start_iter, ck = run.start(rng, device)
    if ck is not None:
        model.load_state_dict(ck["model_state"])
        ref_model.load_state_dict(ck["ref_model_state"])
        optimizer.load_state_dict(ck["optimizer"])
        kappa_optimizer.load_state_dict(ck["kappa_optimizer"])
        apply_learning_rate(optimizer, args.learning_rate)  # this run's rates, not the saved ones
        apply_learning_rate(kappa_optimizer, args.kappa_lr)
        replay, sub_buffer = ck["replay"], ck["sub_buffer"]
        env_steps, n_policy_updates = ck["env_steps"], ck["n_policy_updates"]

    # the finetuned policy's best score (iteration >= 1) so far, for videos/best.gif
    best_score = max((r["eval/normalized_score"] for r in run.rows() if r["iteration"] > 0), default=-float("inf"))
    if start_iter == 0:  # row 0: the pretrained policy's score, the reference the curve starts from
        row = evaluate_policy(model, args, spec, state_mean, state_std, device, 0)
        print(
            f"pretrained policy: normalized score {row['eval/normalized_score']:.2f}, return {row['eval/return']:.1f}"
        )
        run.log({"iteration": 0, "env_steps": 0, **row})
        if args.capture_video:
            capture_video(model, args, "pretrained", state_mean, state_std, device)

    sub_envs = BatchEnv(args.env_id, args.n_traj_sample * args.n_reset_points * args.group_size,
                        num_workers=args.num_workers)  # fmt: skip
    for iteration in range(start_iter + 1, args.iterations + 1):
        times = {}

        # ALGO LOGIC: Algorithm 1 line 2, full trajectories into the FIFO replay (no relabeling)
        t0 = time.time()
        model.eval()
        seed = args.seed * ROLLOUT_SEED_STRIDE + iteration * args.n_full
        new_trajs, steps = collect_full_trajectories(model, args.env_id, args.n_full, seed, args.g_online,
                                                     args.c_online, state_mean, state_std, args.rtg_scale, device,
                                                     args.bf16)  # fmt: skip
        replay = (replay + new_trajs)[-args.replay_size :]
        env_steps += steps
        times["full_rollouts"] = time.time() - t0

        # ALGO LOGIC: lines 3-6, groups of sub-trajectories from reset points (or the full-trajectory ablation)
        t0 = time.time()
        if args.full_trajectory:
            groups = full_trajectory_groups(model, args, iteration, state_mean, state_std, device)
        else:
            groups = sub_trajectory_groups(model, sub_envs, replay, rng, args, state_mean, state_std, device)
        group_rewards, entries, steps, per_member = groups
        env_steps += steps
        # ALGO LOGIC: lines 7-8, advantages, the Delta_r filter, the sub-trajectory FIFO
        sub_buffer, stats = update_sub_buffer(model, sub_buffer, entries, group_rewards, per_member, iteration, args)
        stats["sub/env_steps"] = int(steps)
        times["sub_trajectories"] = time.time() - t0

        # ALGO LOGIC: line 10, policy updates with the sequence-level ratio (Eq. grpo_advantage)
        t0 = time.time()
        upd, n_policy_updates = policy_updates(model, ref_model, optimizer, kappa_optimizer, sub_buffer, rng, args,
                                               target_entropy, iteration, n_policy_updates)  # fmt: skip
        stats.update(upd)
        times["updates"] = time.time() - t0
        check_finite(f"iteration {iteration}", policy=model)
        check_diverged(f"iteration {iteration}", **divergence_bounds(stats, target_entropy))  # finite garbage

        # ALGO LOGIC: evaluation after the iteration's updates (mean action, g_online)
        evaluation = evaluate_policy(model, args, spec, state_mean, state_std, device, iteration)

        # TRY NOT TO MODIFY: logging and checkpoints
        score = evaluation["eval/normalized_score"]
        row = {"iteration": iteration, "env_steps": env_steps, **evaluation,
               "rollout/full_return": float(np.mean([t["return"] for t in new_trajs])),
               "rollout/full_length": float(np.mean([t["length"] for t in new_trajs])),
               **stats, **{f"time/{k}": v for k, v in times.items()}}  # fmt: skip
        run.log(row)
        shown = ("ratio_mean", "clip_frac", "kl", "entropy", "kappa")  # nan in an iteration without updates
        train = "  ".join(f"{k} {stats.get(f'train/{k}', float('nan')):.3g}" for k in shown)
        clock = " ".join(f"{k[5:]} {v:.1f}s" for k, v in row.items() if k.startswith("time/"))
        print(
            f"iter {iteration}/{args.iterations}  score {score:6.2f}  return {row['eval/return']:8.1f}  "
            f"env_steps {env_steps}  kept {stats['sub/kept_fraction']:.2f}  {train}  time {clock}"
        )
        if iteration % args.save_every == 0 or iteration == args.iterations:
            run.save(
                iteration, model, state_mean=state_mean, state_std=state_std, rtg_scale=args.rtg_scale,
                eval_rtg=args.g_online, eval_context=args.c_online, dataset=args.env_id,
                dataset_source=pre.get("dataset_source"), pretrained_from=ckpt_file, env_steps=env_steps,
                n_policy_updates=n_policy_updates, ref_model_state=ref_model.state_dict(),
                optimizer=optimizer.state_dict(), kappa_optimizer=kappa_optimizer.state_dict(), replay=replay,
                sub_buffer=sub_buffer,
            )  # fmt: skip
        if args.capture_video and score > best_score:
            capture_video(model, args, "best", state_mean, state_std, device)
        best_score = max(best_score, score)
    if args.capture_video:
        capture_video(model, args, "final", state_mean, state_std, device)
    sub_envs.close()
    print(f"checkpoint: {run.checkpoint}")
    run.finish()
