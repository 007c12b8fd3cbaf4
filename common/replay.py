"""ODT's trajectory replay, as both supervised-DT baselines use it (odt_td3.py, iql.py).

The Online Decision Transformer (Zheng et al. 2022; facebookresearch/online-dt) and Yan et al.'s code built on it
(KaiYan289/RL_as_Vitamin_for_Online_Decision_Transformers, main.py ``online_tuning``, evaluation.py
``vec_evaluate_episode_rtg``, replay_buffer.py) keep a replay of whole trajectories: it starts with the best offline
trajectories, every iteration rolls out new ones at the online RTG, relabels their RTG tokens with the returns they
achieved (hindsight return relabeling), pushes them in first-in first-out, and trains on length-proportional
segments of the concatenated trajectories (``common.datasets.sample_segments``).

The two scripts differ in three places, each an explicit argument here: how a rollout acts (ODT samples its
stochastic DT; ODT+TD3 adds Gaussian exploration noise to its deterministic one), which rewards the RTG tokens and
the critic see (``reward_fn``: ODT+TD3 transforms every reward as their main.py does; IQL's RTG tokens stay raw and
only its critic sees the transform), and where a trajectory is terminal (``end_terminal``: ODT+TD3 marks every
online trajectory's last step, as their evaluation.py does; IQL keeps the environment's true terminals).
"""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np
import torch

from common.datasets import returns_to_go
from common.episodes import Episodes
from common.runs import UserError

ROLLOUT_SEED_STRIDE = 1_000_003
"""a run's rollout reset seeds are seed * this + the episodes so far: consecutive, and apart from other seeds'"""


@torch.no_grad()
def collect_trajectories(model, env_id: str, n: int, seed: int, target_rtg: float, context: int, state_mean,
                         state_std, rtg_scale: float, device, *, explore: bool = True, exploration_noise: float = 0.0,
                         rng: Optional[np.random.Generator] = None, reward_fn: Optional[Callable] = None,
                         end_terminal: bool = False) -> tuple[list[dict], int]:  # fmt: skip
    """n full trajectories in parallel from reset seeds seed, seed + 1, ..., conditioned on target_rtg.

    How the DT acts: with ``explore`` a stochastic DT samples and a deterministic one adds
    ``exploration_noise`` * N(0, 1) from ``rng`` to its action, clipped to [-1, 1] (ODT+TD3); without, the
    mean or plain action. ``reward_fn`` maps the environment's rewards to those the RTG token drops by and
    the trajectory's ``rewards`` hold (None: raw); the token is rtg_scale * (target_rtg - those rewards so far).
    Each trajectory holds observations, actions, rewards, raw_rewards, terminals (bool: the true terminals,
    and with ``end_terminal`` also the last step, so a critic never bootstraps past the end of an online
    trajectory), next_observations and the RTG tokens it was rolled out with (``rollout_rtg``), float32.
    Returns (the trajectories, their steps).
    """
    model.eval()
    eps = Episodes(env_id, n, context, target_rtg, state_mean, state_std, rtg_scale, device, seed)
    keys = ("observations", "actions", "rewards", "raw_rewards", "terminals", "next_observations", "rollout_rtg")
    rec = [{k: [] for k in keys} for _ in range(n)]
    steps = 0
    while eps.alive.any():
        if model.cfg.stochastic:
            action = eps.window.act(model, deterministic=not explore)[0].cpu().numpy()
        else:
            action = eps.window.act(model, deterministic=True)[0].cpu().numpy()
            if explore:
                action = np.clip(action + exploration_noise * rng.standard_normal(action.shape), -1.0, 1.0)
        obs, rtg_token = eps.obs, eps.rtg * rtg_scale  # this step's state and the RTG token the DT saw with it
        alive, next_obs, raw_reward, terminated, _ = eps.step(action, rtg_reward=reward_fn)
        reward = raw_reward if reward_fn is None else reward_fn(raw_reward)
        for i in alive:
            values = (obs[i], action[i], reward[i], raw_reward[i], terminated[i], next_obs[i], rtg_token[i])
            for key, value in zip(keys, values):
                rec[i][key].append(value)
        steps += len(alive)
    eps.close()
    trajectories = []
    for r in rec:
        t = {k: np.asarray(v, np.float32) for k, v in r.items()}
        t["terminals"] = t["terminals"].astype(bool)
        if end_terminal:
            t["terminals"][-1] = True
        trajectories.append(t)
    return trajectories, steps


def collect_iteration(model, env_id: str, n_envs: int, min_env_steps: int, seed: int, n_episodes: int,
                      target_rtg: float, context: int, state_mean, state_std, rtg_scale: float, device,
                      **rollout) -> tuple[list[dict], int]:  # fmt: skip
    """One iteration's exploration: rounds of ``n_envs`` trajectories until at least ``min_env_steps`` new steps,
    at least one round (their main.py online_tuning: ``while True``, rollouts, ``if tot_len >=
    minimum_sapairs_per_iter: break``). A round's reset seeds continue from the run's ``n_episodes`` so far.
    ``rollout``: ``collect_trajectories``' keywords (how the DT acts, reward_fn, end_terminal).
    Returns (the trajectories, their steps)."""
    new_trajs, steps = [], 0
    while steps == 0 or steps < min_env_steps:
        round_seed = seed * ROLLOUT_SEED_STRIDE + n_episodes + len(new_trajs)
        trajs, s = collect_trajectories(model, env_id, n_envs, round_seed, target_rtg, context, state_mean,
                                        state_std, rtg_scale, device, **rollout)  # fmt: skip
        new_trajs += trajs
        steps += s
    return new_trajs, steps


def with_next_observations(trajectory: dict) -> dict:
    """Give a trajectory ``next_observations`` if its file has none: obs[t+1], and obs[T-1] for the last step.

    The last step's stand-in only matters for a time-out (a terminal is masked); D4RL MuJoCo files,
    Minari data, generated stand-ins and online rollouts all carry the real next observations.
    """
    if "next_observations" not in trajectory:
        obs = trajectory["observations"]
        trajectory["next_observations"] = np.concatenate([obs[1:], obs[-1:]])
    return trajectory


def prepare_offline(trajectories: list[dict], rtg_scale: float, reward_fn: Optional[Callable] = None) -> list[dict]:
    """Offline trajectories as the replay and the pretraining use them, in place: ``next_observations``, rewards
    through ``reward_fn`` where given (ODT+TD3: their _load_dataset transforms the data's rewards), and RTG tokens
    from those rewards, rtg_scale * the return-to-go. Returns the list."""
    for t in trajectories:
        with_next_observations(t)
        if reward_fn is not None:
            t["rewards"] = reward_fn(t["rewards"])
        t["rtg"] = returns_to_go(t["rewards"], rtg_scale)
    return trajectories


def hindsight_relabel(trajectory: dict, rtg_scale: float) -> dict:
    """ODT's hindsight return relabeling: every RTG token becomes rtg_scale * the sum of the rewards that followed.

    A rollout conditions on g_online minus the rewards received so far (``rollout_rtg``); for training, the
    tokens are the returns-to-go it achieved. Paper section 3.1: this breaks the importance ratio
    pi(a|s,g_actual)/pi_old(a|s,g_online) that GRPO/PPO rely on, which is why GRPO-DT and PPO-DT drop it; ODT,
    ODT+TD3 and IQL-with-a-DT have no ratio (a supervised or advantage-weighted loss, a critic that ignores the
    RTG), so they keep it, as their code does.
    """
    trajectory["rtg"] = returns_to_go(trajectory["rewards"], rtg_scale)
    return trajectory


def seed_replay(trajectories: list[dict], replay_size: int) -> list[dict]:
    """The replay's start: the ``replay_size`` highest-return trajectories, ascending by return (online-dt's
    replay_buffer.py ``ReplayBuffer.__init__``: ``np.argsort(returns)[-capacity:]``), so the worst leave first."""
    returns = np.array([float(np.sum(t["rewards"])) for t in trajectories])
    order = np.argsort(returns, kind="stable")[-replay_size:]
    return [trajectories[i] for i in order]


def push_fifo(replay: list[dict], new: list[dict], replay_size: int) -> list[dict]:
    """Append new trajectories and keep the newest ``replay_size``: the set of online-dt's ``add_new_trajs``,
    which overwrites the oldest in place (a ring), kept here in age order."""
    return (replay + new)[-replay_size:]


def replay_for_checkpoint(replay: list[dict], offline: list[dict]) -> list[dict]:
    """The replay as a checkpoint keeps it: an offline trajectory as its place in ``offline``, an online one whole.

    The offline trajectories are most of a seeded replay and the run reads them again from its dataset at every
    start, so a checkpoint need not hold their arrays: on the SAC Hopper data (336 trajectories, 100,000 steps,
    about 200 bytes a step) they were 31 of an ODT+TD3 checkpoint's 43 MB, written every iteration. Written by
    hand: torch.save's pickle shares objects within one file, not with a dataset on disk.
    ``replay_from_checkpoint`` puts back the very objects, so a resumed run is bitwise.
    """
    place = {id(t): i for i, t in enumerate(offline)}
    return [{"offline": place[id(t)], **_fingerprint(t)} if id(t) in place else t for t in replay]


def _fingerprint(trajectory: dict) -> dict:
    """What a reference checks of the trajectory it stands for: its length and its return (as prepared)."""
    return {"steps": len(trajectory["rewards"]), "return": float(np.sum(trajectory["rewards"], dtype=np.float64))}


def replay_from_checkpoint(saved: list[dict], offline: list[dict]) -> list[dict]:
    """Undo ``replay_for_checkpoint`` with this start's ``offline`` (prepared as the saving run's was).

    A reference that ``offline`` cannot satisfy (the dataset file changed since: another count, length or return)
    is a UserError, not another replay. A checkpoint from before it holds every trajectory whole: one equal to an
    offline trajectory, array by array, comes back as that trajectory, so the run's next checkpoint is small too.
    """
    twins = {np.asarray(t["rewards"]).tobytes(): t for t in offline}  # candidates by their rewards, then compared
    replay = []
    for t in saved:
        if "offline" in t:
            i, steps = t["offline"], t["steps"]
            if not (0 <= i < len(offline) and _fingerprint(offline[i]) == {"steps": steps, "return": t["return"]}):
                raise UserError(f"the checkpoint's replay holds offline trajectory {i} ({steps} steps), which the "
                                f"dataset read now ({len(offline)} trajectories) does not have: the dataset file "
                                "changed since the run started")  # fmt: skip
            t = offline[i]
        elif (twin := twins.get(np.asarray(t["rewards"]).tobytes())) is not None and _same(twin, t):
            t = twin
        replay.append(t)
    return replay


def _same(a: dict, b: dict) -> bool:
    """Two trajectories with the same keys and equal values, array by array."""
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def flatten_replay(trajectories: list[dict], state_mean, state_std,
                   reward_fn: Optional[Callable] = None) -> dict:  # fmt: skip
    """Concatenate trajectories once per iteration into the flat arrays ``sample_segments`` draws from.

    ``lengths`` and ``offsets`` [n]; per step: normalised ``states`` and ``next_states``, ``actions``, ``rtg``
    (each trajectory's tokens: offline from its rewards, online hindsight-relabeled), ``rewards`` (float32,
    through ``reward_fn`` where given: what a critic learns from), ``terminals`` (0/1 float) and ``timesteps``.
    """
    cat = np.concatenate
    lengths = np.array([len(t["rewards"]) for t in trajectories])

    def normalized(key):
        return ((cat([t[key] for t in trajectories]) - state_mean) / state_std).astype(np.float32)

    rewards = cat([t["rewards"] for t in trajectories]).astype(np.float32)
    return {
        "lengths": lengths,
        "offsets": cat([[0], np.cumsum(lengths)[:-1]]),
        "states": normalized("observations"),
        "next_states": normalized("next_observations"),
        "actions": cat([t["actions"] for t in trajectories]).astype(np.float32),
        "rtg": cat([t["rtg"] for t in trajectories]).astype(np.float32),
        "rewards": rewards if reward_fn is None else reward_fn(rewards),
        "terminals": cat([t["terminals"] for t in trajectories]).astype(np.float32),
        "timesteps": cat([np.arange(n) for n in lengths]),
    }


def replay_row(new: list[dict], replay: list[dict], flat: dict) -> dict:
    """An iteration's logged rollout and replay figures: the new trajectories' mean raw return and length and their
    count; the replay's trajectories and steps after the push (``flat``: the flattened replay)."""
    return {"rollout/return": float(np.mean([t["raw_rewards"].sum() for t in new])),
            "rollout/length": float(np.mean([len(t["rewards"]) for t in new])),
            "rollout/trajectories": len(new), "replay/trajectories": len(replay),
            "replay/steps": int(flat["lengths"].sum())}  # fmt: skip
