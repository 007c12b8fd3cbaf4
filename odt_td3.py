"""ODT+TD3 and ODT: the two supervised online-DT baselines of the paper, in one script.

"Online Finetuning Decision Transformers with Pure RL Gradients" (Luo & Zhu) compares GRPO-DT and
PPO-DT against two online Decision Transformers that still learn with a supervised objective and
hindsight return relabeling (paper section 2, "Online finetuning of Decision Transformers"):

- ``--mode odt_td3`` (default): ODT+TD3 (Yan et al. 2024, "Reinforcement Learning Gradients as
  Vitamin for Online Finetuning Decision Transformers"). A *deterministic* DT trained with
  ``MSE(a_hat, a) + alpha * (-Q1(s, a_hat))`` over every real position of the context window,
  and a TD3 twin critic Q(s, a) whose target action comes from a Polyak copy of the DT applied to
  the context window shifted one step. Rollouts add Gaussian exploration noise. The critic is
  trained during offline pretraining too.
- ``--mode odt``: the Online Decision Transformer (Zheng et al. 2022). A stochastic (tanh-Gaussian)
  DT trained with the negative log-likelihood and an adaptive entropy temperature; no critic.

Each iteration: roll out trajectories at the online RTG (until at least ``min_env_steps`` new steps
on *-random-*, Adroit and AntMaze datasets), relabel their RTG tokens with the returns they achieved
(hindsight return relabeling, which section 3.1 of the paper argues against for importance-sampling
methods; these baselines have no importance ratio and keep it), push them into a FIFO replay of trajectories
seeded with the best offline trajectories (ODT's trajectory replay, common/replay.py, shared with iql.py), then
train on length-proportional samples of it.

The paper runs both baselines with Yan et al.'s code and its defaults, so every preset value is the
one of their published commands (KaiYan289/RL_as_Vitamin_for_Online_Decision_Transformers, readme.md,
get_args.py), their reward transform reaches the rollouts, the RTG tokens and the critic as in their
main.py, and online trajectories end with a terminal flag as in their evaluation.py.

Implementation details, with where each comes from: docs/odt_td3.md.

    python odt_td3.py --env-id hopper-random-v2                 # ODT+TD3, paper-size (slow on a CPU)
    python odt_td3.py --env-id hopper-random-v2 --mode odt      # ODT
    python odt_td3.py --env-id hopper-random-v2 --generated-steps 20000 --hidden-size 64 --n-layer 2 \
        --n-head 1 --batch-size 64 --warmup-steps 100 --pretrain-updates 300 \
        --actor-steps 30 --iterations 20                   # CPU-sized: minutes (docs/odt_td3.md, Results)
"""

from __future__ import annotations

import copy
import json
import os
import random
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Literal, Optional

# Set before torch loads libgomp: its idle threads then sleep instead of spinning on the cores that another run, or
# the environments' physics threads, need (measured in docs/grpo_dt.md "Speed": two runs at once on 2 cores ran
# about 10x slower with libgomp's default spin). It changes no result; a value already in the environment is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch
import tyro

from common.checkpoint import check_diverged, check_finite, load_checkpoint
from common.datasets import load_trajectories, sample_segments, state_mean_std
from common.envs import DatasetError, get_spec, transform_reward
from common.evaluation import check_protocol, protocol_evaluations, score_metrics
from common.model import (
    DecisionTransformer,
    DTConfig,
    build_optimizer,
    entropy_dual_step,
    masked_mean,
    tanh_gaussian_entropy,
    tanh_gaussian_log_prob,
)
from common.presets import ODT_TD3
from common.replay import (
    collect_iteration,
    collect_trajectories,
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
    flag,
    prepare_run_dir,
    write_config,
)
from common.td3 import TwinCritic, polyak_update, td3_target
from common.video import record_episode

PRESETS = ODT_TD3  # Yan et al.'s published per-dataset commands, one row per dataset name (common/presets.py)
# Their main.py (Experiment.__init__): reward_scale, the RTG scale, is 1.0 when the name contains pen, hammer
# (or relocate, maze2d) and 0.001 otherwise (MuJoCo, door, AntMaze). It multiplies the transformed rewards.
RTG_SCALE_BY_FAMILY = {"pen": 1.0, "hammer": 1.0}
DEFAULT_RTG_SCALE = 1e-3
EVAL_SEED_OFFSET = 10_000  # evaluation seeds are disjoint from the rollout seeds
# Divergence guard (docs/odt_td3.md, "Divergence guard"): a run can diverge without a NaN, and is then as lost.
# Measured, iteration means of tiny ODT runs: entropy >= -0.4 nats; at learning rate 1e3: entropy -1.1e7 to
# -1.1e8 from the 1st iteration on. ODT+TD3's actor is deterministic (tanh-bounded actions, no entropy logged)
# and its critic at learning rate 1e3 overflows to inf within 3 steps (the finite check stops it).
MIN_ENTROPY_PER_DIM = -20.0
"""entropy estimate, nats per action dimension (20x below ODT's target -dim(A)): at log sigma's floor -5 it needs
every pre-tanh mean beyond |u| ~ 9, where float32's tanh is +-1: the policy has saturated"""
# With --pretrained-path the checkpoint decides these (filled from it, recorded so); a flag setting one to another
# value is an error naming both: a run that silently used another model would be reported as the one asked for.
FROM_CHECKPOINT = ("hidden_size", "n_layer", "n_head", "context", "rtg_scale")
# What shapes the pretraining (the data, the networks, every update of it, its seed): a run started --pretraining-from
# another run's checkpoint must have these as that run had them, or it would not be the run it reports. The online
# phase's own values (--learning-rate, --alpha, --batch-size, the rollouts, the evaluation, --seed) may differ.
PRETRAINING_FLAGS = ("mode", "env_id", "dataset_path", "generated_steps", "hidden_size", "n_layer", "n_head", "context",
                     "rtg_scale", "dropout", "activation", "init_temperature", "temperature_lr", "pretrain_updates",
                     "pretrain_learning_rate", "pretrain_batch_size", "pretrain_seed", "pretrain_alpha",
                     "actor_update_interval", "warmup_steps", "grad_clip", "weight_decay", "policy_noise", "noise_clip",
                     "tau", "gamma", "critic_lr", "critic_weight_decay", "critic_hidden")  # fmt: skip


@dataclass
class Args:
    exp_name: Optional[str] = None
    """name of this experiment (part of the run name; default: the mode)"""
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
    """write a resumable checkpoint every this many iterations (and after pretraining, and at the end)"""
    resume: bool = False
    """continue run_dir's run from its checkpoint; with no checkpoint there yet, start the run there.
    Flags must match its config.json except iterations, save/eval frequency, tracking and learning rates"""
    overwrite: bool = False
    """start a new run in a run_dir that holds one: deletes its config.json, metrics.jsonl and checkpoint.pt"""

    # Algorithm specific arguments
    mode: Literal["odt_td3", "odt"] = "odt_td3"
    """odt_td3: deterministic DT + TD3 critic (Yan et al. 2024); odt: stochastic DT, NLL + entropy (Zheng et al.)"""
    env_id: str = "hopper-medium-v2"
    """D4RL dataset name; selects the environment and the preset"""
    dataset_path: Optional[str] = None
    """a D4RL-format HDF5 file to use instead of looking up the dataset"""
    minari_download: bool = False
    """allow downloading the matching Minari dataset (needs network)"""
    download: bool = False
    """fetch D4RL's file for --env-id into D4RL's cache (~/.d4rl/datasets) first, unless it is there (needs network)"""
    generated_steps: int = 1_000_000
    """size of the generated stand-in for *-random-* names when no D4RL data is found"""
    pretrained_path: Optional[str] = None
    """odt mode only: a checkpoint of pretrain_dt.py to finetune (without one, pretraining runs here)"""
    pretraining_from: Optional[str] = None
    """the checkpoint of an odt_td3.py run made with --pretrain-seed and saved after its pretraining (e.g. one with
    --iterations 0): start from its DT, critic, targets and optimizers instead of pretraining again. Its pretraining
    flags must be this run's (PRETRAINING_FLAGS; an error names any that differ): the run is then bitwise the one
    that pretrains itself, so runs of several --seed pretrain once"""
    iterations: int = 500
    """online iterations (ODT's outer loop; paper: more than Yan et al. report, unspecified; an argument); 0:
    pretrain, evaluate, save and stop"""
    pretrain_updates: Optional[int] = None
    """actor updates of offline pretraining (preset: ODT's, e.g. 5000 on hopper)"""
    pretrain_learning_rate: Optional[float] = None
    """LAMB learning rate of the DT during pretraining (default: --learning-rate)"""
    pretrain_batch_size: Optional[int] = None
    """segments per pretraining update (default: --batch-size)"""
    pretrain_seed: Optional[int] = None
    """seed of the networks' initialisation, the pretraining and a generated stand-in; the online phase is then
    reseeded with --seed, so runs of several --seed share one pretraining (default: --seed, one stream)"""
    actor_steps: int = 300
    """policy updates per iteration (their --num_updates_per_online_iter 300)"""
    actor_update_interval: Optional[int] = None
    """odt_td3: critic updates per actor update, online and in pretraining (preset: 2, 1 on Adroit/AntMaze)"""
    batch_size: Optional[int] = None
    """segments per update (preset)"""
    context: Optional[int] = None
    """training context length K (preset)"""
    eval_context: Optional[int] = None
    """context of online rollouts and evaluation (preset: their --eval_context_length; capped at context)"""
    eval_rtg: Optional[float] = None
    """initial RTG of the evaluation episodes, in transformed-reward units (preset)"""
    online_rtg: Optional[float] = None
    """initial RTG of the exploration rollouts, in transformed-reward units (preset)"""
    rtg_scale: Optional[float] = None
    """RTG scale on the transformed rewards (their main.py: 1 on pen and hammer, 1e-3 elsewhere)"""
    replay_size: Optional[int] = None
    """FIFO replay in trajectories, seeded with the best offline ones (preset: 1000; 5000 Adroit, 2000 AntMaze)"""
    rollout_envs: int = 1
    """environments rolled out together per collection round (ODT: 1 trajectory per iteration)"""
    min_env_steps: Optional[int] = None
    """keep collecting rounds until this many new env steps this iteration (preset: 1000 on random datasets)"""
    learning_rate: Optional[float] = None
    """LAMB learning rate of the DT (preset: 1e-4; walker2d 1e-3)"""
    weight_decay: Optional[float] = None
    """LAMB weight decay (preset: 5e-4 hopper; 1e-3 walker2d; 1e-4 ant, Adroit, AntMaze)"""
    warmup_steps: int = 10_000
    """linear learning-rate warmup over actor updates, pretraining and online together (ODT)"""
    grad_clip: float = 0.25
    """gradient-norm clip of the DT (ODT)"""
    dropout: float = 0.1
    """DT dropout, pretraining and online (ODT's code never switches it off)"""
    hidden_size: int = 512
    """DT embedding width (paper: 512)"""
    n_layer: int = 4
    """DT layers (paper: 4)"""
    n_head: int = 4
    """DT attention heads (paper: 4)"""
    activation: Literal["relu", "silu"] = "relu"
    """DT MLP activation (their GPT-2 --activation_function relu; the paper's SiLU is for its own methods)"""
    init_temperature: float = 0.1
    """odt mode: initial entropy temperature (ODT)"""
    temperature_lr: float = 1e-4
    """odt mode: Adam learning rate of the log-temperature (ODT)"""
    alpha: float = 0.1
    """odt_td3 mode: weight of the RL term -Q1(s, a_hat) in the online actor loss (ODT+TD3: 0.1; odt mode: 0)"""
    pretrain_alpha: Optional[float] = None
    """odt_td3 mode: weight of -Q1 during pretraining (preset: 0.1 AntMaze, 0 otherwise)"""
    exploration_noise: float = 0.1
    """odt_td3 mode: std of the Gaussian noise added to rollout actions, then clipped to [-1, 1] (ODT+TD3)"""
    policy_noise: float = 0.2
    """TD3 target-policy smoothing noise std"""
    noise_clip: float = 0.5
    """TD3 smoothing noise clip"""
    tau: float = 0.005
    """Polyak rate of the target DT and target critic"""
    gamma: Optional[float] = None
    """critic discount (preset: 0.99, 0.998 AntMaze)"""
    critic_lr: Optional[float] = None
    """AdamW learning rate of the critic (preset: 1e-3 MuJoCo, 2e-4 Adroit/AntMaze)"""
    critic_weight_decay: float = 1e-2
    """AdamW weight decay of the critic (their main.py: AdamW with torch's default, 0.01)"""
    critic_hidden: int = 256
    """critic MLP width, 2 hidden layers (ODT+TD3: 256)"""
    eval_every: int = 1
    """evaluate every this many iterations (project convention: every iteration; ODT: 10)"""
    eval_episodes: int = 10
    """evaluation episodes (mean/deterministic action, eval_rtg), batched"""
    protocol_context: Optional[int] = None
    """the study's common protocol: a second mean-action evaluation at this context (with --protocol-rtg; <= K)"""
    protocol_rtg: Optional[float] = None
    """the common protocol's target return, in raw reward units"""
    eval_stochastic: bool = False
    """also score the policy as its rollouts act (ODT samples; ODT+TD3 adds its exploration noise to the mean
    action), every draw from the evaluation's own seeded generator"""
    capture_video: bool = False
    """if toggled, writes one evaluation episode of the final policy as a GIF to run_dir/videos/final.gif"""
    log_every: int = 100
    """print a progress line every this many pretraining updates"""
    pretrain_save_every: int = 1000
    """write a resumable checkpoint every this many pretraining updates (a killed pretraining continues there)"""

    # filled at runtime
    dataset_source: str = ""
    """where the data came from (set at runtime)"""


def resolve(args: Args) -> Args:
    """Fill every preset field the user left unset (the result is printed and logged)."""
    spec = get_spec(args.env_id)
    for key, value in PRESETS[args.env_id].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.rtg_scale is None:
        args.rtg_scale = RTG_SCALE_BY_FAMILY.get(spec.family, DEFAULT_RTG_SCALE)
    if args.context > 0:  # (a context of 0 is validate_args' one-line error, not a capped eval context)
        args.eval_context = min(args.eval_context, args.context)
    if args.mode == "odt":
        args.alpha, args.pretrain_alpha = 0.0, 0.0  # ODT = alpha 0, no critic
    pretraining = (args.pretrain_learning_rate, args.pretrain_batch_size, args.pretrain_seed)
    if args.pretrained_path is not None and any(v is not None for v in pretraining):
        raise UserError("--pretrain-learning-rate, --pretrain-batch-size and --pretrain-seed set the pretraining "
                        "here; with --pretrained-path there is none")  # fmt: skip
    if args.pretrain_learning_rate is None:
        args.pretrain_learning_rate = args.learning_rate
    if args.pretrain_batch_size is None:
        args.pretrain_batch_size = args.batch_size
    if args.exp_name is None:
        args.exp_name = args.mode
    if args.run_dir is None:
        args.run_dir = os.path.join("runs", f"{args.env_id}__{args.exp_name}__{args.seed}")
    return args


def validate_args(args: Args) -> None:
    """Reject nonsense values once presets are resolved, before any work: one line each (UserError)."""
    check_args(
        args,
        positive=("save_every", "generated_steps", "actor_steps", "batch_size", "context",
                  "eval_context", "rtg_scale", "replay_size", "rollout_envs", "learning_rate", "warmup_steps",
                  "grad_clip", "hidden_size", "n_layer", "n_head", "init_temperature", "temperature_lr", "critic_lr",
                  "critic_hidden", "eval_every", "eval_episodes", "log_every", "pretrain_save_every",
                  "actor_update_interval"),
        non_negative=("iterations", "pretrain_updates", "min_env_steps", "weight_decay", "alpha", "pretrain_alpha",
                      "exploration_noise", "policy_noise", "noise_clip", "critic_weight_decay"),
        unit_half_open=("gamma", "tau"),
        multiple_of=(("hidden_size", "n_head"),),
    )  # fmt: skip
    # after the online values they default to, so that a bad --batch-size or --learning-rate is one line, not two
    check_args(args, positive=("pretrain_learning_rate", "pretrain_batch_size"))
    if not 0 <= args.dropout < 1:
        raise UserError(f"--dropout must be in [0, 1), got {args.dropout}")
    if args.eval_stochastic and args.mode == "odt_td3" and args.exploration_noise == 0:
        raise UserError(
            "--eval-stochastic scores ODT+TD3's exploration noise; with --exploration-noise 0 there is none"
        )
    if args.pretrained_path is not None and args.mode != "odt":
        raise UserError("--pretrained-path is for --mode odt (ODT+TD3 pretrains its critic here, with the DT)")
    if args.pretraining_from is not None:
        check_pretraining_source(args)
    if args.pretrained_path is not None and (spec := get_spec(args.env_id)).domain != "mujoco":
        raise UserError(f"--pretrained-path: pretrain_dt.py trains on raw rewards, ODT on {spec.family} on "
                        "transformed ones (reward_transform); pretrain here instead")  # fmt: skip
    if args.pretrained_path is not None:  # the checkpoint decides these: one set otherwise is an error, not ignored
        check_checkpoint_file(args.pretrained_path, args=args, from_checkpoint=FROM_CHECKPOINT)


def check_pretraining_source(args: Args) -> dict:
    """UserError unless --pretraining-from is the checkpoint of a finished odt_td3.py pretraining made with
    --pretrain-seed and with this run's PRETRAINING_FLAGS; returns that checkpoint."""
    path = args.pretraining_from
    if args.pretrained_path is not None:
        raise UserError("--pretrained-path and --pretraining-from both give the run its pretrained DT: pass one")
    ck = check_checkpoint_file(path, what="--pretraining-from")
    saved = ck.get("args")
    if not isinstance(saved, dict) or "pretrain_alpha" not in saved or ck.get("iteration") != 0:
        raise UserError(f"--pretraining-from {path} is not an odt_td3.py checkpoint saved after its pretraining "
                        "(iteration 0; a run with --iterations 0 saves one)")  # fmt: skip
    if "pretrain_done" in ck:
        raise UserError(f"--pretraining-from {path}: its pretraining stopped at update {ck['pretrain_done']} of "
                        f"{saved['pretrain_updates']}; --resume that run to finish it first")  # fmt: skip
    if saved["pretrain_seed"] is None:
        raise UserError(f"--pretraining-from {path} was pretrained without --pretrain-seed: its random stream runs on "
                        "into its own online phase, so no other run can continue from its pretraining")  # fmt: skip
    mine = json.loads(json.dumps(asdict(args)))  # as the checkpoint's args hold them (a tuple is a list)
    differ = [name for name in PRETRAINING_FLAGS if saved.get(name) != mine.get(name)]
    if differ:
        raise UserError(
            f"--pretraining-from {path} was pretrained with other flags than this run's: "
            + ", ".join(f"{flag(k)} {saved.get(k)!r} there, {mine.get(k)!r} here" for k in differ)
        )
    return ck


# ALGO LOGIC: the pieces of ODT / ODT+TD3 as plain functions, in the algorithm's order: pretraining (data, networks),
# online rollouts and the replay, the updates, the evaluation


def critic_uses_layer_norm(env_id: str) -> bool:
    """ODT+TD3: parameter-free LayerNorm on every hidden layer of the critic, except on MuJoCo."""
    return get_spec(env_id).domain != "mujoco"


def reward_transform(rewards: np.ndarray, env_id: str) -> np.ndarray:
    """Their per-environment reward transform (``common.envs.transform_reward``) on float32 rewards.

    Their main.py applies it to the offline data (``_load_dataset``) and wraps every environment in
    ``TransformReward``, so the rollouts' rewards, the RTG tokens and the critic see it; only the logged
    returns and normalised scores use the raw rewards (``raw_rewards``).
    """
    return transform_reward(get_spec(env_id).family, np.asarray(rewards, np.float32))  # float32, as their data


def build_model(args: Args, spec, offline: list[dict], device) -> tuple[DecisionTransformer, np.ndarray, np.ndarray]:
    """The DT (deterministic for ODT+TD3, stochastic for ODT) and its state mean and std, fixed for the run (ODT).

    A fresh DT normalises by the offline data; a pretrain_dt.py checkpoint (--pretrained-path) brings its own
    statistics, and its shape, RTG scale and context fill args (FROM_CHECKPOINT). One this script cannot finetune
    is a UserError.
    """
    if args.pretrained_path is None:
        state_mean, state_std = state_mean_std(offline)
        cfg = DTConfig(state_dim=spec.obs_dim, act_dim=spec.act_dim, hidden_size=args.hidden_size, n_layer=args.n_layer,
                       n_head=args.n_head, dropout=args.dropout, max_length=args.context,
                       stochastic=args.mode == "odt", max_ep_len=spec.max_episode_steps,
                       init_temperature=args.init_temperature, activation=args.activation)  # fmt: skip
        return DecisionTransformer(cfg).to(device), state_mean, state_std
    model, pre = load_checkpoint(args.pretrained_path, device)
    if pre["dataset"] != args.env_id or not model.cfg.stochastic:
        raise UserError(f"{args.pretrained_path} is not a stochastic DT pretrained on {args.env_id}")
    if model.cfg.backbone != "dt":  # ODT's hindsight RTG targets are the DT's return tokens
        raise UserError(f"{args.pretrained_path} holds a {model.cfg.backbone} model; ODT(+TD3) finetunes DTs only")
    if model.cfg.activation != args.activation:
        raise UserError(f"{args.pretrained_path} uses {model.cfg.activation}, ODT's GPT-2 uses {args.activation}; "
                        f"pass --activation {model.cfg.activation} to finetune it anyway")  # fmt: skip
    args.rtg_scale = float(pre["rtg_scale"])
    args.context = int(model.cfg.max_length)
    args.eval_context = min(args.eval_context, args.context)
    args.hidden_size, args.n_layer, args.n_head = model.cfg.hidden_size, model.cfg.n_layer, model.cfg.n_head
    model.set_dropout(args.dropout)
    return model, np.asarray(pre["state_mean"], dtype=np.float32), np.asarray(pre["state_std"], dtype=np.float32)


@dataclass
class Nets:
    """What trains, with its optimisers: the DT (both modes) and ODT+TD3's critic side (None in ODT mode)."""

    model: DecisionTransformer
    optimizer: torch.optim.Optimizer  # LAMB; Adam on biases and LayerNorm
    scheduler: torch.optim.lr_scheduler.LambdaLR  # ODT's linear warmup over actor updates
    temperature_optimizer: torch.optim.Optimizer
    critic: Optional[TwinCritic] = None
    critic_target: Optional[TwinCritic] = None
    target_model: Optional[DecisionTransformer] = None  # the Polyak copy of the DT: TD3's target policy
    critic_optimizer: Optional[torch.optim.Optimizer] = None


def build_nets(model, args: Args, obs_dim: int, act_dim: int, device) -> Nets:
    """The DT's optimisers (at the pretraining's rate), and in ODT+TD3 mode the critic, its target, the target DT."""
    optimizer = build_optimizer(model, args.pretrain_learning_rate, args.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: min((step + 1) / args.warmup_steps, 1.0))
    nets = Nets(model, optimizer, scheduler, torch.optim.Adam([model.log_temperature], lr=args.temperature_lr))
    if args.mode == "odt_td3":
        nets.critic = TwinCritic(obs_dim, act_dim, args.critic_hidden, critic_uses_layer_norm(args.env_id)).to(device)
        nets.critic_target = copy.deepcopy(nets.critic).requires_grad_(False)
        nets.target_model = copy.deepcopy(model).requires_grad_(False).eval()
        nets.critic_optimizer = torch.optim.AdamW(nets.critic.parameters(), lr=args.critic_lr,
                                                  weight_decay=args.critic_weight_decay)  # fmt: skip
    return nets


def nets_state(nets: Nets) -> dict:
    """The checkpoint's entries for ``nets`` beside the DT's weights (the critic side's are None in ODT mode)."""

    def state(x):
        return None if x is None else x.state_dict()

    return {"optimizer": nets.optimizer.state_dict(), "scheduler": nets.scheduler.state_dict(),
            "temperature_optimizer": nets.temperature_optimizer.state_dict(), "critic_state": state(nets.critic),
            "critic_target_state": state(nets.critic_target), "target_model_state": state(nets.target_model),
            "critic_optimizer": state(nets.critic_optimizer)}  # fmt: skip


def load_nets(nets: Nets, ck: dict, args: Args) -> None:
    """Restore ``nets`` from a checkpoint, with this run's learning rates, not the saved ones."""
    nets.model.load_state_dict(ck["model_state"])
    nets.optimizer.load_state_dict(ck["optimizer"])
    nets.scheduler.load_state_dict(ck["scheduler"])
    nets.temperature_optimizer.load_state_dict(ck["temperature_optimizer"])
    if nets.critic is not None:
        nets.critic.load_state_dict(ck["critic_state"])
        nets.critic_target.load_state_dict(ck["critic_target_state"])
        nets.target_model.load_state_dict(ck["target_model_state"])
        nets.critic_optimizer.load_state_dict(ck["critic_optimizer"])
        apply_learning_rate(nets.critic_optimizer, args.critic_lr)
    apply_learning_rate(nets.optimizer, args.learning_rate, nets.scheduler)
    apply_learning_rate(nets.temperature_optimizer, args.temperature_lr)


# ALGO LOGIC: online rollouts and the replay: ODT's trajectory replay (common/replay.py, their main.py online_tuning)


def online_rollouts(model, args: Args, state_mean, state_std, device, rng, n_episodes: int) -> tuple[list, int]:
    """One iteration's exploration: rounds at online_rtg until ``min_env_steps`` new steps (``collect_iteration``),
    acting as ODT (the stochastic DT samples) or ODT+TD3 (its action + N(0, exploration_noise^2), clipped to [-1, 1])
    act, on transformed rewards (their TransformReward wrapper), each trajectory's last step terminal whether it
    terminated or timed out (their evaluation.py: ``terminals[-1] = 1``). Returns (the trajectories, their steps)."""
    return collect_iteration(model, args.env_id, args.rollout_envs, args.min_env_steps, args.seed, n_episodes,
                             args.online_rtg, args.eval_context, state_mean, state_std, args.rtg_scale, device,
                             exploration_noise=args.exploration_noise, rng=rng,
                             reward_fn=lambda r: reward_transform(r, args.env_id), end_terminal=True)  # fmt: skip


# ALGO LOGIC: the updates (their trainer.py)


def shifted_window(batch: dict, rtg_scale: float) -> dict:
    """The context window one step later: position t of the result holds step t+1 of the batch's window.

    ODT+TD3's target action for the transition at position t is the target DT's prediction at the
    newest step of the window that ends one step later, so one forward over this shifted window
    gives the next action of every position at once. Positions 0..K-2 move left by one; the new
    last position is the next step of the newest one: its next observation, the RTG token minus
    rtg_scale * reward (exact for relabeled RTGs), and a zero action token, which the prediction at
    that state token cannot see (causal mask).
    """
    m = batch["mask"]
    return {
        "states": torch.cat([batch["states"][:, 1:], batch["next_states"][:, -1:]], 1),  # [B, K, obs]
        "actions": torch.cat([batch["actions"][:, 1:], torch.zeros_like(batch["actions"][:, -1:])], 1),
        "rtg": torch.cat([batch["rtg"][:, 1:], batch["rtg"][:, -1:] - rtg_scale * batch["rewards"][:, -1:, None]], 1),
        "timesteps": torch.cat([batch["timesteps"][:, 1:], batch["timesteps"][:, -1:] + 1], 1),
        "mask": torch.cat([m[:, 1:], torch.ones_like(m[:, -1:])], 1),
    }


def critic_step(critic, critic_target, critic_optimizer, target_model, batch: dict, rtg_scale: float, gamma: float,
                policy_noise: float, noise_clip: float, noise: Optional[torch.Tensor] = None,
                where: str = "a critic step") -> dict:  # fmt: skip
    """One TD3 critic update on a batch of context windows (their trainer.py ``critic_step_stochastic_TD3``).

    Every real position t of the window is a transition (s_t, a_t, r_t, d_t, s_{t+1}); its target action
    is the target DT's prediction at position t of the window shifted one step (``shifted_window``), and
    y_t = r_t + gamma (1 - d_t) min(Q1', Q2')(s_{t+1}, smoothed a'). Loss: mean over real positions of
    (Q1 - y)^2 + (Q2 - y)^2. ``noise`` (standard normal, shaped like the actions) is drawn when not given.
    Returns the loss, mean Q1, and the targets y [B, K] (for tests and logging).
    """
    mask = batch["mask"]  # [B, K] True on real steps
    with torch.no_grad():
        nxt = shifted_window(batch, rtg_scale)
        next_actions = target_model(nxt["states"], nxt["actions"], nxt["rtg"], nxt["timesteps"], nxt["mask"])
        if noise is None:
            noise = torch.randn_like(next_actions)
        y = td3_target(critic_target, nxt["states"], next_actions, batch["rewards"], batch["terminals"], gamma,
                       policy_noise, noise_clip, noise)  # [B, K]  # fmt: skip
    q1, q2 = critic(batch["states"], batch["actions"])  # [B, K] each
    loss = masked_mean((q1 - y) ** 2 + (q2 - y) ** 2, mask)
    critic_optimizer.zero_grad(set_to_none=True)
    loss.backward()
    check_finite(where, critic_loss=loss)  # before the step: a NaN never reaches the weights
    critic_optimizer.step()
    return {"critic_loss": loss.item(), "q1": float(masked_mean(q1.detach(), mask)), "y": y}


def odt_td3_actor_loss(critic, states, pred_actions, target_actions, mask, alpha: float):
    """ODT+TD3's actor loss: MSE(a_hat, a) + alpha * (-Q1(s, a_hat)), both over every real position.

    states [B, K, obs], pred_actions / target_actions [B, K, act], mask [B, K]. The MSE is the
    mean over real positions and action dimensions (DT's convention). Returns (loss, mse, q1 mean).
    """
    mse = masked_mean(((pred_actions - target_actions) ** 2).mean(-1), mask)
    if alpha == 0.0:
        return mse, mse, torch.zeros(())
    q1 = masked_mean(critic(states, pred_actions)[0], mask)
    return mse - alpha * q1, mse, q1


def optimizer_params(optimizer: torch.optim.Optimizer) -> list[torch.Tensor]:
    """The parameters an optimizer updates: the ones its gradient-norm clip covers (not the temperature)."""
    return [p for group in optimizer.param_groups for p in group["params"]]


def td3_actor_step(model, critic, optimizer, scheduler, batch: dict, alpha: float, grad_clip: float,
                   where: str = "an actor step") -> dict:  # fmt: skip
    """One ODT+TD3 actor update: MSE(a_hat, a) + alpha * (-Q1(s, a_hat)) (their ``train_step_stochastic``).

    Only the DT moves: the critic is frozen during this backward. The gradient-norm clip covers the
    optimizer's parameters. Returns the loss, the MSE and the mean Q1(s, a_hat).
    """
    mask = batch["mask"]
    pred = model(batch["states"], batch["actions"], batch["rtg"], batch["timesteps"], mask)  # [B, K, act]
    critic.requires_grad_(False)
    loss, mse, q1 = odt_td3_actor_loss(critic, batch["states"], pred, batch["actions"], mask, alpha)
    critic.requires_grad_(True)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(optimizer_params(optimizer), grad_clip)
    check_finite(where, actor_loss=loss, grad_norm=grad_norm)
    optimizer.step()
    scheduler.step()
    return {"actor_loss": loss.item(), "mse": mse.item(), "q1_actor": float(q1.detach())}


def odt_actor_step(model, optimizer, scheduler, temperature_optimizer, batch: dict, target_entropy: float,
                   grad_clip: float, where: str = "an actor step") -> dict:  # fmt: skip
    """One ODT update: -(log-likelihood + temperature.detach() * H), then the temperature's dual step.

    ODT's loss (Zheng et al. 2022): mean log-likelihood of the replay actions over real positions and a
    1-sample entropy estimate. The dual step raises the temperature while H < target_entropy and lowers it
    while H > target_entropy. The policy's gradient-norm clip covers the optimizer's parameters only; the
    temperature's gradient is cleared after its own step, so no stale value enters the next clip.
    """
    mask = batch["mask"]
    mu, log_std = model(batch["states"], batch["actions"], batch["rtg"], batch["timesteps"], mask)
    log_likelihood = masked_mean(tanh_gaussian_log_prob(mu, log_std, batch["actions"]), mask)
    entropy = masked_mean(tanh_gaussian_entropy(mu, log_std), mask)
    temperature = model.temperature
    loss = -(log_likelihood + temperature.detach() * entropy)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(optimizer_params(optimizer), grad_clip)
    check_finite(where, actor_loss=loss, grad_norm=grad_norm)
    optimizer.step()
    scheduler.step()
    entropy_dual_step(temperature, temperature_optimizer, entropy, target_entropy)
    return {"actor_loss": loss.item(), "nll": -log_likelihood.item(), "entropy": entropy.item(),
            "temperature": temperature.item()}  # fmt: skip


def actor_step_schedule(n_actor: int, interval: int) -> list[bool]:
    """Which batches of one block of updates also get an actor step (ODT+TD3: a critic step on every batch).

    Their main.py builds ``num_updates_per_online_iter * num_actor_update_interval`` batches per iteration (and per
    pretraining chunk); trainer.py's train_iteration takes a critic step on each and an actor step on batch i when
    ``i % actor_update_interval == 0``. ODT (no critic) is interval 1: an actor step on every batch.
    """
    return [i % interval == 0 for i in range(n_actor * interval)]


def td3_update_block(nets: Nets, flat: dict, n_actor: int, alpha: float, batch_size: int, args: Args, rng, device,
                     n_updates: int) -> tuple[dict, int]:  # fmt: skip
    """ODT+TD3's block (their SequenceTrainer.train_iteration): per ``actor_step_schedule`` a critic step on a new
    batch, and on the scheduled ones an actor step on the same batch, then the Polyak steps of both targets.
    Returns (the block's mean statistics, the actor-update count after it)."""
    stats: dict[str, list] = {}
    nets.model.train()
    for actor_too in actor_step_schedule(n_actor, args.actor_update_interval):
        batch = sample_segments(flat, args.context, batch_size, rng, device)
        out = critic_step(nets.critic, nets.critic_target, nets.critic_optimizer, nets.target_model, batch,
                          args.rtg_scale, args.gamma, args.policy_noise, args.noise_clip,
                          where=f"update {n_updates + 1}")  # fmt: skip
        out.pop("y")
        if actor_too:
            out.update(td3_actor_step(nets.model, nets.critic, nets.optimizer, nets.scheduler, batch, alpha,
                                      args.grad_clip, where=f"update {n_updates + 1}"))  # fmt: skip
            polyak_update(nets.target_model, nets.model, args.tau)
            polyak_update(nets.critic_target, nets.critic, args.tau)
            n_updates += 1
        for k, v in out.items():
            stats.setdefault(k, []).append(v)
    return {f"train/{k}": float(np.mean(v)) for k, v in stats.items()}, n_updates


def odt_update_block(nets: Nets, flat: dict, n_actor: int, batch_size: int, args: Args, rng, device, n_updates: int,
                     target_entropy: float) -> tuple[dict, int]:  # fmt: skip
    """ODT's block: ``n_actor`` actor steps, each on a new batch. Returns (mean statistics, actor-update count)."""
    stats: dict[str, list] = {}
    nets.model.train()
    for _ in actor_step_schedule(n_actor, 1):
        batch = sample_segments(flat, args.context, batch_size, rng, device)
        out = odt_actor_step(nets.model, nets.optimizer, nets.scheduler, nets.temperature_optimizer, batch,
                             target_entropy, args.grad_clip, where=f"update {n_updates + 1}")  # fmt: skip
        n_updates += 1
        for k, v in out.items():
            stats.setdefault(k, []).append(v)
    return {f"train/{k}": float(np.mean(v)) for k, v in stats.items()}, n_updates


def update_block(nets: Nets, flat: dict, n_actor: int, alpha: float, batch_size: int, args: Args, rng, device,
                 n_updates: int, target_entropy: float) -> tuple[dict, int]:  # fmt: skip
    """The mode's block of updates: ODT+TD3's with its critic, or ODT's."""
    if nets.critic is None:
        return odt_update_block(nets, flat, n_actor, batch_size, args, rng, device, n_updates, target_entropy)
    return td3_update_block(nets, flat, n_actor, alpha, batch_size, args, rng, device, n_updates)


def pretrain(nets: Nets, offline: list[dict], state_mean, state_std, args: Args, rng, device, target_entropy: float,
             done: int = 0, checkpoint: Optional[Callable[[int], None]] = None) -> tuple[int, dict]:  # fmt: skip
    """Offline pretraining (their main.py pretrain, ``update_critic=True``: ODT+TD3's critic trains too): blocks of
    ``log_every`` actor updates on the offline data, pretrain_alpha as the RL weight, from ``done`` updates on (a
    resume). ``checkpoint(done)`` runs at each multiple of pretrain_save_every before the end. Returns (the actor
    updates, the last block's statistics as pretrain/*)."""
    t0, flat, pstats = time.time(), flatten_replay(offline, state_mean, state_std), {}
    while done < args.pretrain_updates:
        chunk = min(args.log_every, args.pretrain_updates - done)
        pstats, done = update_block(nets, flat, chunk, args.pretrain_alpha, args.pretrain_batch_size, args, rng,
                                    device, done, target_entropy)  # fmt: skip
        print(f"pretrain {done}/{args.pretrain_updates}  " + "  ".join(
            f"{k[6:]} {v:.4f}" for k, v in pstats.items()) + f"  ({time.time() - t0:.0f}s)")  # fmt: skip
        passed_a_multiple = done // args.pretrain_save_every > (done - chunk) // args.pretrain_save_every
        if checkpoint is not None and passed_a_multiple and done < args.pretrain_updates:
            checkpoint(done)
    return done, {f"pretrain/{k[6:]}": v for k, v in pstats.items()}


# ALGO LOGIC: evaluation


def evaluate(model, env_id, n_episodes, target_rtg, context, state_mean, state_std, rtg_scale, seed, device):
    """n_episodes in parallel with the mean (stochastic) or plain (deterministic) action; raw (returns, lengths).

    The same rollout as the online one (transformed rewards in the RTG tokens), without exploration.
    """
    trajs, _ = collect_trajectories(model, env_id, n_episodes, seed, target_rtg, context, state_mean, state_std,
                                    rtg_scale, device, explore=False,
                                    reward_fn=lambda r: reward_transform(r, env_id))  # fmt: skip
    returns = np.array([float(np.sum(t["raw_rewards"], dtype=np.float64)) for t in trajs])
    return returns, np.array([len(t["rewards"]) for t in trajs])


def divergence_bounds(stats: dict, target_entropy: float) -> dict:
    """``check_diverged``'s (value, low, high) for one iteration's logged statistics (None: not logged)."""
    return {"train/entropy": (stats.get("train/entropy"), MIN_ENTROPY_PER_DIM * -target_entropy, None)}


if __name__ == "__main__":
    args = tyro.cli(Args)
    try:
        args = resolve(args)
        validate_args(args)
        # with --pretrained-path, rtg_scale and the contexts come from the checkpoint (filled later)
        from_checkpoint = (*FROM_CHECKPOINT, "eval_context") if args.pretrained_path is not None else ()
        # a learning rate may change on resume; the pretraining's follows --learning-rate unless set
        prepare_run_dir(args, may_change=("pretrain_learning_rate",), runtime=("dataset_source", *from_checkpoint))
        spec = get_spec(args.env_id)
        offline, args.dataset_source = load_trajectories(  # a generated stand-in: the pretraining's seed
            args.env_id, args.dataset_path, args.minari_download, args.generated_steps,
            args.seed if args.pretrain_seed is None else args.pretrain_seed,
            download=args.download,
        )  # fmt: skip
    except (DatasetError, UserError) as e:
        sys.exit(f"error: {e}")

    # TRY NOT TO MODIFY: seeding, device, run directory (--pretrain-seed: the networks' initialisation and the
    # pretraining draw from it, the online phase from --seed, reseeded after the pretraining)
    first_seed = args.seed if args.pretrain_seed is None else args.pretrain_seed
    random.seed(first_seed)
    np.random.seed(first_seed)
    torch.manual_seed(first_seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    rng = np.random.default_rng(first_seed)
    run = Run(args)  # metrics.jsonl, checkpoint.pt and wandb in args.run_dir

    # ALGO LOGIC: the DT, its fixed state statistics, and in ODT+TD3 mode the critic side
    try:
        model, state_mean, state_std = build_model(args, spec, offline, device)
        if (problem := check_protocol(args.protocol_context, args.protocol_rtg, args.context)) is not None:
            raise UserError(problem)
    except UserError as e:
        sys.exit(f"error: {e}")
    print("resolved config:", json.dumps(asdict(args)))
    write_config(args)  # the resolved configuration, logged, with the script that runs it (a resume checks it)
    nets = build_nets(model, args, spec.obs_dim, spec.act_dim, device)
    target_entropy = -float(spec.act_dim)  # ODT: -dim(A)
    prepare_offline(offline, args.rtg_scale, reward_fn=lambda r: reward_transform(r, args.env_id))  # _load_dataset
    replay = seed_replay(offline, args.replay_size)
    env_steps, n_episodes, n_updates, pstats = 0, 0, 0, {}

    # TRY NOT TO MODIFY: resume (replay, critic, targets, optimizers, RNG and counters included; a checkpoint with
    # pretrain_done was saved inside the pretraining, which then continues)
    start_iter, ck = run.start(rng, device)
    if ck is not None:
        load_nets(nets, ck, args)
        try:  # the offline trajectories come from this start's dataset (common/replay.py)
            replay = replay_from_checkpoint(ck["replay"], offline)
        except UserError as e:
            sys.exit(f"error: {e}")
        env_steps, n_episodes, n_updates = ck["env_steps"], ck["n_episodes"], ck["n_updates"]
        pstats = ck.get("pretrain_stats", {})  # (checkpoints before it was saved: none)

    def save(iteration: int, updates: int, **more) -> None:  # in and after pretraining (iteration 0), then the loop's
        run.save(
            iteration, model, state_mean=state_mean, state_std=state_std, rtg_scale=args.rtg_scale,
            eval_rtg=args.eval_rtg, eval_context=args.eval_context, dataset=args.env_id,
            dataset_source=args.dataset_source, mode=args.mode, env_steps=env_steps, n_episodes=n_episodes,
            n_updates=updates, **nets_state(nets), replay=replay_for_checkpoint(replay, offline),  # offline: by index
            pretrain_stats=pstats, **more,
        )  # fmt: skip

    def run_eval() -> dict:  # the mean-action score's eval/* row; a non-finite weight or return stops the run
        check_finite(f"update {n_updates}", policy=model, critic=nets.critic)
        returns, lengths = evaluate(model, args.env_id, args.eval_episodes, args.eval_rtg, args.eval_context,
                                    state_mean, state_std, args.rtg_scale, args.seed + EVAL_SEED_OFFSET,
                                    device)  # fmt: skip
        return score_metrics(returns, spec.normalized_score, f"update {n_updates}", lengths.mean())

    def protocol(iteration: int) -> dict:  # the study's common protocol, the sampled policy: no training RNG drawn
        return protocol_evaluations(
            model, args.env_id, spec.normalized_score, args.eval_episodes, args.seed + EVAL_SEED_OFFSET, iteration,
            state_mean, state_std, args.rtg_scale, device, args.protocol_context, args.protocol_rtg,
            (args.eval_context, args.online_rtg) if args.eval_stochastic else None,
            args.exploration_noise if args.mode == "odt_td3" else None,
            reward_fn=lambda r: reward_transform(r, args.env_id),  # the RTG tokens drop by transformed rewards
        )  # fmt: skip

    # ALGO LOGIC: offline pretraining (ODT+TD3: the critic too), unless resumed past it, given a pretrain_dt.py
    # checkpoint, or given another run's pretraining (--pretraining-from: its nets, as this run's pretraining would
    # have left them; the replay is this run's seeded one either way, the pretraining does not touch it)
    if ck is None or "pretrain_done" in ck:
        t0 = time.time()
        if args.pretraining_from is not None:
            source = torch.load(args.pretraining_from, map_location=device, weights_only=False)
            load_nets(nets, source, args)
            n_updates, pstats = source["n_updates"], source.get("pretrain_stats", {})
        elif args.pretrained_path is None:

            def inside(done: int) -> None:  # a checkpoint inside the pretraining: a resume continues from here
                save(0, done, pretrain_done=done)

            n_updates, pstats = pretrain(nets, offline, state_mean, state_std, args, rng, device, target_entropy,
                                         n_updates, inside)  # fmt: skip
        if args.pretrain_seed is not None:  # the online phase draws from --seed (rng in place: run saves its state)
            random.seed(args.seed)
            np.random.seed(args.seed)
            torch.manual_seed(args.seed)
            rng.bit_generator.state = np.random.default_rng(args.seed).bit_generator.state
        if args.pretrain_learning_rate != args.learning_rate:
            apply_learning_rate(nets.optimizer, args.learning_rate, nets.scheduler)  # the online rate from here on
        scores = run_eval()
        print(f"pretrained policy: normalized score {scores['eval/normalized_score']:.2f}, "
              f"return {scores['eval/return']:.1f}")  # fmt: skip
        run.log({"iteration": 0, "env_steps": 0, **scores, "time/pretrain": time.time() - t0, **pstats, **protocol(0)})
        save(0, n_updates)

    for iteration in range(start_iter + 1, args.iterations + 1):
        times = {}

        # ALGO LOGIC: exploration rollouts at online_rtg, rounds until at least min_env_steps new steps
        t0 = time.time()
        new_trajs, steps = online_rollouts(model, args, state_mean, state_std, device, rng, n_episodes)
        n_episodes += len(new_trajs)
        # Hindsight return relabeling (ODT; ODT+TD3 keeps it), the step paper section 3.1 removes for GRPO/PPO
        new_trajs = [hindsight_relabel(t, args.rtg_scale) for t in new_trajs]
        replay = push_fifo(replay, new_trajs, args.replay_size)
        env_steps += steps
        times["rollouts"] = time.time() - t0

        # ALGO LOGIC: updates on length-proportional samples of the replay
        t0 = time.time()
        flat = flatten_replay(replay, state_mean, state_std)
        stats, n_updates = update_block(nets, flat, args.actor_steps, args.alpha, args.batch_size, args, rng, device,
                                        n_updates, target_entropy)  # fmt: skip
        check_diverged(f"iteration {iteration}", **divergence_bounds(stats, target_entropy))  # before any save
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
            f"iter {iteration}/{args.iterations}  score {row.get('eval/normalized_score', float('nan')):6.2f}  "
            f"return {row.get('eval/return', float('nan')):8.1f}  env_steps {env_steps}  "
            f"rollout {row['rollout/return']:7.1f} ({len(new_trajs)} traj)  "
            + ("  ".join(f"{k[6:]} {v:.4f}" for k, v in stats.items()))
            + "  time "
            + " ".join(f"{k} {v:.1f}s" for k, v in times.items())
        )
        if iteration % args.save_every == 0 or iteration == args.iterations:
            save(iteration, n_updates)
    print(f"checkpoint: {run.checkpoint}")
    if args.capture_video:  # the first evaluation episode, rendered offscreen (common/video.py)
        video = record_episode(model, args.env_id, os.path.join(args.run_dir, "videos", "final.gif"), args.eval_rtg,
                               args.eval_context, state_mean, state_std, args.rtg_scale, args.seed + EVAL_SEED_OFFSET,
                               device, rtg_reward=lambda r: reward_transform(r, args.env_id))  # fmt: skip
        print(f"video: {video['path']} (return {video['return']:.1f}, {video['length']} steps)")
    run.finish()
