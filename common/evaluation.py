"""The mean-action evaluation of a Decision Transformer: the score every script logs as eval/normalized_score.

n episodes in parallel (``common.episodes.Episodes``), one batched forward per step, the action tanh(mu) of the
policy (the plain output of a deterministic DT), conditioned on a target return: the protocol of the paper's
evaluation (the mean action at g_online, 10 episodes) and of ODT's ``evaluate_episode_rtg``.
"""

from __future__ import annotations

import time
from typing import Optional

import numpy as np
import torch

from common.checkpoint import check_finite
from common.episodes import Episodes


@torch.no_grad()
def evaluate(model, env_id, n_episodes, target_return, context, state_mean, state_std, rtg_scale, seed, device,
             bf16: bool = False) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Run n_episodes in parallel with the mean action, conditioned on target_return, from reset seeds seed, seed + 1...

    The RTG token starts at rtg_scale * target_return and drops by rtg_scale * each raw reward; states enter
    normalised, (s - state_mean) / state_std; the window keeps the last ``context`` steps. ``bf16``: the forward
    under bfloat16 autocast. Returns (raw returns [n] float64, lengths [n] int64).
    """
    model.eval()
    eps = Episodes(env_id, n_episodes, context, target_return, state_mean, state_std, rtg_scale, device, seed)
    returns, lengths = np.zeros(n_episodes), np.zeros(n_episodes, dtype=np.int64)
    while eps.alive.any():
        action = eps.window.act(model, deterministic=True, amp=bf16)[0].cpu().numpy()
        alive, _, reward, _, _ = eps.step(action)
        returns[alive] += reward[alive]
        lengths[alive] += 1
    eps.close()
    return returns, lengths


def score_metrics(returns: np.ndarray, normalized_score, where: str, length: Optional[float] = None) -> dict:
    """The logged evaluation of raw episode returns [n]: eval/normalized_score (their mean D4RL score x100, through
    ``normalized_score``, DatasetSpec.normalized_score), eval/normalized_score_std over the episodes, eval/return
    and, with ``length`` (the mean episode length), eval/length. A non-finite return stops the run at ``where``
    (check_finite): nothing non-finite is logged."""
    check_finite(where, eval_return=returns)
    score = normalized_score(returns)
    out = {"eval/normalized_score": float(score.mean()), "eval/normalized_score_std": float(score.std()),
           "eval/return": float(returns.mean())}  # fmt: skip
    if length is not None:
        out["eval/length"] = float(length)
    return out


# The study's evaluation protocol (docs/pretrain_dt.md, "What the scripts lack for the study's protocol", items 1-3):
# a second mean-action evaluation at a common context and target, and the score of the sampled policy. Neither
# consumes a training RNG stream, so a run with them logs the same training values as one without.


PROTOCOL_FLAGS = ("protocol_context", "protocol_rtg", "eval_stochastic")
"""The Args fields of the protocol: they change no training value, so a resume may change them."""


def check_protocol(protocol_context: Optional[int], protocol_rtg: Optional[float],
                   model_context: Optional[int]) -> Optional[str]:  # fmt: skip
    """The one-line problem with --protocol-context / --protocol-rtg for a model of context K (None: unknown yet)."""
    if (protocol_context is None) != (protocol_rtg is None):
        return "--protocol-context and --protocol-rtg go together (the protocol's context and target return)"
    if protocol_context is not None and protocol_context < 1:
        return f"--protocol-context {protocol_context} must be at least 1"
    if protocol_context is not None and model_context is not None and protocol_context > model_context:
        return f"--protocol-context {protocol_context} is more than the model's context K = {model_context}"
    return None


def eval_generator(seed: int, iteration: int, device) -> torch.Generator:
    """A torch.Generator on ``device`` seeded from (seed, iteration) alone: no global RNG is read or advanced."""
    state = np.random.SeedSequence([seed, iteration]).generate_state(1, dtype=np.uint64)[0]
    return torch.Generator(device=device).manual_seed(int(state) >> 1)  # a non-negative 63-bit seed


@torch.no_grad()
def evaluate_sampled(model, env_id, n_episodes, target_return, context, state_mean, state_std, rtg_scale, seed, device,
                     generator: torch.Generator, exploration_noise: Optional[float] = None, reward_fn=None,
                     bf16: bool = False) -> tuple[np.ndarray, np.ndarray, float]:  # fmt: skip
    """``evaluate`` with the policy as a script's rollouts act, every sample drawn from ``generator``.

    A stochastic model samples its tanh-Gaussian; a deterministic one (``exploration_noise`` s) acts
    clip(a + s * N(0, 1), -1, 1). ``reward_fn`` maps raw rewards to what the RTG token drops by (a script whose
    rollouts condition on transformed rewards; default raw). Returns (raw returns [n], lengths [n], entropy):
    the mean of -log pi(a) over the visited steps (for the noise: -log N(a - mean action; 0, s^2) before the clip).
    """
    model.eval()
    eps = Episodes(env_id, n_episodes, context, target_return, state_mean, state_std, rtg_scale, device, seed)
    returns, lengths = np.zeros(n_episodes), np.zeros(n_episodes, dtype=np.int64)
    neg_logp_sum, n_steps = 0.0, 0
    while eps.alive.any():
        alive = np.flatnonzero(eps.alive)
        if model.cfg.stochastic:
            action_t, logp, _, _ = eps.window.act(model, deterministic=False, amp=bf16, generator=generator, rows=alive)
        else:
            mean_action = eps.window.act(model, deterministic=True, amp=bf16, rows=alive)[0]
            noise = torch.randn(mean_action.shape, generator=generator, device=mean_action.device)
            action_t = (mean_action + exploration_noise * noise).clamp(-1.0, 1.0)
            logp = (-0.5 * noise.pow(2) - np.log(exploration_noise) - 0.5 * np.log(2 * np.pi)).sum(-1)
        neg_logp_sum -= float(logp.double().sum())
        n_steps += len(alive)
        action = np.zeros((n_episodes, eps.envs.act_dim), dtype=np.float32)
        action[alive] = action_t.cpu().numpy()
        _, _, reward, _, _ = eps.step(action, rtg_reward=reward_fn)
        returns[alive] += reward[alive]
        lengths[alive] += 1
    eps.close()
    return returns, lengths, neg_logp_sum / max(n_steps, 1)


def protocol_evaluations(model, env_id, normalized_score, n_episodes, seed, iteration, state_mean, state_std,
                         rtg_scale, device, protocol_context: Optional[int] = None,
                         protocol_rtg: Optional[float] = None, stochastic: Optional[tuple[int, float]] = None,
                         exploration_noise: Optional[float] = None, reward_fn=None,
                         bf16: bool = False) -> dict[str, float]:  # fmt: skip
    """The protocol's metrics for one iteration: {} when neither is asked for.

    ``seed`` is the native evaluation's first episode seed, so both evaluations see the same episodes.
    With protocol_context C and protocol_rtg G (raw reward units): ``evaluate`` at (C, G), logged as
    eval/protocol_score (+ _std), eval/protocol_return, eval/protocol_length, time/protocol_eval. With
    ``stochastic`` = (the rollouts' context, their target): ``evaluate_sampled`` from a generator seeded by
    (seed, iteration), logged as eval/stochastic_score (+ _std), eval/stochastic_entropy, time/stochastic_eval.
    ``normalized_score`` maps raw returns to normalised scores (DatasetSpec.normalized_score). Runs under
    no_grad, touches no global RNG (torch, numpy, random) and restores every module's train/eval mode.
    """
    if stochastic is not None and not model.cfg.stochastic and exploration_noise is None:
        raise ValueError("a deterministic model's sampled evaluation needs its exploration_noise")
    modes = [m.training for m in model.modules()]
    out: dict[str, float] = {}
    try:
        if protocol_context is not None:
            t0 = time.time()
            returns, lengths = evaluate(model, env_id, n_episodes, protocol_rtg, protocol_context, state_mean,
                                        state_std, rtg_scale, seed, device, bf16)  # fmt: skip
            check_finite(f"iteration {iteration}", protocol_return=returns)
            score = normalized_score(returns)
            out.update({"eval/protocol_score": float(score.mean()), "eval/protocol_score_std": float(score.std()),
                        "eval/protocol_return": float(returns.mean()), "eval/protocol_length": float(lengths.mean()),
                        "time/protocol_eval": time.time() - t0})  # fmt: skip
        if stochastic is not None:
            t0 = time.time()
            context, target_return = stochastic
            returns, _, entropy = evaluate_sampled(
                model, env_id, n_episodes, target_return, context, state_mean, state_std, rtg_scale, seed, device,
                eval_generator(seed, iteration, device), exploration_noise, reward_fn, bf16,
            )  # fmt: skip
            check_finite(f"iteration {iteration}", stochastic_return=returns, stochastic_entropy=entropy)
            score = normalized_score(returns)
            out.update({"eval/stochastic_score": float(score.mean()), "eval/stochastic_score_std": float(score.std()),
                        "eval/stochastic_entropy": entropy, "time/stochastic_eval": time.time() - t0})  # fmt: skip
    finally:
        for m, mode in zip(model.modules(), modes):
            m.training = mode
    return out
