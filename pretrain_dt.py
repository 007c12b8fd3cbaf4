"""Offline pretraining of the stochastic Decision Transformer (ODT's objective).

The first stage of every method in "Online Finetuning Decision Transformers with Pure RL
Gradients": a DT is pretrained offline "largely following the standard DT training procedure"
(paper section 2, "Online finetuning of Decision Transformers") with ODT's objective (Zheng et
al. 2022, section 3): maximise the log-likelihood of the dataset actions under a tanh-Gaussian
policy subject to an entropy lower bound H >= -dim(A), relaxed with a learned temperature.

    loss_policy      = -( mean log pi(a | context) + temperature.detach() * H )
    loss_temperature =  temperature * (H - target_entropy).detach()

Implementation details, with where each comes from: docs/pretrain_dt.md.

Usage:
    python pretrain_dt.py --env-id hopper-random-v2               # paper settings
    python pretrain_dt.py --env-id hopper-random-v2 --num-updates 300 --hidden-size 128 \
        --n-layer 3 --n-head 1 --batch-size 64 --generated-steps 20000 \
        --learning-rate 1e-3 --warmup-steps 30   # CPU configuration (docs/pretrain_dt.md, detail 6)
    python pretrain_dt.py --env-id hopper-random-v2 --backbone reinformer   # Reinformer (docs/pretrain_dt.md)

With ``--backbone reinformer`` the model is Reinformer (Zhuang et al. 2024; common/model.py) and
the loss adds its return loss, an expectile regression of the predicted return R_hat toward the
RTG (Reinformer trainer.py): loss = expectile_loss(R_hat, RTG; tau) + loss_policy.
"""

from __future__ import annotations

import json
import os
import random
import sys
import time
from dataclasses import asdict, dataclass
from typing import Literal, Optional

# Set before torch loads libgomp: its idle threads then sleep instead of spinning on the cores that another run, or
# the environments' physics threads, need (measured in docs/grpo_dt.md "Speed": two runs at once on 2 cores ran
# about 10x slower with libgomp's default spin). It changes no result; a value already in the environment is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch
import tyro

from common.checkpoint import check_finite
from common.datasets import SegmentBatcher, load_trajectories, state_mean_std
from common.envs import DatasetError, get_spec
from common.evaluation import evaluate
from common.model import (
    DTConfig,
    build_model,
    build_optimizer,
    entropy_dual_step,
    tanh_gaussian_entropy,
    tanh_gaussian_log_prob,
)
from common.presets import PRETRAIN_DT
from common.runs import Run, UserError, apply_learning_rate, check_args, prepare_run_dir, write_config
from common.video import record_episode

PRESETS = PRETRAIN_DT  # per-dataset pretraining lengths and evaluation settings (common/presets.py)
# RTG scale (ODT's main.py: 0.001, 1.0 on AntMaze): rewards are in raw units on MuJoCo and Adroit, 0/1 on AntMaze.
RTG_SCALE = {"mujoco": 1e-3, "adroit": 1e-3, "antmaze": 1.0}
EVAL_SEED_OFFSET = 10_000  # evaluation episodes use seeds disjoint from training's
# Reinformer's own settings (Dragon-Zhuang/Reinformer main.py and data/d4rl_trajectory_dataset.py),
# applied with --backbone reinformer for fields the user did not set: context K 5 and expectile tau
# 0.99 (main.py defaults, used for every dataset), returns divided by 1000 on hopper/walker2d and
# by 10000 on Adroit. AntMaze: Reinformer scales by 1 after transforming rewards to 100 r + 1; the
# transform is not reproduced here (online rewards would need it too), so the scale stays 1.
REINFORMER_PRESET = dict(context=5, expectile=0.99)
REINFORMER_RTG_SCALE = {"mujoco": 1e-3, "adroit": 1e-4, "antmaze": 1.0}
EXPECTILE_NORM_EPS = 1e-6  # floor of the batch's mean |RTG| that Reinformer's return loss divides by


@dataclass
class Args:
    exp_name: str = "pretrain_dt"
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
    save_every: int = 1000
    """write a resumable checkpoint every this many updates"""
    resume: bool = False
    """continue run_dir's run from its checkpoint; with no checkpoint there yet, start the run there.
    Flags must match its config.json except iterations, save/eval frequency, tracking and learning rates"""
    overwrite: bool = False
    """start a new run in a run_dir that holds one: deletes its config.json, metrics.jsonl and checkpoint.pt"""

    # Algorithm specific arguments
    env_id: str = "hopper-medium-v2"
    """D4RL dataset name, e.g. hopper-random-v2, door-human-v1, antmaze-umaze-v2"""
    dataset_path: Optional[str] = None
    """a D4RL-format HDF5 file to use instead of looking up the dataset"""
    minari_download: bool = False
    """allow downloading the matching Minari dataset (needs network)"""
    download: bool = False
    """fetch D4RL's file for --env-id into D4RL's cache (~/.d4rl/datasets) first, unless it is there (needs network)"""
    generated_steps: int = 1_000_000
    """size of the generated stand-in for *-random-* names when no D4RL data is found"""
    num_updates: Optional[int] = None
    """number of gradient updates (preset: ODT's, e.g. 5000 on hopper)"""
    batch_size: Optional[int] = None
    """segments per batch (preset: n_batch of the paper's table)"""
    context: Optional[int] = None
    """context length c_offline (preset: the paper's table)"""
    learning_rate: float = 1e-4
    """LAMB learning rate (ODT: 1e-4 for its 5k-100k updates at batch 256; the CPU configuration uses 1e-3)"""
    warmup_steps: int = 10_000
    """linear learning-rate warmup (ODT: 10k steps, longer than hopper's 5k updates; CPU configuration: 10%)"""
    weight_decay: float = 1e-4
    """weight decay (paper's common table)"""
    grad_clip: float = 0.5
    """gradient-norm clip (paper's common table)"""
    dropout: float = 0.1
    """dropout in pretraining (paper's common table)"""
    hidden_size: int = 512
    """embedding width (paper: 512)"""
    n_layer: int = 4
    """transformer layers (paper: 4)"""
    n_head: int = 4
    """attention heads (paper: 4)"""
    timestep_embedding: bool = False
    """add a timestep embedding (off: paper and ODT use no positional embedding)"""
    init_temperature: float = 0.1
    """initial entropy temperature (ODT)"""
    temperature_lr: float = 1e-4
    """Adam learning rate of the log-temperature (ODT)"""
    rtg_scale: Optional[float] = None
    """RTG scale (preset: 1e-3 MuJoCo and Adroit, 1 AntMaze)"""
    eval_every: int = 1000
    """evaluate every this many updates (and at the end)"""
    eval_episodes: int = 10
    """episodes per evaluation (mean action)"""
    eval_rtg: Optional[float] = None
    """RTG the evaluation conditions on (preset: g_online)"""
    eval_context: Optional[int] = None
    """context length of the headline evaluation (preset: c_online, the context finetuning acts with)"""
    eval_train_context: bool = True
    """also evaluate at the training context c_offline and log it (eval/normalized_score_train_context)"""
    capture_video: bool = False
    """if toggled, writes one evaluation episode of the final policy as a GIF to run_dir/videos/final.gif"""
    log_every: int = 100
    """print a progress line every this many updates"""
    bf16: bool = False
    """bf16 autocast for evaluation forwards"""
    backbone: Literal["dt", "reinformer"] = "dt"
    """model: the Decision Transformer, or Reinformer (return head, predicted return; no eval RTG)"""
    expectile: Optional[float] = None
    """tau of Reinformer's expectile return loss (preset 0.99, its code's default; Reinformer only)"""

    # filled at runtime
    dataset_source: str = ""
    """where the data came from (set at runtime)"""


def resolve(args: Args) -> Args:
    """Fill every preset field the user left unset; the result is printed and logged."""
    spec = get_spec(args.env_id)
    if args.backbone == "reinformer":  # Reinformer's own K, tau and return scale first
        for key, value in {**REINFORMER_PRESET, "rtg_scale": REINFORMER_RTG_SCALE[spec.domain]}.items():
            if getattr(args, key) is None:
                setattr(args, key, value)
    elif args.expectile is not None:
        raise DatasetError("--expectile is Reinformer's return loss: it needs --backbone reinformer")
    for key, value in PRESETS[args.env_id].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.rtg_scale is None:
        args.rtg_scale = RTG_SCALE[spec.domain]
    if args.run_dir is None:
        args.run_dir = os.path.join("runs", f"{args.env_id}__{args.exp_name}__{args.seed}")
    return args


def validate_args(args: Args) -> None:
    """Reject nonsense values once presets are resolved, before any work: one line each (UserError)."""
    check_args(
        args,
        positive=("save_every", "generated_steps", "num_updates", "batch_size", "context", "learning_rate",
                  "warmup_steps", "grad_clip", "hidden_size", "n_layer", "n_head", "init_temperature",
                  "temperature_lr", "rtg_scale", "eval_every", "eval_episodes", "eval_context", "log_every"),
        non_negative=("weight_decay",),
        multiple_of=(("hidden_size", "n_head"),),
    )  # fmt: skip
    if not 0 <= args.dropout < 1:
        raise UserError(f"--dropout must be in [0, 1), got {args.dropout}")


def expectile_loss(r_hat: torch.Tensor, rtg: torch.Tensor, mask: torch.Tensor, tau: float) -> torch.Tensor:
    """Reinformer's return loss (trainer.py): expectile regression of R_hat toward the RTG.

    r_hat [B, K], rtg [B, K] (scaled), mask [B, K] (True = real step). With u = (RTG - R_hat) / n,
    loss = mean over real steps of |tau - 1(u < 0)| * u^2. Reinformer divides by n = the batch's
    mean |RTG| (a target statistic, so no gradient), which makes the loss independent of the
    return scale. tau near 1 weighs under-predictions (u > 0) far more: R_hat tends to the upper
    expectile, a high return that is still in the data's distribution.
    """
    target, pred = rtg[mask], r_hat[mask]
    norm = target.abs().mean().clamp(min=EXPECTILE_NORM_EPS)
    u = (target - pred) / norm
    return (torch.abs(tau - (u < 0).float()) * u**2).mean()


def pretrain_step(model, optimizer, scheduler, temperature_optimizer, batch, target_entropy, grad_clip,
                  expectile: float = 0.99, where: str = "an update") -> dict:  # fmt: skip
    """One update of ODT's objective on a batch of segments (SegmentBatcher.sample); returns its statistics.

    Policy: mean log-likelihood of the dataset actions and a 1-sample entropy estimate over real steps,
    loss -(loglik + temperature.detach() * H), gradient-norm clip, LAMB step, scheduler step. Then the dual step
    on the temperature: temperature * (H - target).detach() raises it while H < target and lowers it while H > target.
    A Reinformer adds its return loss (weight 1, Reinformer trainer.py): ``expectile_loss(R_hat, RTG; expectile)``.
    """
    mask = batch["mask"]  # [B, K] True on real steps; left padding is False
    stats = {}
    if model.cfg.backbone == "reinformer":  # the action from the RTG token, R_hat from the state token
        (mu, log_std), r_hat = model.forward_with_return(
            batch["states"], batch["actions"], batch["rtg"], batch["timesteps"], mask
        )
        return_loss = expectile_loss(r_hat, batch["rtg"][..., 0], mask, expectile)
        stats["return_loss"] = return_loss
    else:
        mu, log_std = model(batch["states"], batch["actions"], batch["rtg"], batch["timesteps"], mask)
        return_loss = 0.0
    m = mask.float()
    log_likelihood = (tanh_gaussian_log_prob(mu, log_std, batch["actions"]) * m).sum() / m.sum()
    entropy = (tanh_gaussian_entropy(mu, log_std) * m).sum() / m.sum()
    temperature = model.temperature
    loss = -(log_likelihood + temperature.detach() * entropy) + return_loss

    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    # the clip covers the optimizer's parameters: the temperature has its own optimizer (and a gradient of its own)
    grad_norm = torch.nn.utils.clip_grad_norm_([p for g in optimizer.param_groups for p in g["params"]], grad_clip)
    check_finite(where, loss=loss, grad_norm=grad_norm)  # before the step: no NaN weights
    optimizer.step()
    scheduler.step()
    entropy_dual_step(temperature, temperature_optimizer, entropy, target_entropy)
    stats.update(nll=-log_likelihood, entropy=entropy, temperature=temperature, grad_norm=grad_norm)
    return {k: float(v.detach()) if torch.is_tensor(v) else float(v) for k, v in stats.items()}


if __name__ == "__main__":
    args = tyro.cli(Args)
    try:
        args = resolve(args)
        validate_args(args)
        prepare_run_dir(args, runtime=("dataset_source",))  # refuses to lose a run; checks a resume's flags
        spec = get_spec(args.env_id)
        trajectories, args.dataset_source = load_trajectories(
            args.env_id, args.dataset_path, args.minari_download, args.generated_steps, args.seed,
            download=args.download,
        )  # fmt: skip
    except (DatasetError, UserError) as e:
        sys.exit(f"error: {e}")
    print("resolved config:", json.dumps(asdict(args), indent=None))

    # TRY NOT TO MODIFY: seeding, device, logging
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    rng = np.random.default_rng(args.seed)
    run = Run(args, counter="update")  # metrics.jsonl, checkpoint.pt and wandb in args.run_dir
    write_config(args)  # the resolved configuration, logged, with the script that runs it (a resume checks it)

    # ALGO LOGIC: data statistics and model
    state_mean, state_std = state_mean_std(trajectories)  # fixed for the rest of the pipeline (ODT)
    batcher = SegmentBatcher(trajectories, args.context, args.rtg_scale, state_mean, state_std)
    cfg = DTConfig(
        state_dim=spec.obs_dim,
        act_dim=spec.act_dim,
        hidden_size=args.hidden_size,
        n_layer=args.n_layer,
        n_head=args.n_head,
        dropout=args.dropout,
        max_length=args.context,
        timestep_embedding=args.timestep_embedding,
        max_ep_len=spec.max_episode_steps,
        init_temperature=args.init_temperature,
        backbone=args.backbone,
    )
    model = build_model(cfg).to(device)
    if args.backbone == "reinformer":
        print("reinformer: evaluation conditions on the predicted return R_hat; --eval-rtg is not used")
    optimizer = build_optimizer(model, args.learning_rate, args.weight_decay)  # LAMB; Adam on biases and LayerNorm
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: min((step + 1) / args.warmup_steps, 1.0))
    temperature_optimizer = torch.optim.Adam([model.log_temperature], lr=args.temperature_lr, betas=(0.9, 0.999))
    target_entropy = -float(spec.act_dim)  # paper: rho = -dim(A)

    # TRY NOT TO MODIFY: resume from the last checkpoint
    start_update, ckpt = run.start(rng, device)
    if ckpt is not None:
        saved_backbone = ckpt["model_config"].get("backbone", "dt")
        if saved_backbone != args.backbone:
            sys.exit(f"error: {run.checkpoint} holds a {saved_backbone} model, not --backbone {args.backbone}")
        model.load_state_dict(ckpt["model_state"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        temperature_optimizer.load_state_dict(ckpt["temperature_optimizer"])
        apply_learning_rate(optimizer, args.learning_rate, scheduler)  # this run's rates, not the saved ones
        apply_learning_rate(temperature_optimizer, args.temperature_lr)

    def save(update: int) -> None:  # on the save schedule, and at the end
        run.save(
            update,
            model,
            state_mean=state_mean,
            state_std=state_std,
            rtg_scale=args.rtg_scale,
            eval_rtg=args.eval_rtg,
            eval_context=args.eval_context,
            dataset=args.env_id,
            dataset_source=args.dataset_source,
            finished=update >= args.num_updates,
            optimizer=optimizer.state_dict(),
            scheduler=scheduler.state_dict(),
            temperature_optimizer=temperature_optimizer.state_dict(),
        )

    def run_eval(update: int) -> None:
        # Headline score at eval_context (preset c_online: the context finetuning acts with, so it is the score
        # finetuning starts from); beside it the score at the training context c_offline, since a K=20 model
        # evaluated at context 1 can lose most of its score (docs/pretrain_dt.md, detail 13).
        contexts = {"": args.eval_context}
        if args.eval_train_context and args.context != args.eval_context:
            contexts["_train_context"] = args.context
        row = {"update": update}
        for suffix, context in contexts.items():
            t0 = time.time()
            returns, lengths = evaluate(
                model, args.env_id, args.eval_episodes, args.eval_rtg, context,
                state_mean, state_std, args.rtg_scale, args.seed + EVAL_SEED_OFFSET, device, args.bf16,
            )  # fmt: skip
            check_finite(f"update {update}", policy=model, eval_return=returns)
            score = spec.normalized_score(returns)
            print(
                f"eval update {update} (context {context}): normalized score {score.mean():.2f} +- {score.std():.2f}, "
                f"return {returns.mean():.1f}, length {lengths.mean():.0f} ({time.time() - t0:.1f}s)"
            )
            row.update({f"eval/normalized_score{suffix}": float(score.mean()),
                        f"eval/normalized_score_std{suffix}": float(score.std()),
                        f"eval/return{suffix}": float(returns.mean()),
                        f"eval/length{suffix}": float(lengths.mean())})  # fmt: skip
        run.log(row)

    # ALGO LOGIC: the pretraining loop
    t_start = time.time()
    for update in range(start_update, args.num_updates):
        model.train()
        batch = batcher.sample(args.batch_size, rng, device)
        stats = pretrain_step(model, optimizer, scheduler, temperature_optimizer, batch, target_entropy, args.grad_clip,
                              args.expectile, where=f"update {update + 1}")  # fmt: skip

        done = update + 1
        if done % args.log_every == 0 or done == args.num_updates:
            sps = (done - start_update) / (time.time() - t_start)
            print(
                f"update {done}/{args.num_updates}  nll {stats['nll']:.3f}  entropy {stats['entropy']:.3f}  "
                f"temperature {stats['temperature']:.4f}  lr {scheduler.get_last_lr()[0]:.2e}  ({sps:.1f} updates/s)"
                + (f"  return loss {stats['return_loss']:.4f}" if "return_loss" in stats else "")
            )
            run.log({"update": done, **{f"train/{k}": v for k, v in stats.items()},
                 "train/lr": scheduler.get_last_lr()[0], "time/updates_per_s": sps})  # fmt: skip
        if done % args.eval_every == 0 and done != args.num_updates:
            run_eval(done)
        if done % args.save_every == 0:
            save(done)

    # TRY NOT TO MODIFY: final evaluation and checkpoint
    run_eval(args.num_updates)
    save(args.num_updates)
    print(f"checkpoint: {run.checkpoint}")
    if args.capture_video:  # the first evaluation episode, rendered offscreen (common/video.py)
        video = record_episode(model, args.env_id, os.path.join(args.run_dir, "videos", "final.gif"), args.eval_rtg,
                               args.eval_context, state_mean, state_std, args.rtg_scale, args.seed + EVAL_SEED_OFFSET,
                               device)  # fmt: skip
        print(f"video: {video['path']} (return {video['return']:.1f}, {video['length']} steps)")
    run.finish()
