"""PPO-DT: online finetuning of a Decision Transformer with PPO, GAE and a value network.

Algorithm 2 of "Online Finetuning Decision Transformers with Pure RL Gradients" (Luo & Zhu), with section 3.3
("Adapting PPO to DTs") and the appendix "Implementation Details of PPO-DT"; the functions below follow its lines.
Each iteration:

  line 2     roll out K_PPO full trajectories with the stochastic policy at g_online into a FIFO replay of
             4 * K_PPO; no hindsight return relabeling (section 3.1): the RTG tokens trained on are the ones the
             policy saw (g_online minus the rewards received, times rtg_scale);
  line 3     GAE (Eq. gae, gamma 0.99, lambda 0.95) for every buffered step with the current MLP value network V(s);
             value targets A + V;
  lines 4-5  n_batch trajectories with p(tau) ~ |tau|, one random sub-trajectory of c_train steps from each;
             advantages normalised over the batch;
  line 6     one optimizer step on them: token-level ratio pi / pi_old with PPO clipping (Eq. ppo_policy),
             -beta KL(pi || pi_ref) and an entropy bonus kappa * H whose dual step keeps H >= -dim(A); the value
             network regresses the GAE targets on the same states (Eq. ppocriticloss). Lines 4-6 run n_updates times.

Implementation details with where each comes from: docs/ppo_dt.md.

    python ppo_dt.py --env-id hopper-medium-v2                # paper settings, needs the D4RL file
    python ppo_dt.py --env-id hopper-random-v2                # offline: generated data, pretrains first
"""

from __future__ import annotations

import copy
import json
import os
import random
import sys
import time
from dataclasses import asdict, dataclass
from typing import Optional

# Set before torch loads libgomp: its idle threads then sleep instead of spinning on the cores that the
# environments' physics threads step on between policy forwards (common/state.py, BatchEnv; measured in
# docs/grpo_dt.md "Speed"). It changes no result; a value already in the environment is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch
import torch.nn as nn
import tyro

from common.checkpoint import check_diverged, check_finite, load_checkpoint
from common.datasets import download_d4rl
from common.envs import DatasetError, get_spec
from common.episodes import Episodes
from common.evaluation import PROTOCOL_FLAGS, check_protocol, protocol_evaluations, score_metrics
from common.model import (
    build_optimizer,
    entropy_dual_step,
    masked_mean,
    policy_on_windows,
    tanh_gaussian_entropy,
    tanh_gaussian_kl,
    tanh_gaussian_log_prob,
)
from common.presets import PPO_DT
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
from common.video import record_episode

PRESETS = PPO_DT  # the paper's PPO-DT table, one row per dataset name (common/presets.py)
# Paper's common table: value MLP "embedding dimension 256 for MuJoCo, 512 for others"; appendix:
# LayerNorm in the value network on Adroit and AntMaze (following ODT+TD3).
VALUE_HIDDEN = {"mujoco": 256, "adroit": 512, "antmaze": 512}
VALUE_LAYER_NORM = {"mujoco": False, "adroit": True, "antmaze": True}
REPLAY_FACTOR = 4  # appendix: "the full-trajectory replay buffer stores 4 times the number ... collected"
ADV_EPS = 1e-8  # CleanRL's advantage normalisation: (A - mean) / (std + 1e-8)
EVAL_SEED_OFFSET = 10_000  # evaluation seeds are disjoint from the rollout seeds
# Seed s's rollouts of iteration t reset from s * ROLLOUT_SEED_STRIDE + t * k_ppo: apart from seed s + 1's while
# iterations * k_ppo stays below the stride
ROLLOUT_SEED_STRIDE = 1_000_003
# Bound on |log w| before exp (grpo_dt.py holds the same bound): inside [-20, 20] the clipped objective is
# unchanged; beyond it only A < 0 with w > e^20 changes, from a term that overflows float32 to a constant.
LOG_RATIO_BOUND = 20.0
# Divergence guard: a run can diverge without a NaN, and is then as lost. Per action dimension, far from both the
# healthy and the diverging runs measured in docs/ppo_dt.md, "Divergence guard" (which gives each bound's reason):
MAX_KL_PER_DIM = 100.0  # nats of KL(pi || pi_ref): the means ~14 sigma apart within ref_update_every updates
# nats, 20x below rho = -dim(A): at log sigma's floor -5 it needs every pre-tanh mean beyond |u| ~ 9, where
# float32's tanh is +-1: the policy has saturated
MIN_ENTROPY_PER_DIM = -20.0
RATIO_MEAN_BOUNDS = (1e-2, 1e2)  # the mean token ratio pi / pi_old is 1 in expectation under pi_old for any pi


@dataclass
class Args:
    exp_name: str = "ppo_dt"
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
    """continue run_dir's run from its checkpoint (replay included); with no checkpoint yet, start it there.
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
    """outer iterations T of Algorithm 2 (paper: unspecified; an argument)"""
    k_ppo: Optional[int] = None
    """full trajectories K_PPO rolled out per iteration (preset)"""
    replay_size: Optional[int] = None
    """full-trajectory FIFO replay, in trajectories (paper: 4 * K_PPO)"""
    n_updates: int = 8
    """optimizer steps per iteration, each on n_batch sub-trajectories (paper section 4: '8 x 256 gradient updates')"""
    n_batch: Optional[int] = None
    """sub-trajectories per optimizer step, trajectories drawn with p proportional to length (preset)"""
    c_train: Optional[int] = None
    """consecutive steps per sampled sub-trajectory, L = CL_train of Algorithm 2 (default: the preset's c_offline)"""
    c_online: Optional[int] = None
    """context length the policy acts with in rollouts and evaluation; also the context trained on (preset)"""
    g_online: Optional[float] = None
    """initial RTG of online rollouts and evaluation, raw reward units (preset)"""
    gamma: float = 0.99
    """GAE discount (paper appendix: 0.99 on every environment)"""
    gae_lambda: float = 0.95
    """GAE lambda (paper appendix: 0.95 on every environment)"""
    clip_eps: float = 0.2
    """PPO clip epsilon (paper appendix: 0.2 on every environment)"""
    learning_rate: Optional[float] = None
    """LAMB learning rate of the policy, lr_policy (preset)"""
    value_learning_rate: Optional[float] = None
    """AdamW learning rate of the value network, lr_value (preset)"""
    value_hidden: Optional[int] = None
    """width of the value MLP's 2 hidden layers (paper: 256 MuJoCo, 512 others)"""
    value_layer_norm: Optional[bool] = None
    """LayerNorm in the value MLP (paper: on Adroit and AntMaze)"""
    value_weight_decay: float = 1e-2
    """AdamW weight decay of the value network (paper: unspecified; PyTorch's AdamW default)"""
    kappa_init: Optional[float] = None
    """initial entropy dual variable kappa (preset)"""
    kappa_lr: float = 1e-4
    """Adam learning rate of log kappa (ODT's temperature learning rate; paper: unspecified)"""
    kl_beta: float = 1e-3
    """KL coefficient beta (paper's common table)"""
    ref_update_every: int = 4
    """refresh pi_ref every this many policy updates (paper section 2)"""
    weight_decay: float = 1e-4
    """policy weight decay (paper's common table)"""
    grad_clip: float = 0.5
    """gradient-norm clip of the policy and of the value network (paper's common table; CleanRL clips both)"""
    eval_episodes: int = 10
    """evaluation episodes after each iteration (mean action, g_online)"""
    bf16: bool = False
    """bf16 autocast for rollout forwards (the stored old log-probs always come from the update's fp32 forward)"""
    capture_video: bool = False
    """if toggled, writes one evaluation episode of the final policy as a GIF to run_dir/videos/final.gif"""
    protocol_context: Optional[int] = None
    """with --protocol-rtg: a second mean-action evaluation at this context (at most the model's K), on the same
    episodes, at iteration 0 too: the study's common protocol (eval/protocol_*). Default off"""
    protocol_rtg: Optional[float] = None
    """target return of the --protocol-context evaluation, raw reward units"""
    eval_stochastic: bool = False
    """also score the policy as its rollouts act (sampled at c_online, g_online): eval/stochastic_score, _entropy"""

    # filled at runtime
    rtg_scale: float = 0.0
    """RTG scale, read from the checkpoint"""


def resolve(args: Args) -> Args:
    """Fill every preset field the user left unset (the result is printed and logged)."""
    domain, preset = get_spec(args.env_id).domain, PRESETS[args.env_id]
    for key, value in preset.items():
        if key != "c_offline" and getattr(args, key) is None:
            setattr(args, key, value)
    # CL_train is the DT's training context; ODT trains online with its offline context (20 on MuJoCo), so the
    # sub-trajectory length defaults to c_offline (docs/ppo_dt.md, detail 6)
    derived = {"c_train": preset["c_offline"], "replay_size": REPLAY_FACTOR * args.k_ppo,
               "value_hidden": VALUE_HIDDEN[domain], "value_layer_norm": VALUE_LAYER_NORM[domain]}  # fmt: skip
    for key, value in derived.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.run_dir is None:
        args.run_dir = os.path.join("runs", f"{args.env_id}__{args.exp_name}__{args.seed}")
    return args


def validate_args(args: Args) -> None:
    """Reject nonsense values once presets are resolved, before any work: one line each (UserError)."""
    check_args(
        args,
        positive=("iterations", "save_every", "k_ppo", "replay_size", "n_updates", "n_batch", "c_train", "c_online",
                  "learning_rate", "value_learning_rate", "value_hidden", "kappa_init", "kappa_lr", "ref_update_every",
                  "grad_clip", "eval_episodes"),
        non_negative=("kl_beta", "weight_decay", "value_weight_decay"),
        unit_open=("clip_eps",),
        unit_half_open=("gamma",),
        unit_closed=("gae_lambda",),
    )  # fmt: skip
    if (problem := check_protocol(args.protocol_context, args.protocol_rtg, None)) is not None:
        raise UserError(problem)  # the pairing now; the bound by the model's K once it is loaded
    if args.pretrained_path is not None:
        check_checkpoint_file(args.pretrained_path, args=args, from_checkpoint=("rtg_scale",))


# ALGO LOGIC: the pieces of Algorithm 2, as plain functions


class ValueNetwork(nn.Module):
    """Algorithm 2's input V_phi: V(s) on normalised states, 2 hidden layers, SiLU (paper's common table).

    On Adroit and AntMaze the paper follows ODT+TD3's critic (KaiYan289/RL_as_Vitamin_for_Online_Decision_Transformers):
    a parameter-free LayerNorm after each hidden Linear."""

    def __init__(self, state_dim: int, hidden: int, layer_norm: bool):
        super().__init__()
        layers: list[nn.Module] = []
        width = state_dim
        for _ in range(2):
            layers.append(nn.Linear(width, hidden))
            if layer_norm:
                layers.append(nn.LayerNorm(hidden, elementwise_affine=False))
            layers.append(nn.SiLU())
            width = hidden
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self.net(states).squeeze(-1)  # [..., state_dim] -> [...]


@torch.no_grad()
def rollout_trajectories(model, env_id, n, seed, g_online, context, state_mean, state_std, rtg_scale, device,
                         bf16=False) -> tuple[list[dict], int]:  # fmt: skip
    """Algorithm 2 line 2: n full trajectories with the sampled action, in parallel (one forward per step).

    Per step each trajectory keeps the context window the policy saw (ContextWindow.get_rows), the action, its
    rollout log-prob, the reward, the raw observation s_t and the raw RTG token (g_online minus the rewards so far);
    plus the observation after its last step and whether it terminated or was truncated by the time limit.
    Returns (trajectories, env steps).
    """
    model.eval()
    eps = Episodes(env_id, n, context, g_online, state_mean, state_std, rtg_scale, device, seed)
    steps = [{k: [] for k in ("windows", "actions", "logp", "rewards", "obs", "rtg")} for _ in range(n)]
    trajs: list[Optional[dict]] = [None] * n
    while eps.alive.any():
        obs, rtg = eps.obs, eps.rtg.copy()  # s_t and its RTG token, before the step
        rows = eps.window.get_rows(np.flatnonzero(eps.alive))
        action, logp, _, _ = eps.window.act(model, deterministic=False, amp=bf16)
        action = action.cpu().numpy()
        alive, next_obs, reward, terminated, truncated = eps.step(action)
        for k, i in enumerate(alive):
            rec = steps[i]
            rec["windows"].append({key: v[k] for key, v in rows.items()})
            rec["actions"].append(action[i])
            rec["logp"].append(float(logp[i]))
            rec["rewards"].append(reward[i])
            rec["obs"].append(obs[i])
            rec["rtg"].append(rtg[i])
            if terminated[i] or truncated[i]:
                trajs[i] = {"final_obs": next_obs[i].copy(), "terminated": bool(terminated[i]),
                            "truncated": bool(truncated[i] and not terminated[i])}  # fmt: skip
    eps.close()
    for tr, rec in zip(trajs, steps):
        tr["rewards"] = np.asarray(rec["rewards"], dtype=np.float64)
        tr["return"], tr["length"] = float(tr["rewards"].sum()), len(rec["rewards"])
        tr["windows"] = {k: np.stack([w[k] for w in rec["windows"]]) for k in rec["windows"][0]}  # [T, c, ...]
        tr["actions"] = np.stack(rec["actions"]).astype(np.float32)  # [T, act_dim]
        tr["rollout_logp"] = np.asarray(rec["logp"], dtype=np.float32)  # [T] the rollout forward's (diagnostic)
        tr["obs"] = np.stack(rec["obs"])  # [T, obs_dim] raw s_t (before a_t)
        tr["rtg"] = np.asarray(rec["rtg"])  # [T] raw RTG token, g_online - sum of rewards so far
    store_old_log_probs(model, trajs, device)
    return trajs, sum(tr["length"] for tr in trajs)


@torch.no_grad()
def store_old_log_probs(model, trajs: list[dict], device) -> None:
    """Line 2: log pi_old(a_t | context_t) [T] of each trajectory as tr["logp"], by the update's own function.

    The update recomputes ``step_log_probs`` on the stored windows and actions, so pi_old is that same function of
    the same inputs and every token ratio is 1 before an update. The rollout's sample log-prob (pre-tanh, kept as
    tr["rollout_logp"]) differs from the stored float32 action's by many nats once |mu| > ~6 (tests/test_ppo_dt.py,
    saturated policies).
    """
    for tr in trajs:
        batch = {f"w_{k}": torch.as_tensor(v, device=device)[None] for k, v in tr["windows"].items()}  # [1, T, c, ..]
        batch["actions"] = torch.as_tensor(tr["actions"], device=device)[None]
        batch["step_mask"] = torch.ones(1, tr["length"], dtype=torch.bool, device=device)
        tr["logp"] = step_log_probs(model, batch)[0][0].cpu().numpy()


def compute_gae(rewards: np.ndarray, values: np.ndarray, next_value: float, terminated: bool, gamma: float,
                lam: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Eq. (gae) for one trajectory: A_h = sum_l (gamma lam)^l (r_{h+l} + gamma V(s_{h+l+1}) - V(s_{h+l})).

    rewards [T], values [T] = V(s_0..s_{T-1}); next_value = V(s_T) of the observation after the last step. A
    trajectory cut by the time limit (truncated) bootstraps from next_value; one that terminated has V = 0 after the
    terminal step. Returns (advantages [T], value targets A + V [T]).
    """
    T = len(rewards)
    v_next = np.append(values[1:], 0.0 if terminated else next_value)  # V(s_{h+1}) for h = 0..T-1
    deltas = rewards + gamma * v_next - values
    adv = np.zeros(T, dtype=np.float64)
    running = 0.0
    for h in reversed(range(T)):
        running = deltas[h] + gamma * lam * running
        adv[h] = running
    return adv, adv + values


@torch.no_grad()
def state_values(value_net, obs: np.ndarray, state_mean: torch.Tensor, state_std: torch.Tensor) -> np.ndarray:
    """V(s) [N] (float64) of raw observations [N, obs_dim], normalised with the dataset's fixed statistics."""
    s = (torch.as_tensor(obs, dtype=torch.float32, device=state_mean.device) - state_mean) / state_std
    return value_net(s).double().cpu().numpy()


@torch.no_grad()
def replay_gae(replay: list[dict], value_fn, gamma: float, lam: float) -> list[dict]:
    """Algorithm 2 line 3: GAE for every step of every buffered trajectory with the current V.

    value_fn (``state_values``) maps raw observations [N, obs_dim] to values [N], numpy; all states of the replay and
    each trajectory's final next observation go through it in one call. Writes ``advantages``, ``targets`` and
    ``values`` [T] into each trajectory and returns the replay.
    """
    obs = np.concatenate([np.concatenate([tr["obs"], tr["final_obs"][None]]) for tr in replay])
    values = value_fn(obs)
    start = 0
    for tr in replay:
        T = tr["length"]
        v = values[start : start + T + 1]
        start += T + 1
        tr["values"] = v[:T]
        tr["advantages"], tr["targets"] = compute_gae(tr["rewards"], v[:T], float(v[T]), tr["terminated"], gamma, lam)
    return replay


def explained_variance(pred: np.ndarray, target: np.ndarray) -> float:
    """1 - Var(target - pred) / Var(target) (CleanRL's diagnostic; NaN when the targets are constant)."""
    var = np.var(target)
    return float("nan") if var == 0 else float(1.0 - np.var(target - pred) / var)


def replay_statistics(replay: list[dict], new_trajs: list[dict]) -> dict:
    """Line 3's diagnostics over the replay after GAE, and the new steps' rollout vs stored log-prob gap."""
    all_adv = np.concatenate([tr["advantages"] for tr in replay])
    all_values = np.concatenate([tr["values"] for tr in replay])
    all_targets = np.concatenate([tr["targets"] for tr in replay])
    return {
        "gae/advantage_mean": float(all_adv.mean()), "gae/advantage_std": float(all_adv.std()),
        "gae/value_mean": float(all_values.mean()), "gae/target_mean": float(all_targets.mean()),
        "gae/explained_variance": explained_variance(all_values, all_targets),
        "replay/trajectories": len(replay), "replay/steps": int(sum(tr["length"] for tr in replay)),
        "replay/truncated_fraction": float(np.mean([tr["truncated"] for tr in replay])),
        "diag/rollout_logp_mismatch": float(max(np.abs(t["rollout_logp"] - t["logp"]).max() for t in new_trajs)),
    }  # fmt: skip


def sample_sub_trajectories(replay: list[dict], n_batch: int, length: int, rng: np.random.Generator) -> list:
    """Algorithm 2 lines 4-5: n_batch trajectories with p(tau) = |tau| / sum |tau| (with replacement), and one
    sub-trajectory of ``length`` consecutive steps from each, its start uniform over the valid starts. Returns
    (trajectory index, start, stop) triples; a trajectory shorter than ``length`` is taken whole (padded, masked)."""
    lengths = np.array([tr["length"] for tr in replay], dtype=np.float64)
    picked = rng.choice(len(replay), size=n_batch, replace=True, p=lengths / lengths.sum())
    out = []
    for j in picked:
        T = replay[j]["length"]
        start = int(rng.integers(0, max(T - length, 0) + 1))
        out.append((int(j), start, min(start + length, T)))
    return out


def gather_batch(replay: list[dict], picks: list, length: int, device) -> dict:
    """Line 5: the picked sub-trajectories as the batch B_sub, padded tensors [B, L, ...] with a step mask [B, L]."""
    B = len(picks)
    first = replay[picks[0][0]]
    fields = {k: np.zeros((B, length, *v.shape[1:]), dtype=v.dtype) for k, v in first["windows"].items()}
    per_step = {k: np.zeros((B, length, *first[k].shape[1:]), dtype=np.float32)
                for k in ("actions", "logp", "obs", "advantages", "targets")}  # fmt: skip
    mask = np.zeros((B, length), dtype=bool)
    for b, (j, start, stop) in enumerate(picks):
        tr, n = replay[j], stop - start
        for k in fields:
            fields[k][b, :n] = tr["windows"][k][start:stop]
        for k in per_step:
            per_step[k][b, :n] = tr[k][start:stop]
        mask[b, :n] = True
    if not mask.all():  # padded steps get a valid one-step window so their (ignored) forward is finite
        fields["mask"][~mask, -1] = True
    batch = {f"w_{k}": torch.as_tensor(v, device=device) for k, v in fields.items()}  # [B, L, c, ...]
    batch.update({k: torch.as_tensor(v, device=device) for k, v in per_step.items()})
    batch["step_mask"] = torch.as_tensor(mask, device=device)
    return batch


def normalize_advantages(adv: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Algorithm 2 line 5 (CleanRL): (A - mean) / (std + 1e-8) over the batch's valid steps; padding stays 0."""
    valid = adv[mask]
    std = valid.std() if valid.numel() > 1 else torch.ones((), dtype=adv.dtype, device=adv.device)
    out = (adv - valid.mean()) / (std + ADV_EPS)
    return torch.where(mask, out, torch.zeros_like(out))


def step_log_probs(model, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. (ppo_policy)'s log pi_theta(a | s, g) [B, L] on the stored windows the policy acted with; (mu, log_std)."""
    B, L = batch["step_mask"].shape
    windows = {k[2:]: v.flatten(0, 1) for k, v in batch.items() if k.startswith("w_")}  # [B*L, c, ...]
    mu, log_std = policy_on_windows(model, windows)
    mu, log_std = mu.view(B, L, -1), log_std.view(B, L, -1)
    return tanh_gaussian_log_prob(mu, log_std, batch["actions"]), mu, log_std


def ppo_clip_objective(logp_new, logp_old, adv, mask, clip_eps: float):
    """Eq. (ppo_policy): token-level ratio w = exp(log pi - log pi_old), min(w A, clip(w, 1-eps, 1+eps) A).

    logp_new, logp_old, adv, mask: [B, L]; log w is clamped to +-LOG_RATIO_BOUND before exp. The surrogate is
    averaged over each sub-trajectory's valid steps, then over the batch (the 1/(|B| |tau|) of the equation).
    Returns (objective, ratio [B, L], clip fraction, CleanRL's approx KL mean((w - 1) - log w)).
    """
    m = mask.to(logp_new.dtype)
    log_ratio = ((logp_new - logp_old) * m).clamp(-LOG_RATIO_BOUND, LOG_RATIO_BOUND)
    ratio = torch.exp(log_ratio)  # [B, L], 1 on padding
    surrogate = torch.minimum(ratio * adv, ratio.clamp(1 - clip_eps, 1 + clip_eps) * adv)
    objective = ((surrogate * m).sum(-1) / m.sum(-1).clamp(min=1.0)).mean()
    n = m.sum().clamp(min=1.0)
    with torch.no_grad():
        clip_frac = (((ratio - 1).abs() > clip_eps).to(m.dtype) * m).sum() / n
        approx_kl = (((ratio - 1) - log_ratio) * m).sum() / n
    return objective, ratio, clip_frac, approx_kl


def value_loss(pred: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Eq. (ppocriticloss): mean over the sampled states of (V(s_h) - V_target(s_h))^2, V_target = A + V_old."""
    m = mask.to(pred.dtype)
    return (((pred - targets) ** 2) * m).sum() / m.sum().clamp(min=1.0)


def ppo_update_step(model, ref_model, value_net, optimizer, kappa_optimizer, value_optimizer, batch: dict,
                    args: Args, target_entropy: float, state_mean, state_std,
                    where: str = "an update") -> dict:  # fmt: skip
    """Algorithm 2 line 6, one policy step and one value step on a batch of sub-trajectories; returns statistics.

    Policy: loss = -surrogate + beta KL(pi || pi_ref) - kappa H (Eq. ppo_policy: token-level ratio, clip
    args.clip_eps, advantages normalised over the batch; kappa detached), its gradient norm clipped at args.grad_clip
    over the policy's own parameters (not kappa). Dual step: log kappa descends kappa (H - rho), so kappa grows while
    H < rho and shrinks while H > rho; kappa's gradient is then cleared. Value: Eq. (ppocriticloss) on the batch's
    states (normalised by the state_mean, state_std tensors), targets A + V from GAE.
    """
    step_mask = batch["step_mask"]  # [B, L]
    m = step_mask.float()
    adv = normalize_advantages(batch["advantages"], step_mask)  # over the batch (CleanRL)
    logp, mu, log_std = step_log_probs(model, batch)
    surrogate, ratio, clip_frac, approx_kl = ppo_clip_objective(logp, batch["logp"], adv, step_mask, args.clip_eps)
    with torch.no_grad():
        _, mu_ref, log_std_ref = step_log_probs(ref_model, batch)
    kl = masked_mean(tanh_gaussian_kl(mu, log_std, mu_ref, log_std_ref), m)  # KL(pi || pi_ref)
    entropy = masked_mean(tanh_gaussian_entropy(mu, log_std), m)  # H over the sub-trajectory steps
    kappa = model.temperature
    loss = -surrogate + args.kl_beta * kl - kappa.detach() * entropy

    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    policy_params = [p for group in optimizer.param_groups for p in group["params"]]  # kappa is not among them
    grad_norm = torch.nn.utils.clip_grad_norm_(policy_params, args.grad_clip)
    check_finite(where, loss=loss, grad_norm=grad_norm)  # before the step: a NaN never reaches the weights
    optimizer.step()
    entropy_dual_step(kappa, kappa_optimizer, entropy, target_entropy)  # dual step on kappa (section 3.2, ODT)

    # Eq. (ppocriticloss) on the states of the sampled sub-trajectories, targets A + V from line 3
    states = (batch["obs"] - state_mean) / state_std  # [B, L, obs_dim]
    v_loss = value_loss(value_net(states), batch["targets"], step_mask)
    value_optimizer.zero_grad(set_to_none=True)
    v_loss.backward()
    v_grad_norm = torch.nn.utils.clip_grad_norm_(value_net.parameters(), args.grad_clip)
    check_finite(where, value_loss=v_loss, value_grad_norm=v_grad_norm)
    value_optimizer.step()

    raw_adv = batch["advantages"][step_mask]
    stats = {"ratio_mean": ratio[step_mask].mean(), "ratio_max": ratio[step_mask].max(), "clip_frac": clip_frac,
             "approx_kl": approx_kl, "kl_ref": kl, "entropy": entropy, "kappa": kappa, "policy_loss": loss,
             "surrogate": surrogate, "kappa_entropy_term": kappa * entropy, "grad_norm": grad_norm,
             "value_loss": v_loss, "adv_batch_mean": raw_adv.mean(), "adv_batch_std": raw_adv.std()}  # fmt: skip
    return {k: float(v.detach()) for k, v in stats.items()}


def update_iteration(model, ref_model, value_net, optimizer, kappa_optimizer, value_optimizer, replay: list[dict],
                     args: Args, rng: np.random.Generator, target_entropy: float, state_mean, state_std, device,
                     n_policy_updates: int, iteration: int) -> tuple[dict, int]:  # fmt: skip
    """Algorithm 2 lines 4-6, args.n_updates times: sample a sub-trajectory batch, one ``ppo_update_step``; pi_ref
    becomes a copy of pi every args.ref_update_every policy updates (paper section 2). Returns (the iteration's
    train/* means, the policy updates made so far)."""
    model.train()  # dropout is 0, so train() and eval() compute the same function
    upd: dict[str, list] = {}
    for _ in range(args.n_updates):
        picks = sample_sub_trajectories(replay, args.n_batch, args.c_train, rng)
        batch = gather_batch(replay, picks, args.c_train, device)
        out = ppo_update_step(model, ref_model, value_net, optimizer, kappa_optimizer, value_optimizer, batch, args,
                              target_entropy, state_mean, state_std,
                              where=f"iteration {iteration}, update {n_policy_updates + 1}")  # fmt: skip
        n_policy_updates += 1
        if n_policy_updates % args.ref_update_every == 0:
            ref_model.load_state_dict(model.state_dict())
        for key, val in out.items():
            upd.setdefault(key, []).append(val)
    return {f"train/{k}": float(np.mean(v)) for k, v in upd.items() if v}, n_policy_updates


def divergence_bounds(stats: dict, target_entropy: float) -> dict:
    """``check_diverged``'s (value, low, high) for one iteration's logged statistics (None: no update ran)."""
    act_dim = -target_entropy
    return {"train/kl_ref": (stats.get("train/kl_ref"), None, MAX_KL_PER_DIM * act_dim),
            "train/entropy": (stats.get("train/entropy"), MIN_ENTROPY_PER_DIM * act_dim, None),
            "train/ratio_mean": (stats.get("train/ratio_mean"), *RATIO_MEAN_BOUNDS)}  # fmt: skip


@torch.no_grad()
def evaluate(model, env_id, n_episodes, target_return, context, state_mean, state_std, rtg_scale, seed, device,
             bf16) -> np.ndarray:  # fmt: skip
    """After each iteration's updates (paper section 4): n_episodes with the mean action; returns their raw returns,
    each summed at its episode's end as a rollout's "return" is (one episode, the same float64 sum)."""
    model.eval()
    eps = Episodes(env_id, n_episodes, context, target_return, state_mean, state_std, rtg_scale, device, seed)
    rewards: list[list] = [[] for _ in range(n_episodes)]
    while eps.alive.any():
        action = eps.window.act(model, deterministic=True, amp=bf16)[0].cpu().numpy()
        alive, _, reward, _, _ = eps.step(action)
        for i in alive:
            rewards[i].append(reward[i])
    eps.close()
    return np.array([np.asarray(r, dtype=np.float64).sum() for r in rewards])


def evaluate_policy(model, args, spec, state_mean, state_std, device, where: str) -> dict:
    """The logged evaluation: ``evaluate`` at (g_online, c_online) from seeds seed + EVAL_SEED_OFFSET, ..."""
    returns = evaluate(model, args.env_id, args.eval_episodes, args.g_online, args.c_online, state_mean, state_std,
                       args.rtg_scale, args.seed + EVAL_SEED_OFFSET, device, args.bf16)  # fmt: skip
    return score_metrics(returns, spec.normalized_score, where)


def protocol_metrics(model, args, spec, state_mean, state_std, device, iteration: int) -> dict:
    """The study's protocol (common/evaluation.py), {} without its flags: the mean action at (protocol_context,
    protocol_rtg) and the sampled policy at (c_online, g_online), on the native evaluation's episode seeds."""
    stochastic = (args.c_online, args.g_online) if args.eval_stochastic else None
    return protocol_evaluations(model, args.env_id, spec.normalized_score, args.eval_episodes,
                                args.seed + EVAL_SEED_OFFSET, iteration, state_mean, state_std, args.rtg_scale, device,
                                args.protocol_context, args.protocol_rtg, stochastic, bf16=args.bf16)  # fmt: skip


if __name__ == "__main__":
    args = tyro.cli(Args)
    try:
        args = resolve(args)
        validate_args(args)
        prepare_run_dir(args, may_change=PROTOCOL_FLAGS, runtime=("rtg_scale",))  # refuses to lose a run
        spec = get_spec(args.env_id)
        if args.download:
            download_d4rl(args.env_id)  # before the pretraining's cache key, which names the data the pretraining finds
        ckpt_file = pretrained_checkpoint(args.env_id, args.seed, args.pretrain_flags, args.pretrained_path, args.cuda)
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

    # ALGO LOGIC: Algorithm 2's inputs: the pretrained policy with its fixed state statistics, the value network
    model, pre = load_checkpoint(ckpt_file, device)
    if pre["dataset"] != args.env_id:
        sys.exit(f"error: checkpoint {ckpt_file} was pretrained on {pre['dataset']}, not {args.env_id}")
    if (problem := check_protocol(args.protocol_context, args.protocol_rtg, model.cfg.max_length)) is not None:
        sys.exit(f"error: {problem}")
    if model.cfg.backbone != "dt":  # its RTG conditioning assumes the DT; grpo_dt.py finetunes a Reinformer
        sys.exit(f"error: {ckpt_file} holds a {model.cfg.backbone} model; PPO-DT finetunes DTs only (see grpo_dt.py)")
    state_mean = np.asarray(pre["state_mean"], dtype=np.float32)
    state_std = np.asarray(pre["state_std"], dtype=np.float32)
    mean_t, std_t = torch.as_tensor(state_mean, device=device), torch.as_tensor(state_std, device=device)
    args.rtg_scale = float(pre["rtg_scale"])
    model.set_dropout(0.0)  # paper: dropout disabled in finetuning
    with torch.no_grad():
        model.log_temperature.fill_(np.log(args.kappa_init))  # kappa starts at the preset's kappa_init
    optimizer = build_optimizer(model, args.learning_rate, args.weight_decay)  # LAMB; Adam on biases and LayerNorm
    kappa_optimizer = torch.optim.Adam([model.log_temperature], lr=args.kappa_lr)
    ref_model = copy.deepcopy(model).requires_grad_(False)  # pi_ref, refreshed every ref_update_every updates
    target_entropy = -float(spec.act_dim)  # rho = -dim(A)
    value_net = ValueNetwork(spec.obs_dim, args.value_hidden, args.value_layer_norm).to(device)
    value_optimizer = torch.optim.AdamW(value_net.parameters(), lr=args.value_learning_rate,
                                        weight_decay=args.value_weight_decay)  # fmt: skip
    print("resolved config:", json.dumps(asdict(args)))
    write_config(args)  # the resolved preset, next to the metrics, with the script that runs it (a resume checks it)
    print(f"pretrained checkpoint: {ckpt_file} (dataset source: {pre.get('dataset_source')})")

    replay: list[dict] = []  # FIFO of full trajectories
    env_steps, n_policy_updates = 0, 0

    # TRY NOT TO MODIFY: resume (replay, value net, optimizers, RNG and counters included)
    start_iter, ck = run.start(rng, device)
    saved = {"model_state": model, "ref_model_state": ref_model, "value_state": value_net, "optimizer": optimizer,
             "kappa_optimizer": kappa_optimizer, "value_optimizer": value_optimizer}  # fmt: skip
    if ck is not None:
        for key, part in saved.items():
            part.load_state_dict(ck[key])
        for opt, lr in ((optimizer, args.learning_rate), (kappa_optimizer, args.kappa_lr),
                        (value_optimizer, args.value_learning_rate)):  # fmt: skip
            apply_learning_rate(opt, lr)  # this run's rates, not the saved ones
        replay = ck["replay"]
        env_steps, n_policy_updates = ck["env_steps"], ck["n_policy_updates"]

    if start_iter == 0:  # the pretrained policy's score, the reference the curve starts from
        ev = evaluate_policy(model, args, spec, state_mean, state_std, device, "iteration 0")
        print(f"pretrained policy: normalized score {ev['eval/normalized_score']:.2f}, return {ev['eval/return']:.1f}")
        run.log({"iteration": 0, "env_steps": 0, **ev, **protocol_metrics(model, args, spec, state_mean, state_std,
                                                                       device, 0)})  # fmt: skip

    for iteration in range(start_iter + 1, args.iterations + 1):
        times = {}

        # ALGO LOGIC: Algorithm 2 line 2, K_PPO full trajectories into the FIFO replay (no relabeling)
        t0 = time.time()
        seed = args.seed * ROLLOUT_SEED_STRIDE + iteration * args.k_ppo
        new_trajs, steps = rollout_trajectories(
            model, args.env_id, args.k_ppo, seed, args.g_online, args.c_online, state_mean, state_std,
            args.rtg_scale, device, bf16=args.bf16,
        )  # fmt: skip
        replay = (replay + new_trajs)[-args.replay_size :]
        env_steps += steps
        times["rollouts"] = time.time() - t0

        # ALGO LOGIC: line 3, GAE for every buffered step with the current V (Eq. gae)
        t0 = time.time()
        replay_gae(replay, lambda obs: state_values(value_net, obs, mean_t, std_t), args.gamma, args.gae_lambda)
        stats = replay_statistics(replay, new_trajs)
        times["gae"] = time.time() - t0

        # ALGO LOGIC: lines 4-6, sub-trajectory batches; token-level PPO (Eq. ppo_policy) and value (Eq. ppocriticloss)
        t0 = time.time()
        train_stats, n_policy_updates = update_iteration(
            model, ref_model, value_net, optimizer, kappa_optimizer, value_optimizer, replay, args, rng,
            target_entropy, mean_t, std_t, device, n_policy_updates, iteration,
        )  # fmt: skip
        stats.update(train_stats)
        times["updates"] = time.time() - t0
        check_finite(f"iteration {iteration}", policy=model, value_net=value_net)
        check_diverged(f"iteration {iteration}", **divergence_bounds(stats, target_entropy))  # finite garbage

        # ALGO LOGIC: evaluation after the iteration's updates (mean action, g_online)
        t0 = time.time()
        evaluation = evaluate_policy(model, args, spec, state_mean, state_std, device, f"iteration {iteration}")
        times["eval"] = time.time() - t0
        evaluation.update(protocol_metrics(model, args, spec, state_mean, state_std, device, iteration))  # no RNG used

        # TRY NOT TO MODIFY: logging and checkpoints
        row = {"iteration": iteration, "env_steps": env_steps, **evaluation,
               "rollout/return": float(np.mean([t["return"] for t in new_trajs])),
               "rollout/length": float(np.mean([t["length"] for t in new_trajs])),
               **stats, **{f"time/{k}": v for k, v in times.items()}}  # fmt: skip
        run.log(row)
        print(
            f"iter {iteration}/{args.iterations}  score {row['eval/normalized_score']:6.2f}  "
            f"return {row['eval/return']:8.1f}  env_steps {env_steps}  rollout {row['rollout/return']:7.1f}  "
            f"ratio {row['train/ratio_mean']:.3f}  clip {row['train/clip_frac']:.2f}  kl {row['train/approx_kl']:.4f}  "
            f"H {row['train/entropy']:.2f}  kappa {row['train/kappa']:.3f}  vloss {row['train/value_loss']:.3f}  "
            f"ev {row['gae/explained_variance']:.2f}  time " + " ".join(f"{k} {v:.1f}s" for k, v in times.items())
        )
        if iteration % args.save_every == 0 or iteration == args.iterations:
            run.save(
                iteration, model, state_mean=state_mean, state_std=state_std, rtg_scale=args.rtg_scale,
                eval_rtg=args.g_online, eval_context=args.c_online, dataset=args.env_id,
                dataset_source=pre.get("dataset_source"), pretrained_from=ckpt_file, env_steps=env_steps,
                n_policy_updates=n_policy_updates, replay=replay,
                **{key: part.state_dict() for key, part in saved.items() if key != "model_state"},
            )  # fmt: skip
    print(f"checkpoint: {run.checkpoint}")
    if args.capture_video:  # the first evaluation episode, rendered offscreen (common/video.py)
        video = record_episode(model, args.env_id, os.path.join(args.run_dir, "videos", "final.gif"), args.g_online,
                               args.c_online, state_mean, state_std, args.rtg_scale, args.seed + EVAL_SEED_OFFSET,
                               device)  # fmt: skip
        print(f"video: {video['path']} (return {video['return']:.1f}, {video['length']} steps)")
    run.finish()
