"""The pieces every script must agree on, one contract each (common/), and the copies kept in the scripts on purpose.

Each shared function is checked against hand values or a hand-rolled loop; each copy a script keeps (CleanRL's
choice: the script reads without opening common/) is held equal to its twin.
"""

import copy
import os
import tempfile

import numpy as np
import pytest
import torch
import torch.nn as nn

import grpo_dt
import iql
import odt_td3
import ppo_dt
import q_grpo_dt
from common import replay
from common.checkpoint import NonFiniteError
from common.datasets import SegmentBatcher, sample_segments, sample_trajectory_indices
from common.envs import DATASETS, make_env, transform_reward
from common.episodes import Episodes
from common.evaluation import evaluate, score_metrics
from common.model import (
    DecisionTransformer,
    DTConfig,
    entropy_dual_step,
    masked_mean,
    policy_on_windows,
    tanh_gaussian_mean_action,
)
from common.runs import UserError
from common.state import BatchEnv
from common.td3 import TwinCritic, polyak_update, td3_target

ENV = "hopper-random-v2"


def tiny_dt(seed: int, context: int, stochastic: bool = True) -> DecisionTransformer:
    torch.manual_seed(seed)
    cfg = DTConfig(11, 3, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=context, stochastic=stochastic)
    return DecisionTransformer(cfg).eval()


# ---- masked means ----------------------------------------------------------------------------------------------


def test_masked_mean_hand_values_bool_and_float_masks_and_an_empty_mask():
    x = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    mask = torch.tensor([[False, True, True], [False, False, True]])
    assert masked_mean(x, mask).item() == pytest.approx((2 + 3 + 6) / 3)
    assert masked_mean(x, mask.float()).item() == masked_mean(x, mask).item()
    assert masked_mean(x, torch.zeros_like(mask)).item() == 0.0  # no real step: 0, not NaN
    # any real step: the plain masked mean, bitwise (the clamp at 1 does not act)
    y = torch.randn(4, 7, generator=torch.Generator().manual_seed(0))
    m = torch.rand(4, 7, generator=torch.Generator().manual_seed(1)) > 0.6
    assert masked_mean(y, m).item() == ((y * m.float()).sum() / m.float().sum()).item()


# ---- scoring stored windows with the policy --------------------------------------------------------------------


def test_policy_on_windows_equals_one_forward_per_window_in_any_chunking():
    model, c, n = tiny_dt(0, 4), 4, 7
    g = torch.Generator().manual_seed(2)
    windows = {"states": torch.randn(n, c, 11, generator=g), "actions": torch.rand(n, c, 3, generator=g) * 2 - 1,
               "rtg": torch.randn(n, c, 1, generator=g), "timesteps": torch.arange(c).repeat(n, 1),
               "mask": torch.ones(n, c, dtype=torch.bool)}  # fmt: skip
    windows["mask"][:3, :2] = False  # three left-padded rows
    mu, log_std = policy_on_windows(model, windows, chunk=3)
    assert mu.shape == log_std.shape == (n, 3)
    with torch.no_grad():
        for i in range(n):
            w = {k: v[i : i + 1] for k, v in windows.items()}
            mask = None if bool(w["mask"].all()) else w["mask"]
            mu_i, log_std_i = model(w["states"], w["actions"], w["rtg"], w["timesteps"], mask)
            torch.testing.assert_close(mu[i], mu_i[0, -1], rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(log_std[i], log_std_i[0, -1], rtol=1e-5, atol=1e-6)
    mu_all, _ = policy_on_windows(model, windows)  # one chunk: the same values
    torch.testing.assert_close(mu_all, mu, rtol=1e-5, atol=1e-6)
    # the scripts score their stored windows with this one function
    assert grpo_dt.policy_on_windows is ppo_dt.policy_on_windows is q_grpo_dt.policy_on_windows is policy_on_windows


# ---- the mean-action evaluation --------------------------------------------------------------------------------


def hand_rolled_episode(model, seed, target, context, mean, std, rtg_scale):
    """One episode, one environment, the window built by hand from lists: (return, length)."""
    env = make_env(ENV)
    obs, _ = env.reset(seed=seed)
    states, actions, tokens = [(obs - mean) / std], [], [target * rtg_scale]
    rtg, total, t = float(target), 0.0, 0
    while True:
        k = min(context, len(states))
        pad = context - k
        s = np.zeros((context, 11), np.float32)
        s[pad:] = np.array(states[-k:])
        a = np.zeros((context, 3), np.float32)
        a[pad : context - 1] = np.array(actions[-(k - 1) :]) if k > 1 else a[pad : context - 1]
        r = np.zeros((context, 1), np.float32)
        r[pad:, 0] = tokens[-k:]
        ts = np.zeros(context, np.int64)
        ts[pad:] = np.arange(t - k + 1, t + 1)
        m = np.arange(context) >= pad
        with torch.no_grad():
            mu, _ = model(torch.as_tensor(s)[None], torch.as_tensor(a)[None], torch.as_tensor(r)[None],
                          torch.as_tensor(ts)[None], None if m.all() else torch.as_tensor(m)[None])  # fmt: skip
        action = tanh_gaussian_mean_action(mu[0, -1]).numpy()
        obs, reward, terminated, truncated, _ = env.step(action)
        total += reward
        t += 1
        if terminated or truncated:
            env.close()
            return total, t
        rtg -= reward
        actions.append(action)
        states.append((obs - mean) / std)
        tokens.append(rtg * rtg_scale)


@pytest.mark.parametrize("context", [1, 3])
def test_evaluate_equals_a_hand_rolled_loop_per_episode(context):
    model = tiny_dt(1, context)
    mean, std = np.linspace(-0.5, 0.5, 11).astype(np.float32), np.linspace(0.5, 2.0, 11).astype(np.float32)
    returns, lengths = evaluate(model, ENV, 3, 3600.0, context, mean, std, 1e-3, 10_000, "cpu")
    for i in range(3):
        ret, length = hand_rolled_episode(model, 10_000 + i, 3600.0, context, mean, std, 1e-3)
        assert lengths[i] == length
        assert returns[i] == pytest.approx(ret, rel=1e-6)
    assert len(set(lengths.tolist())) > 1 or len(set(returns.tolist())) > 1  # the seeds give different episodes


def test_the_scripts_own_evaluations_score_as_the_shared_one():
    """GRPO-DT, PPO-DT, Q-guided GRPO-DT and ODT(+TD3) evaluate through their own rollout code (the same steps as
    their training rollouts); on one policy and seed they give the shared evaluation's returns and lengths."""
    context, mean, std = 3, np.zeros(11, np.float32), np.ones(11, np.float32)
    model = tiny_dt(4, context)
    returns, lengths = evaluate(model, ENV, 3, 3600.0, context, mean, std, 1e-3, 10_000, "cpu")
    g_returns, g_steps = grpo_dt.evaluate(model, ENV, 3, 3600.0, context, mean, std, 1e-3, 10_000, "cpu", False)
    np.testing.assert_allclose(g_returns, returns, rtol=1e-9)
    assert g_steps == lengths.sum()
    p_returns = ppo_dt.evaluate(model, ENV, 3, 3600.0, context, mean, std, 1e-3, 10_000, "cpu", False)
    np.testing.assert_allclose(p_returns, returns, rtol=1e-9)
    episodes, _ = q_grpo_dt.run_episodes(model, ENV, 3, 10_000, 3600.0, context, mean, std, 1e-3, "cpu",
                                         deterministic=True)  # fmt: skip
    np.testing.assert_allclose([e["return"] for e in episodes], returns, rtol=1e-9)
    assert [e["length"] for e in episodes] == lengths.tolist()
    # ODT(+TD3) sums float32 rewards; on MuJoCo its reward transform is the identity
    o_returns, o_lengths = odt_td3.evaluate(model, ENV, 3, 3600.0, context, mean, std, 1e-3, 10_000, "cpu")
    np.testing.assert_allclose(o_returns, returns, rtol=1e-6)
    assert o_lengths.tolist() == lengths.tolist()
    d_returns, d_lengths = evaluate(tiny_dt(5, context, stochastic=False), ENV, 2, 3600.0, context, mean, std, 1e-3,
                                    10_000, "cpu")  # fmt: skip
    o_returns, o_lengths = odt_td3.evaluate(tiny_dt(5, context, stochastic=False), ENV, 2, 3600.0, context, mean,
                                            std, 1e-3, 10_000, "cpu")  # fmt: skip
    np.testing.assert_allclose(o_returns, d_returns, rtol=1e-6)
    assert o_lengths.tolist() == d_lengths.tolist()
    assert iql.evaluate is evaluate  # IQL and pretraining call the shared one itself
    import pretrain_dt

    assert pretrain_dt.evaluate is evaluate


def test_episodes_step_drops_the_rtg_rolls_the_live_windows_and_keeps_passed_envs_open():
    """Episodes: the RTG drops by the (transformed) reward of the live rows only, the windows of the rows that go
    on roll to the normalised next state (with roll_ended also the rows that just ended), dead rows are not
    stepped, and a BatchEnv passed in stays open after close."""
    mean, std = np.full(11, 0.5, np.float32), np.full(11, 2.0, np.float32)
    eps = Episodes(ENV, 3, 2, 100.0, mean, std, 0.01, "cpu", seed=7)
    np.testing.assert_allclose(eps.window.states[:, -1].numpy(), (eps.obs - mean) / std, rtol=1e-6)
    np.testing.assert_allclose(eps.window.rtg[:, -1, 0].numpy(), 1.0)
    eps.envs.alive[1] = False  # as if row 1 had ended: it must not step, drop or roll
    action = np.full((3, 3), 0.5, np.float32)
    alive, obs, reward, _, _ = eps.step(action, rtg_reward=lambda r: 2 * r)
    assert alive.tolist() == [0, 2]
    np.testing.assert_allclose(eps.rtg[[0, 2]], 100.0 - 2 * reward[[0, 2]])
    assert eps.rtg[1] == 100.0
    np.testing.assert_allclose(eps.window.actions[[0, 2], -2].numpy(), 0.5)  # the action, one slot back
    np.testing.assert_allclose(eps.window.states[[0, 2], -1].numpy(), (obs[[0, 2]] - mean) / std, rtol=1e-6)
    np.testing.assert_allclose(eps.window.rtg[[0, 2], -1, 0].numpy(), eps.rtg[[0, 2]] * 0.01, rtol=1e-6)
    assert not bool(eps.window.mask[1, -2])  # row 1's window did not roll
    eps.close()

    envs = BatchEnv(ENV, 2)
    eps = Episodes(ENV, 2, 1, 0.0, mean, std, 1.0, "cpu", seed=3, envs=envs)
    eps.envs.alive[0] = False
    before = eps.window.states[1].clone()
    eps.step(np.zeros((2, 3), np.float32), roll_ended=True)
    assert not torch.equal(eps.window.states[1], before)  # rolled, context 1: only the newest slot is written
    eps.close()
    assert envs.reset(0).shape == (2, 11)  # still open
    envs.close()


def test_score_metrics_hand_values_and_a_non_finite_return_stops_the_run():
    returns = np.array([100.0, 300.0])
    row = score_metrics(returns, lambda r: r / 10, "iteration 3", length=7.5)
    assert row == {"eval/normalized_score": 20.0, "eval/normalized_score_std": 10.0, "eval/return": 200.0,
                   "eval/length": 7.5}  # fmt: skip
    assert "eval/length" not in score_metrics(returns, lambda r: r, "x")
    with pytest.raises(NonFiniteError, match="iteration 3"):
        score_metrics(np.array([1.0, np.nan]), lambda r: r, "iteration 3")


@pytest.mark.parametrize("entropy, rises", [(-4.0, True), (-2.0, False)])
def test_entropy_dual_step_raises_the_temperature_below_the_target_and_clears_its_gradient(entropy, rises):
    """target -3: H = -4 (too little entropy) raises the temperature, H = -2 lowers it; one SGD step of lr 0.1 on
    log t moves it by exactly -0.1 * t * (H - target), and no gradient is left behind."""
    log_t = torch.zeros((), requires_grad=True)
    opt = torch.optim.SGD([log_t], lr=0.1)
    h = torch.tensor(entropy, requires_grad=True)  # the policy's entropy: only the temperature's graph is stepped
    entropy_dual_step(log_t.exp(), opt, h, -3.0)
    assert float(log_t.detach()) == pytest.approx(-0.1 * 1.0 * (entropy + 3.0))
    assert (float(log_t.detach()) > 0) == rises
    assert log_t.grad is None and h.grad is None


# ---- the reward transform --------------------------------------------------------------------------------------


def test_transform_reward_per_family_keeps_the_dtype():
    r = np.array([0.0, 1.0, 200.0], np.float32)
    expected = {"hammer": [0.0, 0.001, 0.2], "pen": [0.0, 0.01, 2.0], "door": [0.0, 0.01, 2.0],
                "antmaze": [-1.0, 0.0, 199.0]}  # fmt: skip
    for family in {spec.family for spec in DATASETS.values()}:
        out = transform_reward(family, r)
        np.testing.assert_allclose(out, expected.get(family, r), rtol=1e-7)
        assert out.dtype == np.float32
    assert transform_reward("hammer", 50.0) == 0.05  # floats too
    # the scripts: ODT+TD3 transforms float32 rewards (as its data are), Q-guided GRPO-DT the rewards as given
    np.testing.assert_array_equal(odt_td3.reward_transform(np.float64(r), "hammer-human-v1"), r / np.float32(1000))
    assert q_grpo_dt.transform_reward is transform_reward


def test_antmaze_leaves_no_maze_xml_in_the_temp_dir_and_still_resets_and_steps(tmp_path, monkeypatch):
    """Failed before: gymnasium-robotics 1.4.2 wrote $TMPDIR/ant_maze<time>.xml for each env made and never removed
    it (525 files in /tmp after two test runs). The env still resets and steps once its file is gone."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where TemporaryDirectory() puts it
    envs = [make_env("antmaze-umaze-v2") for _ in range(2)]
    assert os.listdir(tmp_path) == []
    first = [env.reset(seed=3)[0] for env in envs]
    np.testing.assert_array_equal(first[0], first[1])
    obs, *_ = envs[0].step(np.zeros(envs[0].action_space.shape, np.float32))
    assert obs.shape == (29,) and np.isfinite(obs).all() and not np.array_equal(obs, first[0])
    for env in envs:
        env.close()


# ---- segment sampling ------------------------------------------------------------------------------------------


def flat_arrays(lengths, seed):
    rng = np.random.default_rng(seed)
    n = int(sum(lengths))
    return {"lengths": np.array(lengths), "offsets": np.concatenate([[0], np.cumsum(lengths)[:-1]]),
            "states": rng.normal(size=(n, 2)).astype(np.float32), "rtg": rng.normal(size=n).astype(np.float32),
            "critic_rewards": rng.normal(size=n).astype(np.float32),
            "terminals": (rng.random(n) < 0.1).astype(np.float32), "timesteps": np.concatenate(
                [np.arange(t) for t in lengths])}  # fmt: skip


def test_sample_segments_equals_a_per_row_loop_with_the_same_draws():
    flat, K, B = flat_arrays([3, 7, 12], 0), 5, 64
    batch = sample_segments(flat, K, B, np.random.default_rng(7), "cpu")
    rng = np.random.default_rng(7)  # the same draws, in ODT's order: trajectories, then starts
    traj = sample_trajectory_indices(flat["lengths"], B, rng)
    start = rng.integers(0, flat["lengths"][traj])
    assert set(batch) == {"states", "rtg", "critic_rewards", "terminals", "timesteps", "mask"}
    assert batch["rtg"].shape == (B, K, 1) and batch["timesteps"].dtype == torch.int64
    for b in range(B):
        first = flat["offsets"][traj[b]] + start[b]
        last = flat["offsets"][traj[b]] + min(start[b] + K, flat["lengths"][traj[b]])
        n_real = last - first
        assert batch["mask"][b].tolist() == [False] * (K - n_real) + [True] * n_real
        for key in ("states", "critic_rewards", "terminals", "timesteps"):
            expected = np.zeros((K, *flat[key].shape[1:]), flat[key].dtype)
            expected[K - n_real :] = flat[key][first:last]
            np.testing.assert_array_equal(batch[key][b].numpy(), expected)
        np.testing.assert_array_equal(batch["rtg"][b, K - n_real :, 0].numpy(), flat["rtg"][first:last])
        assert not batch["rtg"][b, : K - n_real].any()


def test_segment_batcher_draws_what_sample_segments_draws_and_the_scripts_use_it():
    rng = np.random.default_rng(3)
    trajectories = [{"observations": rng.normal(size=(t, 2)), "actions": rng.uniform(-1, 1, (t, 1)),
                     "rewards": rng.normal(size=t), "terminals": np.arange(t) == t - 1} for t in (4, 9, 6)]  # fmt: skip
    mean, std = np.array([0.1, -0.2]), np.array([1.5, 0.5])
    batcher = SegmentBatcher(trajectories, 4, 0.5, mean, std)
    batch = batcher.sample(32, np.random.default_rng(11))
    flat = {"lengths": batcher.lengths, "offsets": batcher.offsets, "states": batcher.states, "rtg": batcher.rtg,
            "timesteps": batcher.timesteps}  # fmt: skip
    again = sample_segments(flat, 4, 32, np.random.default_rng(11))
    for key in again:
        torch.testing.assert_close(batch[key], again[key], rtol=0, atol=0)
    assert batch["rtg"][:, -1, 0].abs().sum() > 0  # the RTG reaches the batch
    assert odt_td3.sample_segments is iql.sample_segments is sample_segments


# ---- TD3: the target and Polyak averaging ----------------------------------------------------------------------


class HandTwin(nn.Module):
    def forward(self, s, a):  # Q1 = 10 a, Q2 = 10 a + s: the min is Q1 where s > 0
        q = 10.0 * a.sum(-1)
        return q, q + s.sum(-1)


def test_td3_target_hand_values_noise_clip_action_clip_min_of_twins_and_done():
    next_states = torch.tensor([[1.0], [-1.0], [1.0], [1.0]])
    next_actions = torch.tensor([[0.0], [0.0], [0.95], [0.0]])
    noise = torch.tensor([[10.0], [0.5], [1.0], [-10.0]])  # 0.2 * noise: 2 -> clip 0.5, 0.1, 0.2, -2 -> -0.5
    rewards = torch.ones(4)
    done = torch.tensor([False, False, False, True])
    y = td3_target(HandTwin(), next_states, next_actions, rewards, done, 0.9, 0.2, 0.5, noise)
    # row 0: a' = 0.5, min(5, 6) -> 1 + 4.5; row 1: a' = 0.1, min(1, 0) = 0 -> 1;
    # row 2: a' = clip(0.95 + 0.2) = 1, min(10, 11) -> 1 + 9; row 3: terminal -> r
    torch.testing.assert_close(y, torch.tensor([5.5, 1.0, 10.0, 1.0]))
    torch.testing.assert_close(td3_target(HandTwin(), next_states, next_actions, rewards, done.float(), 0.9, 0.2, 0.5,
                                          noise), y)  # 0/1 float flags: the same  # fmt: skip
    # drawn noise: sigma * N(0, 1), clipped to +-noise_clip
    torch.manual_seed(0)
    seen = {}

    def critic(s, a):
        seen["a"] = a
        return a.sum(-1), a.sum(-1)

    td3_target(critic, torch.zeros(20000, 1), torch.zeros(20000, 3), torch.zeros(20000),
               torch.zeros(20000, dtype=torch.bool), 0.99, 0.2, 0.5)  # fmt: skip
    assert seen["a"].abs().max().item() == pytest.approx(0.5)  # 0.2 * N(0, 1) passes 2.5 sigma in 60000 draws
    assert seen["a"].std().item() == pytest.approx(0.2, rel=0.05)
    assert odt_td3.td3_target is q_grpo_dt.td3_target is td3_target


def test_twin_critic_is_two_independent_mlps_with_an_optional_parameter_free_layer_norm():
    torch.manual_seed(0)
    critic = TwinCritic(2, 1, 8, layer_norm=True)
    norms = [m for m in critic.modules() if isinstance(m, nn.LayerNorm)]
    assert len(norms) == 4 and all(m.weight is None for m in norms)  # 2 per MLP, no scale or shift
    s, a = torch.randn(5, 2), torch.randn(5, 1)
    q1, q2 = critic(s, a)
    assert q1.shape == q2.shape == (5,) and not torch.equal(q1, q2)
    torch.testing.assert_close(q1, critic.q1(torch.cat([s, a], -1))[:, 0])
    assert not any(isinstance(m, nn.LayerNorm) for m in TwinCritic(2, 1, 8).modules())
    assert odt_td3.TwinCritic is q_grpo_dt.TwinCritic is TwinCritic


def test_polyak_update_tau_0_1_and_a_hand_value():
    def pair():
        target, source = nn.Linear(2, 1), nn.Linear(2, 1)
        with torch.no_grad():
            target.weight.copy_(torch.tensor([[1.0, 2.0]]))
            target.bias.fill_(4.0)
            source.weight.copy_(torch.tensor([[3.0, -2.0]]))
            source.bias.fill_(0.0)
        return target, source

    target, source = pair()
    polyak_update(target, source, 0.0)
    assert target.weight.tolist() == [[1.0, 2.0]] and target.bias.tolist() == [4.0]
    polyak_update(target, source, 1.0)
    assert target.weight.tolist() == [[3.0, -2.0]] and target.bias.tolist() == [0.0]
    for lerp in (True, False):  # both roundings of the update: the same hand value
        target, source = pair()
        polyak_update(target, source, 0.25, lerp=lerp)  # 0.75 t + 0.25 s
        assert target.weight.tolist() == [[1.5, 1.0]] and target.bias.tolist() == [3.0]
        polyak_update(target, source, 1.0, lerp=lerp)
        assert target.weight.tolist() == [[3.0, -2.0]]
    torch.manual_seed(0)
    a, b = nn.Linear(50, 50), nn.Linear(50, 50)
    c = copy.deepcopy(a)
    polyak_update(a, b, 0.005)
    polyak_update(c, b, 0.005, lerp=False)
    torch.testing.assert_close(a.weight, c.weight, rtol=1e-6, atol=1e-7)  # equal but for the last bits
    assert odt_td3.polyak_update is iql.polyak_update is q_grpo_dt.polyak_update is polyak_update


# ---- copies kept on purpose ------------------------------------------------------------------------------------


def test_q_grpo_dt_keeps_grpo_dts_group_advantage_active_sampling_and_fifo():
    """Q-guided GRPO-DT keeps its own copy of GRPO-DT's Eq. (normalization), Delta_r filter, active sampling and
    FIFO, so that it reads alone; the copies must give the same values."""
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(5, 4)) * 10
    rewards[2] = 3.0  # a group with zero spread
    for delta_r in (0.0, 2.0):
        a, keep = grpo_dt.group_advantages(rewards, delta_r)
        qa, qkeep = q_grpo_dt.group_advantages(rewards, delta_r)
        np.testing.assert_array_equal(a, qa)
        np.testing.assert_array_equal(keep, qkeep)
    variance = rng.random((9, 3))
    np.testing.assert_array_equal(grpo_dt.active_sampling_probs(variance), q_grpo_dt.active_sampling_probs(variance))
    new = {"x": torch.arange(6.0)}
    buf = grpo_dt.append_fifo(grpo_dt.append_fifo(None, new, 4), new, 4)
    qbuf = q_grpo_dt.append_fifo(q_grpo_dt.append_fifo(None, new, 4), new, 4)
    assert buf["x"].tolist() == qbuf["x"].tolist() == [2.0, 3.0, 4.0, 5.0]
    # the one-step clipped surrogate is GRPO-DT's sequence-level one with sub-trajectories of one step
    ratio, adv = torch.tensor([0.5, 1.1, 1.5, 0.9]), torch.tensor([1.0, -1.0, 2.0, -0.5])
    s, f = q_grpo_dt.clipped_objective(ratio, adv, 0.2)
    gs, gf = grpo_dt.clipped_objective(ratio, adv, 0.2, torch.ones(4, 1, dtype=torch.bool))
    assert (s.item(), f.item()) == (gs.item(), gf.item())


# ---- ODT's trajectory replay, as both baselines use it (common/replay.py) ----------------------------------------


def test_the_baselines_use_the_one_replay():
    """ODT+TD3 and IQL call common/replay.py's pieces themselves (no copy left to drift)."""
    for name in ("collect_iteration", "prepare_offline", "hindsight_relabel", "seed_replay", "push_fifo",
                 "flatten_replay", "replay_row", "replay_for_checkpoint", "replay_from_checkpoint"):  # fmt: skip
        assert getattr(odt_td3, name) is getattr(iql, name) is getattr(replay, name), name


def test_a_checkpoint_keeps_the_replays_offline_trajectories_by_index_and_gets_the_same_objects_back(tmp_path):
    rng = np.random.default_rng(0)

    def trajectory(n, reward):
        return {"observations": rng.normal(size=(n, 11)).astype(np.float32), "rewards": np.full(n, reward, np.float32)}

    offline = [trajectory(n, r) for n, r in ((400, 1.0), (300, 3.0), (500, 2.0))]
    online = trajectory(200, 5.0)
    live = replay.push_fifo(replay.seed_replay(offline, 3), [online], 3)  # the worst offline one has left
    assert [len(t["rewards"]) for t in live] == [300, 500, 200]  # returns 900, 1000; the online one
    saved = replay.replay_for_checkpoint(live, offline)
    assert (
        saved[:2] == [{"offline": 1, "steps": 300, "return": 900.0}, {"offline": 2, "steps": 500, "return": 1000.0}]
        and saved[2] is online
    )
    torch.save(saved, tmp_path / "packed.pt")
    torch.save(live, tmp_path / "whole.pt")
    packed, whole = (tmp_path / "packed.pt").stat().st_size, (tmp_path / "whole.pt").stat().st_size
    assert packed < 20_000 < 40_000 < whole  # the online trajectory's 200 x 12 floats, not the offline 800 x 12
    back = replay.replay_from_checkpoint(torch.load(tmp_path / "packed.pt", weights_only=False), offline)
    assert back[0] is offline[1] and back[1] is offline[2]  # this start's own objects: saved again by index
    assert np.array_equal(back[2]["observations"], online["observations"])
    # a checkpoint written before holds every trajectory whole: the offline ones come back as this start's own
    # objects (its next checkpoint is small), the online one as it was
    old = torch.load(tmp_path / "whole.pt", weights_only=False)
    back = replay.replay_from_checkpoint(old, offline)
    assert back[0] is offline[1] and back[1] is offline[2] and back[2] is old[2]
    old[1]["observations"][-1, 0] += 1.0  # one number away from offline[2]: not its twin
    assert replay.replay_from_checkpoint(old, offline)[1] is old[1]
    # a dataset file that changed since the run started is one line, not another replay
    for changed in (offline[:2], [offline[0], offline[1], trajectory(499, 2.0)], [*offline[:2], trajectory(500, 2.5)]):
        with pytest.raises(UserError, match="the dataset file changed since the run started"):
            replay.replay_from_checkpoint(saved, changed)


def test_hindsight_relabel_and_next_observations_by_hand():
    traj = {"observations": np.array([[0.0], [1.0], [2.0]], np.float32), "rewards": np.array([1.0, 2.0, 3.0]),
            "rollout_rtg": np.array([3.6, 3.599, 3.597], np.float32)}  # fmt: skip
    replay.hindsight_relabel(traj, 0.5)
    assert traj["rtg"].dtype == np.float32 and traj["rtg"].tolist() == [3.0, 2.5, 1.5]  # 0.5 * (6, 5, 3)
    assert traj["rollout_rtg"].tolist() == np.array([3.6, 3.599, 3.597], np.float32).tolist()  # kept apart
    replay.with_next_observations(traj)
    assert traj["next_observations"].ravel().tolist() == [1.0, 2.0, 2.0]  # obs[t+1], the last step's own at the end
    given = {"observations": traj["observations"], "next_observations": np.full((3, 1), 7.0)}
    assert replay.with_next_observations(given)["next_observations"].ravel().tolist() == [7.0] * 3  # kept


def test_prepare_offline_transforms_where_asked_then_builds_the_rtg_tokens_from_those_rewards():
    def offline():
        return [{"observations": np.array([[0.0], [1.0]], np.float32), "rewards": np.array([100.0, 300.0], np.float32)}]

    (raw,) = replay.prepare_offline(offline(), 0.5)  # IQL: the data's own rewards
    assert raw["rewards"].tolist() == [100.0, 300.0] and raw["rtg"].tolist() == [200.0, 150.0]
    assert raw["next_observations"].ravel().tolist() == [1.0, 1.0]
    (moved,) = replay.prepare_offline(offline(), 0.5, reward_fn=lambda r: r / 100.0)  # ODT+TD3: transformed first
    assert moved["rewards"].tolist() == [1.0, 3.0] and moved["rtg"].tolist() == [2.0, 1.5]


def test_replay_row_logs_the_new_trajectories_raw_returns_and_the_replay_after_the_push():
    new = [{"rewards": np.zeros(2), "raw_rewards": np.array([1.0, 2.0])}, {"rewards": np.zeros(4), "raw_rewards":
           np.array([0.5, 0.5, 0.5, 0.5])}]  # fmt: skip
    flat = {"lengths": np.array([3, 2, 4])}
    assert replay.replay_row(new, [None] * 3, flat) == {"rollout/return": 2.5, "rollout/length": 3.0,
                                                         "rollout/trajectories": 2, "replay/trajectories": 3,
                                                         "replay/steps": 9}  # fmt: skip


def test_seed_replay_keeps_the_best_ascending_by_return_and_the_fifo_drops_the_oldest():
    def traj(ret, name):
        return {"rewards": np.full(2, ret / 2, np.float32), "name": name}

    offline = [traj(5.0, "a"), traj(1.0, "b"), traj(9.0, "c"), traj(5.0, "d"), traj(7.0, "e")]
    replay_list = replay.seed_replay(offline, 3)
    assert [t["name"] for t in replay_list] == ["d", "e", "c"]  # the top 3, ascending: the worst leaves first
    assert [t["name"] for t in replay.seed_replay(offline, 10)] == ["b", "a", "d", "e", "c"]  # ties keep their order
    pushed = replay.push_fifo(replay_list, [traj(-1.0, "f"), traj(-2.0, "g")], 3)
    assert [t["name"] for t in pushed] == ["c", "f", "g"] and len(replay_list) == 3  # the input list is unchanged
    assert [t["name"] for t in replay.push_fifo(replay_list, [traj(0.0, "h")], 5)] == ["d", "e", "c", "h"]


def test_flatten_replay_equals_a_per_trajectory_loop():
    rng = np.random.default_rng(0)
    mean, std = np.array([0.5, -1.0], np.float32), np.array([2.0, 0.25], np.float32)
    trajs = []
    for n in (3, 1, 5):
        t = {"observations": rng.normal(size=(n, 2)), "next_observations": rng.normal(size=(n, 2)),
             "actions": rng.normal(size=(n, 1)), "rewards": rng.normal(size=n), "rtg": rng.normal(size=n),
             "terminals": rng.random(n) < 0.5}  # fmt: skip
        trajs.append(t)

    def reward_fn(r):
        return 2 * r - 1

    flat = replay.flatten_replay(trajs, mean, std, reward_fn)
    assert flat["lengths"].tolist() == [3, 1, 5] and flat["offsets"].tolist() == [0, 3, 4]
    for i, t in enumerate(trajs):
        for j in range(len(t["rewards"])):
            row = flat["offsets"][i] + j
            assert flat["timesteps"][row] == j
            np.testing.assert_array_equal(flat["states"][row], ((t["observations"][j] - mean) / std).astype(np.float32))
            np.testing.assert_array_equal(flat["next_states"][row],
                                          ((t["next_observations"][j] - mean) / std).astype(np.float32))  # fmt: skip
            assert flat["actions"][row] == np.float32(t["actions"][j, 0])
            assert flat["rtg"][row] == np.float32(t["rtg"][j])
            assert flat["rewards"][row] == reward_fn(np.float32(t["rewards"][j]))
            assert flat["terminals"][row] == float(t["terminals"][j])
    assert {flat[k].dtype for k in ("states", "next_states", "actions", "rtg", "rewards", "terminals")} == {
        np.dtype(np.float32)
    }
    np.testing.assert_array_equal(replay.flatten_replay(trajs, mean, std)["rewards"],
                                  np.concatenate([t["rewards"] for t in trajs]).astype(np.float32))  # fmt: skip


def test_collected_trajectories_record_the_tokens_the_dt_saw_and_the_true_terminals():
    """IQL's rule (raw rewards, true terminals) on hopper, whose random-policy episodes fall before the time limit."""
    torch.manual_seed(0)
    model, mean, std = tiny_dt(3, 2), np.zeros(11, np.float32), np.ones(11, np.float32)
    trajs, steps = replay.collect_trajectories(model, ENV, 2, 7, 3600.0, 2, mean, std, 1e-3, "cpu")
    assert steps == sum(len(t["rewards"]) for t in trajs)
    for t in trajs:
        r = t["raw_rewards"].astype(np.float64)
        np.testing.assert_array_equal(t["rewards"], t["raw_rewards"])
        expected = 1e-3 * (3600.0 - np.concatenate([[0.0], np.cumsum(r)[:-1]]))  # g_online minus the rewards so far
        np.testing.assert_allclose(t["rollout_rtg"], expected, rtol=1e-6)
        np.testing.assert_array_equal(t["observations"][1:], t["next_observations"][:-1])
        assert len(t["rewards"]) < 1000 and t["terminals"].tolist() == [False] * (len(r) - 1) + [True]  # a fall


def test_collected_trajectories_on_a_time_out_mark_the_end_only_where_asked_and_drop_by_the_reward_fn():
    """ODT+TD3's rule: the RTG tokens drop by the transformed rewards, the last step is terminal; pen only times out."""

    def reward_fn(r):
        return np.asarray(r, np.float32) / 100.0

    torch.manual_seed(0)
    cfg = DTConfig(45, 24, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=2)
    model, mean, std = DecisionTransformer(cfg).eval(), np.zeros(45, np.float32), np.ones(45, np.float32)
    (t,), _ = replay.collect_trajectories(model, "pen-human-v1", 1, 3, 120.0, 2, mean, std, 1.0, "cpu")
    assert len(t["rewards"]) == 100 and not t["terminals"].any()  # a time-out is no terminal
    (t,), _ = replay.collect_trajectories(model, "pen-human-v1", 1, 3, 120.0, 2, mean, std, 1.0, "cpu",
                                          reward_fn=reward_fn, end_terminal=True)  # fmt: skip
    assert t["terminals"].tolist() == [False] * 99 + [True]
    np.testing.assert_array_equal(t["rewards"], reward_fn(t["raw_rewards"]))
    assert np.abs(t["raw_rewards"]).max() > 0.1  # the transform is visible
    expected = 120.0 - np.concatenate([[0.0], np.cumsum(t["rewards"].astype(np.float64))[:-1]])
    np.testing.assert_allclose(t["rollout_rtg"], expected, rtol=1e-6)


def test_a_deterministic_dt_explores_with_clipped_gaussian_noise_from_the_rng():
    model, mean, std = tiny_dt(5, 2, stochastic=False), np.zeros(11, np.float32), np.ones(11, np.float32)
    plain, _ = replay.collect_trajectories(model, ENV, 2, 7, 3600.0, 2, mean, std, 1e-3, "cpu", explore=False)
    quiet, _ = replay.collect_trajectories(
        model, ENV, 2, 7, 3600.0, 2, mean, std, 1e-3, "cpu", rng=np.random.default_rng(0)
    )
    for a, b in zip(plain, quiet):  # noise 0: the plain action
        np.testing.assert_array_equal(a["actions"], b["actions"])
    noisy, _ = replay.collect_trajectories(model, ENV, 2, 7, 3600.0, 2, mean, std, 1e-3, "cpu",
                                           exploration_noise=3.0, rng=np.random.default_rng(0))  # fmt: skip
    first = np.stack([t["actions"][0] for t in plain])  # the first step's plain action of each environment
    z = np.random.default_rng(0).standard_normal(first.shape)
    expected = np.clip(first + 3.0 * z, -1.0, 1.0).astype(np.float32)
    np.testing.assert_array_equal(np.stack([t["actions"][0] for t in noisy]), expected)
    assert (expected == 1.0).any() or (expected == -1.0).any()  # the clip was exercised
    assert all(np.abs(t["actions"]).max() <= 1.0 for t in noisy)


def test_collect_iteration_rounds_until_min_env_steps_with_consecutive_seeds():
    model, mean, std = tiny_dt(6, 2), np.zeros(11, np.float32), np.ones(11, np.float32)
    torch.manual_seed(0)
    trajs, steps = replay.collect_iteration(model, ENV, 1, 60, 1, 5, 3600.0, 2, mean, std, 1e-3, "cpu")
    lengths = [len(t["rewards"]) for t in trajs]
    assert steps == sum(lengths) >= 60 > steps - lengths[-1]  # the round that crosses min_env_steps is the last
    assert len(trajs) >= 2
    # round r resets at seed * stride + the episodes before this iteration + r
    for r, t in enumerate(trajs):
        envs = BatchEnv(ENV, 1)
        first_obs = envs.reset(replay.ROLLOUT_SEED_STRIDE + 5 + r)[0]
        np.testing.assert_array_equal(t["observations"][0], first_obs.astype(np.float32))
        envs.close()
    trajs, steps = replay.collect_iteration(model, ENV, 3, 0, 1, 0, 3600.0, 2, mean, std, 1e-3, "cpu")
    assert len(trajs) == 3 and steps == sum(len(t["rewards"]) for t in trajs)  # one round whatever the minimum
