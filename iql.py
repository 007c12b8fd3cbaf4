"""IQL: the online Implicit Q-Learning baseline of the paper's Table 1, with the Decision Transformer as actor.

"Online Finetuning Decision Transformers with Pure RL Gradients" (Luo & Zhu), section 5 "Baselines":
"IQL (Kostrikov et al. 2021), a widely used offline RL algorithm for which we employ its online
variant"; appendix, first paragraph: "For the IQL baseline, we largely follow the implementation of
Yan et al. 2024, but set the number of pretraining steps to match those used by our methods and
other baselines." Yan et al.'s code (KaiYan289/RL_as_Vitamin_for_Online_Decision_Transformers,
``--rl_algo IQL``: trainer.py ``critic_step_stochastic_IQL`` and the IQL branch of
``train_step_stochastic``) keeps ODT's stochastic DT as the actor and adds an IQL critic:

- V(s) by expectile regression (expectile tau) toward min(Q1', Q2')(s, a) of the *target* twin Q at
  the data action; Q1, Q2 by MSE toward r + gamma (1 - done) V'(s'), V' the target V;
  Polyak targets (0.005); optionally a binary timestep input (their ``time_aware`` critic).
- The actor: sup_coeff * (ODT's NLL - temperature * entropy) + rl_coeff * AWR, with
  AWR = -mean over real positions of exp(beta (Q' - V)).clamp(max=100) * log pi(a | context).

The DT is pretrained by ``pretrain_dt.py`` (the pretraining every method shares; ``--pretrained-path``
or ``--pretrain-flags``), then the critic pretrains here on the offline data for as many steps as
the DT did (IQL's critic never queries the policy, so this equals Yan et al.'s interleaved
pretraining). Online, each iteration rolls out at the online RTG, relabels the RTG tokens with the
achieved returns (their replay does), pushes into a FIFO trajectory replay seeded with the best
offline trajectories (ODT's trajectory replay, common/replay.py, as odt_td3.py), and runs critic + actor
steps on length-proportional samples.

Implementation details, with where each comes from: docs/iql.md.

    python iql.py --env-id hopper-medium-v2                 # paper-size (slow on a CPU)
    python iql.py --env-id hopper-random-v2 --generated-steps 20000 --pretrain-flags="--num-updates 300 \
        --hidden-size 128 --n-layer 3 --n-head 1 --batch-size 64 --generated-steps 20000 --warmup-steps 300" \
        --batch-size 64 --updates-per-iter 30 --rollout-envs 4 --warmup-steps 400 --iterations 15   # CPU-sized
"""

from __future__ import annotations

import copy
import functools
import json
import math
import os
import random
import sys
import time
from dataclasses import asdict, dataclass
from typing import Optional

# Set before torch loads libgomp: its idle threads then sleep instead of spinning on the cores that another run, or
# the environments' physics threads, need (measured in docs/grpo_dt.md "Speed": two runs at once on 2 cores ran
# about 10x slower with libgomp's default spin). It changes no result; a value already in the environment is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch
import torch.nn as nn
import tyro

from common.checkpoint import check_diverged, check_finite, load_checkpoint
from common.datasets import DEFAULT_GENERATED_STEPS, load_trajectories, sample_segments
from common.envs import DatasetError, get_spec, transform_reward
from common.evaluation import check_protocol, evaluate, protocol_evaluations, score_metrics
from common.model import build_optimizer, entropy_dual_step, masked_mean, tanh_gaussian_entropy, tanh_gaussian_log_prob
from common.presets import IQL
from common.pretrain_cache import pretrained_checkpoint
from common.replay import (
    collect_iteration,
    flatten_replay,
    hindsight_relabel,
    prepare_offline,
    push_fifo,
    replay_for_checkpoint,
    replay_from_checkpoint,
    replay_row,
    seed_replay,
)
from common.runs import (
    Run,
    UserError,
    apply_learning_rate,
    check_args,
    check_checkpoint_file,
    prepare_run_dir,
    write_config,
)
from common.td3 import critic_mlp, polyak_update
from common.video import record_episode

PRESETS = IQL  # per-dataset values from Yan et al.'s code and IQL's own (common/presets.py, docs/iql.md)
EXP_ADV_MAX = 100.0  # Yan et al. (and Kostrikov et al.): exp(beta * advantage) is clamped at 100
EVAL_SEED_OFFSET = 10_000  # evaluation seeds are disjoint from the rollout seeds
# Divergence guard (docs/iql.md, "Divergence guard"): a run can diverge without a NaN, and is then as lost.
# Measured, iteration means of tiny hopper runs: entropy >= 0.2 nats, |Q1|, |V| <= 0.23 (bound 2.6e3); at learning
# rate 1e3: entropy -4.7e7 to -1.5e8 from the 1st iteration on; at critic learning rate 1e3: Q1 1.1e17, V 1e17
# after 4 critic pretraining steps.
MIN_ENTROPY_PER_DIM = -20.0
"""entropy estimate, nats per action dimension (20x below ODT's target -dim(A)): at log sigma's floor -5 it needs
every pre-tanh mean beyond |u| ~ 9, where float32's tanh is +-1: the policy has saturated"""
Q_BOUND_FACTOR = 10.0
"""|Q1| and |V| at most this many times max(|r|, 1) / (1 - gamma), a bound on any discounted return of the data"""


@dataclass
class Args:
    exp_name: str = "iql"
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
    """write a resumable checkpoint every this many iterations (and after critic pretraining, and at the end)"""
    resume: bool = False
    """continue run_dir's run from its checkpoint (replay, critic, targets, optimizers, RNG); with none, start it"""
    overwrite: bool = False
    """start a new run in a run_dir that holds one: deletes its config.json, metrics.jsonl and checkpoint.pt"""

    # Algorithm specific arguments
    env_id: str = "hopper-medium-v2"
    """D4RL dataset name; selects the environment and the preset"""
    dataset_path: Optional[str] = None
    """a D4RL-format HDF5 file to use instead of looking up the dataset (also passed to pretrain_dt.py)"""
    minari_download: bool = False
    """allow downloading the matching Minari dataset (needs network)"""
    download: bool = False
    """fetch D4RL's file for --env-id into D4RL's cache (~/.d4rl/datasets) first, unless it is there (needs network);
    the pretraining reads it there"""
    generated_steps: int = DEFAULT_GENERATED_STEPS
    """size of the generated stand-in for *-random-* names when no D4RL data is found"""
    pretrained_path: Optional[str] = None
    """checkpoint of pretrain_dt.py; without one, pretrain_dt.py runs first and its result is cached"""
    pretrain_flags: str = ""
    """extra flags for pretrain_dt.py when it runs here, written with '=': --pretrain-flags='--num-updates 300'"""
    iterations: int = 500
    """online iterations (paper: more than Yan et al. report, unspecified; an argument)"""
    critic_pretrain_steps: Optional[int] = None
    """critic steps on the offline data before the online phase (default: the DT checkpoint's update count)"""
    updates_per_iter: int = 300
    """critic steps per iteration, each followed by one actor step (Yan et al.: 300, actor interval 1 for IQL)"""
    batch_size: Optional[int] = None
    """segments per update (preset)"""
    eval_context: Optional[int] = None
    """context of online rollouts and evaluation (preset: 5, or 1 on hammer/door/AntMaze; capped at the DT's K)"""
    eval_rtg: Optional[float] = None
    """initial RTG of the evaluation episodes, raw reward units (preset)"""
    online_rtg: Optional[float] = None
    """initial RTG of the exploration rollouts, raw reward units (preset)"""
    replay_size: Optional[int] = None
    """FIFO replay in trajectories, seeded with the best offline ones (preset: 1000, 5000 Adroit, 2000 AntMaze)"""
    rollout_envs: int = 1
    """environments rolled out together per collection round (ODT: 1 trajectory per iteration)"""
    min_env_steps: Optional[int] = None
    """keep collecting rounds until this many new env steps this iteration (preset: 1000 on random, Adroit, AntMaze)"""
    learning_rate: Optional[float] = None
    """LAMB learning rate of the DT (preset: Yan et al.'s 1e-4, 1e-3 on walker2d)"""
    weight_decay: Optional[float] = None
    """LAMB weight decay of the DT (preset: Yan et al.'s 5e-4 hopper, 1e-3 walker2d, 1e-4 elsewhere)"""
    warmup_steps: int = 10_000
    """linear lr warmup over actor updates, counted from the DT checkpoint's pretraining updates (ODT: 10k)"""
    grad_clip: float = 0.25
    """gradient-norm clip of the DT (ODT, Yan et al.)"""
    dropout: float = 0.1
    """DT dropout online (Yan et al.'s code, like ODT's, never switches it off)"""
    sup_coeff: float = 0.0
    """weight of the supervised term NLL - temperature * entropy (0: pure IQL, see docs/iql.md detail 7)"""
    rl_coeff: float = 0.1
    """weight of the AWR term (Yan et al.: actor_rl_coeff 0.1)"""
    entropy_reg: bool = True
    """ODT's entropy term in the supervised loss and the temperature's dual step (Yan et al.: use_entropy_reg 1)"""
    temperature_lr: float = 1e-4
    """Adam learning rate of the log-temperature (ODT)"""
    expectile: Optional[float] = None
    """expectile tau of the V regression (preset: 0.7 MuJoCo, 0.9 Adroit/AntMaze)"""
    beta: Optional[float] = None
    """inverse temperature of the AWR weights exp(beta * (Q - V)) (preset: 3 MuJoCo, 10 Adroit/AntMaze)"""
    tau: float = 0.005
    """Polyak rate of the target critic (Yan et al.: IQL_tau 0.005)"""
    gamma: Optional[float] = None
    """critic discount (preset: 0.99, 0.998 AntMaze)"""
    critic_lr: Optional[float] = None
    """AdamW learning rate of the critic (preset: 1e-3 MuJoCo, 2e-4 Adroit/AntMaze)"""
    critic_weight_decay: float = 1e-2
    """AdamW weight decay of the critic (Yan et al. build AdamW without one: torch's default 0.01)"""
    critic_hidden: int = 256
    """width of the 2 hidden layers of each critic MLP (Yan et al.: 256)"""
    critic_layer_norm: Optional[bool] = None
    """parameter-free LayerNorm on the critic's hidden layers (default: off on MuJoCo, on elsewhere; Yan et al.)"""
    time_aware: bool = False
    """give V and Q the episode timestep as binary digits (Yan et al.'s critic_time_aware 2; default off, theirs 0)"""
    time_bits: int = 10
    """binary digits of the timestep input (Yan et al.: critic_time_dim 10)"""
    eval_every: int = 1
    """evaluate every this many iterations (project convention: every iteration)"""
    eval_episodes: int = 10
    """evaluation episodes (mean action, eval_rtg), batched"""
    protocol_context: Optional[int] = None
    """the study's common protocol: a second mean-action evaluation at this context (with --protocol-rtg; <= K)"""
    protocol_rtg: Optional[float] = None
    """the common protocol's target return, in raw reward units"""
    eval_stochastic: bool = False
    """also score the policy as its rollouts act (sampled), drawing from its own seeded generator"""
    capture_video: bool = False
    """if toggled, writes one evaluation episode of the final policy as a GIF to run_dir/videos/final.gif"""
    log_every: int = 100
    """print a progress line every this many critic pretraining steps"""

    # filled at runtime
    dataset_source: str = ""
    """where the data came from (set at runtime)"""
    context: int = 0
    """training context length K (set at runtime from the DT checkpoint)"""
    rtg_scale: float = 0.0
    """RTG scale (set at runtime from the DT checkpoint)"""


def resolve(args: Args) -> Args:
    """Fill every preset field the user left unset (the result is printed and logged)."""
    spec = get_spec(args.env_id)
    for key, value in PRESETS[args.env_id].items():
        if key != "pretrain_updates" and getattr(args, key) is None:
            setattr(args, key, value)
    if args.critic_layer_norm is None:
        args.critic_layer_norm = spec.domain != "mujoco"
    if args.run_dir is None:
        args.run_dir = os.path.join("runs", f"{args.env_id}__{args.exp_name}__{args.seed}")
    return args


def validate_args(args: Args) -> None:
    """Reject nonsense values once presets are resolved, before any work: one line each (UserError)."""
    check_args(
        args,
        positive=("iterations", "save_every", "generated_steps", "updates_per_iter", "batch_size", "eval_context",
                  "replay_size", "rollout_envs", "learning_rate", "warmup_steps", "grad_clip", "temperature_lr",
                  "beta", "critic_lr", "critic_hidden", "time_bits", "eval_every", "eval_episodes", "log_every"),
        non_negative=("critic_pretrain_steps", "min_env_steps", "weight_decay", "sup_coeff", "rl_coeff",
                      "critic_weight_decay"),
        unit_open=("expectile",),
        unit_half_open=("gamma", "tau"),
    )  # fmt: skip
    if not 0 <= args.dropout < 1:
        raise UserError(f"--dropout must be in [0, 1), got {args.dropout}")
    if args.pretrained_path is not None:  # the checkpoint decides these: one set otherwise is an error, not ignored
        check_checkpoint_file(args.pretrained_path, args=args, from_checkpoint=("context", "rtg_scale"))


def pretrain_flags_for(args: Args) -> str:
    """The flags pretrain_dt.py runs with: ``--pretrain-flags``, plus this run's data source where they omit it.

    So that the DT pretrains on the same data the critic and the replay use.
    """
    flags = args.pretrain_flags
    if args.dataset_path is not None and "--dataset-path" not in flags:
        flags = f"{flags} --dataset-path {args.dataset_path}".strip()
    if args.generated_steps != DEFAULT_GENERATED_STEPS and "--generated-steps" not in flags:
        flags = f"{flags} --generated-steps {args.generated_steps}".strip()
    return flags


# ALGO LOGIC: the pieces of IQL with a DT actor as plain functions, in the algorithm's order: the critic (pretrained
# here; the DT comes from pretrain_dt.py), online rollouts and the replay, the updates, the evaluation


def binarize_timesteps(timesteps: torch.Tensor, bits: int) -> torch.Tensor:
    """Timesteps [...] -> their ``bits`` binary digits, most significant first, float [..., bits].

    Yan et al.'s ``Critic.binarize`` (critic_time_aware 2); timesteps past 2^bits - 1 saturate at all ones.
    """
    t = timesteps.long().clamp(0, 2**bits - 1)
    shifts = torch.arange(bits - 1, -1, -1, device=t.device)  # [bits]: MSB first
    return ((t[..., None] >> shifts) & 1).float()


class IQLCritic(nn.Module):
    """Yan et al.'s ``VQ_Critic``: twin Q(s, a) and V(s) MLPs, 2 hidden layers of ``hidden``, ReLU.

    Optional parameter-free LayerNorm after each hidden Linear (theirs: on except MuJoCo), optional binary
    timestep input (``time_bits`` > 0) to Q and V alike.
    """

    def __init__(self, state_dim: int, act_dim: int, hidden: int = 256, layer_norm: bool = False, time_bits: int = 0):
        super().__init__()
        self.time_bits = time_bits
        self.q1 = critic_mlp(state_dim + act_dim + time_bits, hidden, layer_norm)
        self.q2 = critic_mlp(state_dim + act_dim + time_bits, hidden, layer_norm)
        self.v = critic_mlp(state_dim + time_bits, hidden, layer_norm)

    def _inputs(self, parts: list, timesteps) -> torch.Tensor:
        if self.time_bits:
            parts = parts + [binarize_timesteps(timesteps, self.time_bits)]
        return torch.cat(parts, dim=-1)

    def forward(self, states, actions, timesteps=None) -> tuple[torch.Tensor, torch.Tensor]:
        """states [..., obs], actions [..., act], timesteps [...] -> (Q1, Q2), each [...]."""
        x = self._inputs([states, actions], timesteps)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)

    def value(self, states, timesteps=None) -> torch.Tensor:
        """states [..., obs], timesteps [...] -> V [...]."""
        return self.v(self._inputs([states], timesteps)).squeeze(-1)


# ALGO LOGIC: online rollouts and the replay: ODT's trajectory replay (common/replay.py), as Yan et al.'s code keeps it


def online_rollouts(model, args: Args, state_mean, state_std, device, n_episodes: int) -> tuple[list, int]:
    """One iteration's exploration: rounds at online_rtg until ``min_env_steps`` new steps (``collect_iteration``),
    sampled from the stochastic DT, on raw rewards (the RTG tokens drop by them), with the true terminals (a time-out
    bootstraps). Returns (the trajectories, their steps)."""
    return collect_iteration(model, args.env_id, args.rollout_envs, args.min_env_steps, args.seed, n_episodes,
                             args.online_rtg, args.eval_context, state_mean, state_std, args.rtg_scale,
                             device)  # fmt: skip


def critic_rewards(rewards: np.ndarray, env_id: str) -> np.ndarray:
    """What IQL's critic learns from: the family's transformed rewards (``common.envs.transform_reward``), as Yan et
    al. wrap every environment in TransformReward; the RTG tokens stay raw, as the DT was pretrained on them."""
    return transform_reward(get_spec(env_id).family, rewards)


# ALGO LOGIC: the updates (Yan et al.'s trainer.py, IQL)


def expectile_loss(diff: torch.Tensor, expectile: float, mask: torch.Tensor) -> torch.Tensor:
    """IQL's asymmetric L2 (Kostrikov et al. 2021, Eq. 5): |tau - 1(u < 0)| * u^2, u = Q - V, mean over real positions.

    u > 0 (V below Q) weighs tau, u < 0 weighs 1 - tau, so tau > 0.5 pulls V toward an upper expectile of Q.
    """
    weight = torch.abs(expectile - (diff < 0).to(diff.dtype))
    return masked_mean(weight * diff**2, mask)


def q_target(rewards, terminals, next_v, gamma: float) -> torch.Tensor:
    """IQL's Q target r + gamma * (1 - done) * V'(s'); ``terminals`` marks true terminals (a time-out bootstraps)."""
    return rewards + gamma * (1.0 - terminals) * next_v


def iql_critic_loss(critic, critic_target, batch: dict, expectile: float, gamma: float):
    """Yan et al.'s ``critic_step_stochastic_IQL`` on one batch of windows; every real position is a transition.

    V regresses toward the target twin's min Q at the data action (expectile); Q1, Q2 toward
    r + gamma (1 - done) V_target(s'). Returns (loss = v_loss + q_loss, advantage Q' - V [B, K] detached, stats).
    """
    mask, t = batch["mask"], batch["timesteps"]
    with torch.no_grad():
        tq1, tq2 = critic_target(batch["states"], batch["actions"], t)
        target_q = torch.minimum(tq1, tq2)  # [B, K]
        # decision: the next state's timestep is t + 1 (Yan et al. pass t, the same step's)
        next_v = critic_target.value(batch["next_states"], t + 1)
        y = q_target(batch["rewards"], batch["terminals"], next_v, gamma)
    v = critic.value(batch["states"], t)
    advantage = target_q - v
    v_loss = expectile_loss(advantage, expectile, mask)
    q1, q2 = critic(batch["states"], batch["actions"], t)
    q_loss = masked_mean((q1 - y) ** 2 + (q2 - y) ** 2, mask)
    stats = {"v_loss": v_loss.detach(), "q_loss": q_loss.detach(), "q1": masked_mean(q1.detach(), mask),
             "v": masked_mean(v.detach(), mask)}  # fmt: skip
    return v_loss + q_loss, advantage.detach(), stats


def awr_weights(advantage: torch.Tensor, beta: float, max_weight: float = EXP_ADV_MAX) -> torch.Tensor:
    """IQL's advantage weights exp(beta * (Q - V)), clamped at ``max_weight`` (Yan et al.: 100), no gradient."""
    return torch.exp(beta * advantage.detach()).clamp(max=max_weight)


def awr_loss(log_prob: torch.Tensor, weights: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """-mean over real positions of w * log pi(a | context): log_prob, weights, mask [B, K]."""
    return -masked_mean(weights * log_prob, mask)


def iql_actor_loss(mu, log_std, actions, mask, advantage, temperature, args: Args):
    """sup_coeff * (NLL - temperature * H) + rl_coeff * AWR (Yan et al.'s train_step_stochastic, IQL branch).

    mu, log_std, actions [B, K, act]; mask, advantage [B, K]. The supervised term is ODT's loss_fn;
    the AWR term weighs the log-likelihood of the replay action at each real position by
    exp(beta * (Q' - V)) clamped at 100. Returns (loss, stats) with the entropy estimate for the dual step.
    """
    log_prob = tanh_gaussian_log_prob(mu, log_std, actions)  # [B, K], summed over action dimensions
    log_likelihood = masked_mean(log_prob, mask)
    entropy = masked_mean(tanh_gaussian_entropy(mu, log_std), mask)
    sup = -(log_likelihood + (temperature.detach() * entropy if args.entropy_reg else 0.0))
    weights = awr_weights(advantage, args.beta)  # advantage = Q'(s, a) - V(s) of the critic step
    rl = awr_loss(log_prob, weights, mask)
    loss = args.sup_coeff * sup + args.rl_coeff * rl
    stats = {"nll": -log_likelihood.detach(), "entropy": entropy.detach(), "awr_loss": rl.detach(),
             "awr_weight": masked_mean(weights, mask), "awr_clip_frac": masked_mean((weights >= EXP_ADV_MAX).float(),
                                                                                    mask)}  # fmt: skip
    return loss, entropy, stats


@dataclass
class Nets:
    """What trains, with its optimisers: the DT actor and the IQL critic with its Polyak target."""

    model: torch.nn.Module
    optimizer: torch.optim.Optimizer  # LAMB; Adam on biases and LayerNorm
    scheduler: torch.optim.lr_scheduler.LambdaLR
    temperature_optimizer: torch.optim.Optimizer
    critic: IQLCritic
    critic_target: IQLCritic
    critic_optimizer: torch.optim.Optimizer


def build_nets(model, args: Args, obs_dim: int, act_dim: int, pretrained_updates: int, device) -> Nets:
    """The DT's optimisers, and the IQL critic with its Polyak target and its AdamW."""
    optimizer = build_optimizer(model, args.learning_rate, args.weight_decay)
    # ODT keeps one warmup schedule over pretraining and finetuning: continue it where the DT's pretraining ended
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: min((pretrained_updates + step + 1) / args.warmup_steps, 1.0)
    )
    temperature_optimizer = torch.optim.Adam([model.log_temperature], lr=args.temperature_lr)
    critic = IQLCritic(obs_dim, act_dim, args.critic_hidden, args.critic_layer_norm,
                       args.time_bits if args.time_aware else 0).to(device)  # fmt: skip
    critic_target = copy.deepcopy(critic).requires_grad_(False)
    critic_optimizer = torch.optim.AdamW(critic.parameters(), lr=args.critic_lr, weight_decay=args.critic_weight_decay)
    return Nets(model, optimizer, scheduler, temperature_optimizer, critic, critic_target, critic_optimizer)


def nets_state(nets: Nets) -> dict:
    """The checkpoint's entries for ``nets`` beside the DT's weights."""
    return {"optimizer": nets.optimizer.state_dict(), "scheduler": nets.scheduler.state_dict(),
            "temperature_optimizer": nets.temperature_optimizer.state_dict(), "critic_state": nets.critic.state_dict(),
            "critic_target_state": nets.critic_target.state_dict(),
            "critic_optimizer": nets.critic_optimizer.state_dict()}  # fmt: skip


def load_nets(nets: Nets, ck: dict, args: Args) -> None:
    """Restore ``nets`` from a checkpoint, with this run's learning rates, not the saved ones."""
    nets.model.load_state_dict(ck["model_state"])
    nets.optimizer.load_state_dict(ck["optimizer"])
    nets.scheduler.load_state_dict(ck["scheduler"])
    nets.temperature_optimizer.load_state_dict(ck["temperature_optimizer"])
    nets.critic.load_state_dict(ck["critic_state"])
    nets.critic_target.load_state_dict(ck["critic_target_state"])
    nets.critic_optimizer.load_state_dict(ck["critic_optimizer"])
    apply_learning_rate(nets.optimizer, args.learning_rate, nets.scheduler)
    apply_learning_rate(nets.temperature_optimizer, args.temperature_lr)
    apply_learning_rate(nets.critic_optimizer, args.critic_lr)


def update_block(nets: Nets, flat: dict, n_steps: int, actor: bool, args: Args, rng, device, n_updates: int,
                 target_entropy: float) -> tuple[dict, int]:  # fmt: skip
    """``n_steps`` IQL critic steps, each on a new batch and (``actor``: online) followed by one actor step on that
    batch, then the target critic's Polyak step (Yan et al.'s train_iteration with actor interval 1 for IQL;
    pretraining passes actor=False). Returns (the block's mean statistics, the actor-update count after it)."""
    stats: dict[str, list] = {}
    model, critic = nets.model, nets.critic
    # the policy's gradient clip covers the optimizer's parameters, not the temperature (own optimizer and gradient)
    policy_params = [p for group in nets.optimizer.param_groups for p in group["params"]]
    model.train()
    for _ in range(n_steps):
        batch = sample_segments(flat, args.context, args.batch_size, rng, device)
        mask = batch["mask"]  # [B, K] True on real steps
        critic_loss, advantage, cstats = iql_critic_loss(critic, nets.critic_target, batch, args.expectile, args.gamma)
        check_finite(f"update {n_updates + 1}", critic_loss=critic_loss)
        nets.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        nets.critic_optimizer.step()
        cstats["critic_loss"] = critic_loss.detach()
        if actor:
            mu, log_std = model(batch["states"], batch["actions"], batch["rtg"], batch["timesteps"], mask)
            temperature = model.temperature
            loss, entropy, astats = iql_actor_loss(mu, log_std, batch["actions"], mask, advantage, temperature, args)
            nets.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(policy_params, args.grad_clip)
            check_finite(f"update {n_updates + 1}", actor_loss=loss, grad_norm=grad_norm)
            nets.optimizer.step()
            nets.scheduler.step()
            if args.entropy_reg:  # ODT's dual step: the temperature rises while H < -dim(A), falls while H > it
                entropy_dual_step(temperature, nets.temperature_optimizer, entropy, target_entropy)
            cstats.update(astats, actor_loss=loss.detach(), grad_norm=grad_norm, temperature=temperature.detach())
            n_updates += 1
        # Yan et al. update the target critic after each actor step; in IQL every critic step has one
        polyak_update(nets.critic_target, critic, args.tau)
        for k, v in cstats.items():
            stats.setdefault(k, []).append(float(v))
    return {f"train/{k}": float(np.mean(v)) for k, v in stats.items()}, n_updates


# ALGO LOGIC: evaluation


def divergence_bounds(stats: dict, target_entropy: float, critic_rewards: np.ndarray, gamma: float) -> dict:
    """``check_diverged``'s (value, low, high) for one iteration's logged statistics (None: not logged)."""
    q_bound = Q_BOUND_FACTOR * max(float(np.abs(critic_rewards).max(initial=0.0)), 1.0) / (1.0 - gamma)
    return {"train/entropy": (stats.get("train/entropy"), MIN_ENTROPY_PER_DIM * -target_entropy, None),
            "train/q1": (stats.get("train/q1"), -q_bound, q_bound),
            "train/v": (stats.get("train/v"), -q_bound, q_bound)}  # fmt: skip


if __name__ == "__main__":
    args = tyro.cli(Args)
    try:
        args = resolve(args)
        spec = get_spec(args.env_id)
        validate_args(args)
        prepare_run_dir(args, runtime=("dataset_source", "context", "rtg_scale", "eval_context",
                                       "critic_pretrain_steps"))  # refuses to lose a run  # fmt: skip
        offline, args.dataset_source = load_trajectories(
            args.env_id, args.dataset_path, args.minari_download, args.generated_steps, args.seed,
            download=args.download,
        )  # fmt: skip
        ckpt_file = pretrained_checkpoint(args.env_id, args.seed, pretrain_flags_for(args), args.pretrained_path,
                                          args.cuda)  # fmt: skip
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

    # ALGO LOGIC: the pretrained stochastic DT (its state statistics, RTG scale, context), the critic, optimizers
    model, pre = load_checkpoint(ckpt_file, device)
    if pre["dataset"] != args.env_id or not model.cfg.stochastic:
        sys.exit(f"error: {ckpt_file} is not a stochastic DT pretrained on {args.env_id} (it says {pre['dataset']})")
    if pre.get("dataset_source") != args.dataset_source:
        print(f"warning: the DT was pretrained on {pre.get('dataset_source')}, this run uses {args.dataset_source}")
    state_mean = np.asarray(pre["state_mean"], dtype=np.float32)
    state_std = np.asarray(pre["state_std"], dtype=np.float32)
    args.rtg_scale = float(pre["rtg_scale"])
    args.context = int(model.cfg.max_length)
    args.eval_context = min(args.eval_context, args.context)
    # the DT's pretraining length: what pretrain_dt.py recorded, else the preset (the length every method uses)
    pretrained_updates = int(pre.get("update", PRESETS[args.env_id]["pretrain_updates"]))
    updates_from = "checkpoint" if "update" in pre else "preset, not in the checkpoint"
    if args.critic_pretrain_steps is None:  # as many critic steps as the DT had (Yan et al. interleave them)
        args.critic_pretrain_steps = pretrained_updates
    model.set_dropout(args.dropout)
    if (problem := check_protocol(args.protocol_context, args.protocol_rtg, args.context)) is not None:
        sys.exit(f"error: {problem}")
    print("resolved config:", json.dumps(asdict(args)))
    write_config(args)  # the resolved configuration, logged, with the script that runs it (a resume checks it)
    print(f"pretrained checkpoint: {ckpt_file} ({pretrained_updates} updates ({updates_from}), "
          f"data {pre.get('dataset_source')})")  # fmt: skip
    nets = build_nets(model, args, spec.obs_dim, spec.act_dim, pretrained_updates, device)
    target_entropy = -float(spec.act_dim)  # ODT: -dim(A)
    critic_reward = functools.partial(critic_rewards, env_id=args.env_id)  # the flat replay's rewards
    prepare_offline(offline, args.rtg_scale)  # the RTG tokens come from the data's own (raw) rewards
    replay = seed_replay(offline, args.replay_size)
    env_steps, n_episodes, n_updates = 0, 0, 0

    # TRY NOT TO MODIFY: resume (replay, critic, targets, optimizers, RNG and counters included)
    start_iter, ck = run.start(rng, device)
    if ck is not None:
        load_nets(nets, ck, args)
        try:  # the offline trajectories come from this start's dataset (common/replay.py)
            replay = replay_from_checkpoint(ck["replay"], offline)
        except UserError as e:
            sys.exit(f"error: {e}")
        env_steps, n_episodes, n_updates = ck["env_steps"], ck["n_episodes"], ck["n_updates"]

    def save(iteration: int) -> None:  # after critic pretraining (iteration 0), then on the loop's schedule
        run.save(  # refuses non-finite weights (the last good checkpoint is kept)
            iteration, model, state_mean=state_mean, state_std=state_std, rtg_scale=args.rtg_scale,
            eval_rtg=args.eval_rtg, eval_context=args.eval_context, dataset=args.env_id,
            dataset_source=args.dataset_source, pretrained_from=ckpt_file, env_steps=env_steps,
            n_episodes=n_episodes, n_updates=n_updates, **nets_state(nets),
            replay=replay_for_checkpoint(replay, offline),  # the offline trajectories by index
        )  # fmt: skip

    def run_eval() -> dict:  # the mean-action score's eval/* row; a non-finite return stops the run
        returns, lengths = evaluate(model, args.env_id, args.eval_episodes, args.eval_rtg, args.eval_context,
                                    state_mean, state_std, args.rtg_scale, args.seed + EVAL_SEED_OFFSET,
                                    device)  # fmt: skip
        return score_metrics(returns, spec.normalized_score, f"update {n_updates}", lengths.mean())

    def protocol(iteration: int) -> dict:  # the study's common protocol, the sampled policy: no training RNG drawn
        return protocol_evaluations(
            model, args.env_id, spec.normalized_score, args.eval_episodes, args.seed + EVAL_SEED_OFFSET, iteration,
            state_mean, state_std, args.rtg_scale, device, args.protocol_context, args.protocol_rtg,
            (args.eval_context, args.online_rtg) if args.eval_stochastic else None, None, reward_fn=None,
        )  # fmt: skip

    # ALGO LOGIC: the pretrained DT's score, then critic pretraining on the offline data (the DT does not move)
    if ck is None:
        scores = run_eval()
        protocol_row = protocol(0)  # the pretrained DT, which critic pretraining does not move
        print(f"pretrained policy: normalized score {scores['eval/normalized_score']:.2f}, "
              f"return {scores['eval/return']:.1f}")  # fmt: skip
        t0 = time.time()
        flat = flatten_replay(offline, state_mean, state_std, critic_reward)
        done, pstats = 0, {}
        while done < args.critic_pretrain_steps:
            chunk = min(args.log_every, args.critic_pretrain_steps - done)
            pstats, n_updates = update_block(nets, flat, chunk, False, args, rng, device, n_updates, target_entropy)
            done += chunk
            print(f"critic pretrain {done}/{args.critic_pretrain_steps}  " + "  ".join(
                f"{k[6:]} {v:.4f}" for k, v in pstats.items()) + f"  ({time.time() - t0:.0f}s)")  # fmt: skip
        check_diverged("critic pretraining", **divergence_bounds(pstats, target_entropy, flat["rewards"],
                                                                 args.gamma))  # before row 0 and save(0)  # fmt: skip
        del flat
        run.log({"iteration": 0, "env_steps": 0, **scores, **pstats, "time/pretrain": time.time() - t0, **protocol_row})
        save(0)

    for iteration in range(start_iter + 1, args.iterations + 1):
        times = {}

        # ALGO LOGIC: exploration rollouts at online_rtg, rounds until at least min_env_steps new steps
        t0 = time.time()
        new_trajs, steps = online_rollouts(model, args, state_mean, state_std, device, n_episodes)
        n_episodes += len(new_trajs)
        new_trajs = [hindsight_relabel(t, args.rtg_scale) for t in new_trajs]  # Yan et al.'s replay relabels (ODT)
        replay = push_fifo(replay, new_trajs, args.replay_size)
        env_steps += steps
        times["rollouts"] = time.time() - t0

        # ALGO LOGIC: critic and actor steps on length-proportional samples of the replay
        t0 = time.time()
        flat = flatten_replay(replay, state_mean, state_std, critic_reward)
        stats, n_updates = update_block(nets, flat, args.updates_per_iter, True, args, rng, device, n_updates,
                                        target_entropy)  # fmt: skip
        check_diverged(f"iteration {iteration}", **divergence_bounds(stats, target_entropy, flat["rewards"],
                                                                      args.gamma))  # before any save  # fmt: skip
        times["updates"] = time.time() - t0

        # TRY NOT TO MODIFY: evaluation, logging and checkpoints
        row = {"iteration": iteration, "env_steps": env_steps, **replay_row(new_trajs, replay, flat), **stats}
        if iteration % args.eval_every == 0 or iteration == args.iterations:
            t0 = time.time()
            row.update(run_eval())
            times["eval"] = time.time() - t0
            row.update(protocol(iteration))
        row.update({f"time/{k}": v for k, v in times.items()})
        run.log(row)
        print(
            f"iter {iteration}/{args.iterations}  score {row.get('eval/normalized_score', math.nan):6.2f}  "
            f"return {row.get('eval/return', math.nan):8.1f}  env_steps {env_steps}  "
            f"rollout {row['rollout/return']:7.1f} ({len(new_trajs)} traj)  "
            + "  ".join(f"{k[6:]} {v:.4f}" for k, v in stats.items())
            + "  time "
            + " ".join(f"{k} {v:.1f}s" for k, v in times.items())
        )
        if iteration % args.save_every == 0 or iteration == args.iterations:
            save(iteration)
    print(f"checkpoint: {run.checkpoint}")
    if args.capture_video:  # the first evaluation episode, rendered offscreen (common/video.py)
        video = record_episode(model, args.env_id, os.path.join(args.run_dir, "videos", "final.gif"), args.eval_rtg,
                               args.eval_context, state_mean, state_std, args.rtg_scale, args.seed + EVAL_SEED_OFFSET,
                               device)  # fmt: skip
        print(f"video: {video['path']} (return {video['return']:.1f}, {video['length']} steps)")
    run.finish()
