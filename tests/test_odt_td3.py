"""ODT+TD3 / ODT (odt_td3.py): the pieces with values that can fail, and resumable end-to-end runs."""

import copy
import os
import signal
import subprocess
import sys
import time

import helpers
import numpy as np
import pytest
import torch
import torch.nn as nn
from helpers import HOPPER, ROOT, metrics_rows, ok, script_env

import odt_td3
from common.envs import DATASETS
from common.model import DecisionTransformer, DTConfig
from common.replay import ROLLOUT_SEED_STRIDE, with_next_observations

# ---- the actor loss MSE + alpha * (-Q1) --------------------------------------------------------


class ToyCritic(nn.Module):
    """Q1(s, a) = sum(s) + 2 sum(a), Q2 = Q1 + 1."""

    def forward(self, s, a):
        q1 = s.sum(-1) + 2.0 * a.sum(-1)
        return q1, q1 + 1.0


def test_actor_loss_hand_computed():
    states = torch.tensor([[[0.0], [1.0], [2.0]]])  # [B=1, K=3, 1]
    pred = torch.tensor([[[9.0, 9.0], [0.5, 0.0], [0.0, 1.0]]])  # first position is padding
    target = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]]])
    mask = torch.tensor([[False, True, True]])
    loss, mse, q1 = odt_td3.odt_td3_actor_loss(ToyCritic(), states, pred, target, mask, alpha=0.1)
    # MSE over real positions and action dims: ((0.25 + 0) / 2 + (1 + 0) / 2) / 2 = 0.3125
    assert mse.item() == pytest.approx(0.3125)
    # Q1 at the real positions: 1 + 2 * 0.5 = 2, 2 + 2 * 1 = 4; mean 3
    assert q1.item() == pytest.approx(3.0)
    assert loss.item() == pytest.approx(0.3125 - 0.1 * 3.0)
    loss0, _, _ = odt_td3.odt_td3_actor_loss(ToyCritic(), states, pred, target, mask, alpha=0.0)
    assert loss0.item() == pytest.approx(0.3125)


def test_actor_loss_gradient_pushes_actions_up_the_critic():
    pred = torch.zeros(1, 1, 2, requires_grad=True)
    loss, _, _ = odt_td3.odt_td3_actor_loss(ToyCritic(), torch.zeros(1, 1, 1), pred, torch.zeros(1, 1, 2),
                                            torch.ones(1, 1, dtype=torch.bool), alpha=0.5)  # fmt: skip
    loss.backward()
    np.testing.assert_allclose(pred.grad.numpy().ravel(), [-1.0, -1.0])  # d/da (-0.5 * 2 a), MSE grad 0 at a = 0


# ---- the TD3 target on the window shifted one step ---------------------------------------------


def test_shifted_window_is_the_next_step():
    B, K = 1, 3
    batch = {
        "states": torch.tensor([[[0.0], [1.0], [2.0]]]),
        "next_states": torch.tensor([[[1.0], [2.0], [3.0]]]),
        "actions": torch.tensor([[[10.0], [11.0], [12.0]]]),
        "rtg": torch.tensor([[[0.9], [0.8], [0.5]]]),
        "rewards": torch.tensor([[100.0, 300.0, 200.0]]),
        "timesteps": torch.tensor([[4, 5, 6]]),
        "mask": torch.tensor([[False, True, True]]),
    }
    nxt = odt_td3.shifted_window(batch, rtg_scale=1e-3)
    assert nxt["states"].shape == (B, K, 1)
    np.testing.assert_allclose(nxt["states"].ravel(), [1.0, 2.0, 3.0])  # last = next obs of the newest step
    np.testing.assert_allclose(nxt["actions"].ravel(), [11.0, 12.0, 0.0])
    np.testing.assert_allclose(nxt["rtg"].ravel(), [0.8, 0.5, 0.5 - 0.2], rtol=1e-6)
    assert nxt["timesteps"].tolist() == [[5, 6, 7]]
    assert nxt["mask"].tolist() == [[True, True, True]]


def test_td3_target_smoothing_clip_min_of_twins_and_done_mask():
    class Twin(nn.Module):
        def forward(self, s, a):  # Q1 = 10 a, Q2 = 10 a + s: the min is Q1 where s > 0
            q = 10.0 * a.sum(-1)
            return q, q + s.sum(-1)

    next_states = torch.tensor([[1.0], [-1.0], [1.0], [1.0]])
    next_actions = torch.tensor([[0.0], [0.0], [0.95], [0.0]])
    noise = torch.tensor([[10.0], [0.5], [1.0], [-10.0]])  # 0.2 * noise: 2 -> clip 0.5, 0.1, 0.2, -2 -> -0.5
    rewards = torch.tensor([1.0, 1.0, 1.0, 1.0])
    terminals = torch.tensor([0.0, 0.0, 0.0, 1.0])
    y = odt_td3.td3_target(Twin(), next_states, next_actions, rewards, terminals, 0.9, 0.2, 0.5, noise)
    # row 0: a' = 0.5 (clipped noise), min(5, 6) = 5 -> 1 + 0.9 * 5
    # row 1: a' = 0.1, min(1, 0) = 0 (Q2 is lower) -> 1
    # row 2: a' = clip(0.95 + 0.2, -1, 1) = 1, min(10, 11) -> 1 + 9
    # row 3: terminal -> 1
    np.testing.assert_allclose(y.numpy(), [1 + 0.9 * 5, 1.0, 10.0, 1.0], rtol=1e-6)


def test_critic_step_targets_come_from_the_target_dt_on_the_shifted_window():
    """The target DT's prediction at position t of the shifted window is its action for step t+1."""
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(2, 1, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=3,
                                         stochastic=False)).eval()  # fmt: skip
    traj = {"observations": np.arange(10, dtype=np.float32).reshape(5, 2), "actions": np.zeros((5, 1), np.float32),
            "rewards": np.ones(5, np.float32), "terminals": np.zeros(5, bool)}  # fmt: skip
    traj = odt_td3.hindsight_relabel(with_next_observations(traj), 0.1)
    flat = odt_td3.flatten_replay([traj], np.zeros(2, np.float32), np.ones(2, np.float32))
    full = {k: torch.as_tensor(v)[None] for k, v in flat.items() if k in ("states", "actions", "rtg", "timesteps")}
    full["rtg"] = full["rtg"][..., None]
    # the window of steps 0..2 and its shift; the latter must predict what the window ending at step 3 predicts
    window = {k: v[:, 0:3] for k, v in full.items()}
    window.update(
        next_states=torch.as_tensor(flat["next_states"])[None, 0:3],
        rewards=torch.as_tensor(flat["rewards"])[None, 0:3],
        mask=torch.ones(1, 3, dtype=torch.bool),
    )
    nxt = odt_td3.shifted_window(window, 0.1)
    with torch.no_grad():
        a_shift = model(nxt["states"], nxt["actions"], nxt["rtg"], nxt["timesteps"], nxt["mask"])
        a_direct = model(full["states"][:, 1:4], full["actions"][:, 1:4], full["rtg"][:, 1:4])
    torch.testing.assert_close(a_shift[:, -1], a_direct[:, -1])


# ---- online trajectories: transformed rewards in the RTG tokens, a terminal flag at the end ----------------


def test_pen_rollout_transforms_rewards_scales_rtg_and_ends_terminal():
    """main.py wraps pen in TransformReward(r / 100), RTG scale 1; evaluation.py ends with terminals[-1] = 1."""
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(45, 24, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=2,
                                         stochastic=False))  # fmt: skip
    mean, std = np.zeros(45, np.float32), np.ones(45, np.float32)
    a = odt_td3.resolve(odt_td3.Args(env_id="pen-human-v1", min_env_steps=0))  # one round: one trajectory
    trajs, steps = odt_td3.online_rollouts(model, a, mean, std, "cpu", np.random.default_rng(0), 0)
    (t,) = trajs
    assert steps == len(t["rewards"]) == 100  # D4RL's pen episode: 100 steps, a time-out, never a termination
    # the last step of an online trajectory is terminal even though the episode timed out
    assert t["terminals"].tolist() == [False] * 99 + [True]
    assert np.abs(t["raw_rewards"]).max() > 0.1
    np.testing.assert_allclose(t["rewards"], t["raw_rewards"] / 100.0, rtol=1e-6)
    # RTG tokens: 1.0 * (120 - the transformed rewards so far)
    expected = 1.0 * (120.0 - np.concatenate([[0.0], np.cumsum(t["rewards"].astype(np.float64))[:-1]]))
    np.testing.assert_allclose(t["rollout_rtg"], expected, rtol=1e-5)
    # evaluation is the same rollout without the exploration noise, and reports the raw return (the D4RL score's)
    a.exploration_noise = 0.0
    (quiet,), _ = odt_td3.online_rollouts(model, a, mean, std, "cpu", np.random.default_rng(0), 0)
    assert not np.array_equal(quiet["actions"], t["actions"])  # the noise was there
    returns, lengths = odt_td3.evaluate(model, "pen-human-v1", 1, a.online_rtg, a.eval_context, mean, std,
                                        a.rtg_scale, a.seed * ROLLOUT_SEED_STRIDE, "cpu")  # fmt: skip
    assert lengths.tolist() == [100]
    assert returns[0] == float(np.sum(quiet["raw_rewards"], dtype=np.float64))


def test_a_terminal_online_trajectory_stops_the_critic_target_at_its_last_step():
    """The flag of a timed-out online trajectory reaches the TD target through the replay and the sampler."""
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(11, 3, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=2,
                                         stochastic=False))  # fmt: skip
    mean, std = np.zeros(11, np.float32), np.ones(11, np.float32)
    a = odt_td3.resolve(odt_td3.Args(env_id="hopper-random-v2", eval_context=2, rollout_envs=2, min_env_steps=0))
    trajs, _ = odt_td3.online_rollouts(model, a, mean, std, "cpu", np.random.default_rng(0), 0)
    trajs = [odt_td3.hindsight_relabel(t, 1e-3) for t in trajs]
    flat = odt_td3.flatten_replay(trajs, mean, std)
    ends = flat["offsets"] + flat["lengths"] - 1
    assert flat["terminals"][ends].all() and flat["terminals"].sum() == len(trajs)


def test_sampled_batches_carry_the_terminal_of_each_trajectory_end():
    trajs = []
    for n in (3, 7):
        t = {"observations": np.full((n, 1), n, np.float32), "actions": np.zeros((n, 1), np.float32),
             "rewards": np.ones(n, np.float32), "terminals": np.zeros(n, bool)}  # fmt: skip
        t["terminals"][-1] = True
        trajs.append(odt_td3.hindsight_relabel(with_next_observations(t), 1.0))
    flat = odt_td3.flatten_replay(trajs, np.zeros(1, np.float32), np.ones(1, np.float32))
    batch = odt_td3.sample_segments(flat, 4, 2000, np.random.default_rng(0), "cpu")
    real = batch["mask"]
    last = batch["timesteps"] == batch["states"][..., 0].long() - 1  # the owner's length is its observation
    assert torch.equal(batch["terminals"][real].bool(), last[real])
    assert batch["terminals"][real].sum() > 100


# ---- one critic step and one actor step, as the loop calls them ---------------------------------------------


class ScalarTwin(nn.Module):
    """Q1 = w1, Q2 = w2 everywhere: the critic loss and its gradient are hand-computable."""

    def __init__(self):
        super().__init__()
        self.w1, self.w2 = nn.Parameter(torch.zeros(())), nn.Parameter(torch.zeros(()))

    def forward(self, s, a):
        shape = s.shape[:-1]
        return self.w1.expand(shape), self.w2.expand(shape)


class ConstTwin(nn.Module):
    """Target critic: Q1' = 5, Q2' = 7 everywhere (min 5)."""

    def forward(self, s, a):
        return torch.full(s.shape[:-1], 5.0), torch.full(s.shape[:-1], 7.0)


def hand_batch():
    """B=1, K=3: position 0 padding, 1 a real step (r 1), 2 the real terminal last step (r 2)."""
    return {
        "states": torch.tensor([[[0.0], [1.0], [2.0]]]),
        "next_states": torch.tensor([[[0.0], [2.0], [3.0]]]),
        "actions": torch.tensor([[[0.0], [0.3], [-0.3]]]),
        "rtg": torch.tensor([[[0.0], [0.003], [0.002]]]),
        "rewards": torch.tensor([[9.0, 1.0, 2.0]]),
        "terminals": torch.tensor([[0.0, 0.0, 1.0]]),
        "timesteps": torch.tensor([[0, 4, 5]]),
        "mask": torch.tensor([[False, True, True]]),
    }


def test_critic_step_target_is_the_reward_on_a_terminal_row_and_bootstraps_elsewhere():
    torch.manual_seed(0)
    target_dt = DecisionTransformer(DTConfig(1, 1, hidden_size=8, n_layer=1, n_head=1, dropout=0.0, max_length=3,
                                             stochastic=False)).eval()  # fmt: skip
    critic = ScalarTwin()
    opt = torch.optim.SGD(critic.parameters(), lr=0.1)
    out = odt_td3.critic_step(critic, ConstTwin(), opt, target_dt, hand_batch(), 1e-3, 0.9, 0.2, 0.5)
    y = out["y"][0]
    assert y[2].item() == pytest.approx(2.0)  # terminal: y = r, no bootstrap
    assert y[1].item() == pytest.approx(1.0 + 0.9 * 5.0)  # y = r + gamma min(Q1', Q2')
    # loss over the real positions only: ((0 - 5.5)^2 * 2 + (0 - 2)^2 * 2) / 2; padding (r = 9) ignored
    assert out["critic_loss"] == pytest.approx(34.25)
    # one SGD step: dL/dw = mean over real positions of 2 (w - y) = -7.5, so w = 0.75
    assert critic.w1.item() == pytest.approx(0.75) and critic.w2.item() == pytest.approx(0.75)


def test_td3_actor_step_minimises_mse_minus_alpha_q1_and_leaves_the_critic_alone():
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(1, 1, hidden_size=8, n_layer=1, n_head=1, dropout=0.0, max_length=3,
                                         stochastic=False))  # fmt: skip
    critic = odt_td3.TwinCritic(1, 1, 8)
    critic_before = copy.deepcopy(critic.state_dict())
    batch = hand_batch()
    with torch.no_grad():
        pred = model(batch["states"], batch["actions"], batch["rtg"], batch["timesteps"], batch["mask"])
        q1, q2 = critic(batch["states"], pred)
        real = batch["mask"][0]
        mse = ((pred - batch["actions"]) ** 2)[0, real].mean()
        expected_loss = mse - 10.0 * q1[0, real].mean()  # Q1, not Q2 or min(Q1, Q2)
    assert not torch.allclose(q1, q2)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 1.0)
    out = odt_td3.td3_actor_step(model, critic, opt, sched, batch, alpha=10.0, grad_clip=1e9)
    assert out["actor_loss"] == pytest.approx(expected_loss.item(), rel=1e-5)
    assert out["mse"] == pytest.approx(mse.item(), rel=1e-5)
    for k, v in critic.state_dict().items():
        torch.testing.assert_close(v, critic_before[k])
    assert all(p.grad is None for p in critic.parameters()) and all(p.requires_grad for p in critic.parameters())
    # the step moved the DT up the critic: Q1(s, a_hat) at the real positions rises
    with torch.no_grad():
        pred_after = model(batch["states"], batch["actions"], batch["rtg"], batch["timesteps"], batch["mask"])
        q1_after = critic(batch["states"], pred_after)[0]
    assert q1_after[0, real].mean() > q1[0, real].mean()


def test_odt_actor_step_dual_direction_and_no_stale_temperature_gradient_in_the_clip():
    def make():
        torch.manual_seed(0)
        m = DecisionTransformer(DTConfig(1, 1, hidden_size=8, n_layer=1, n_head=1, dropout=0.0, max_length=3))
        opt = torch.optim.SGD([p for g in m.optim_groups(0.0) for p in g["params"]], lr=0.1)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 1.0)
        return m, opt, sched, torch.optim.SGD([m.log_temperature], lr=0.1)

    batch = hand_batch()
    clean, opt, sched, topt = make()
    t0 = clean.temperature.item()
    out = odt_td3.odt_actor_step(clean, opt, sched, topt, batch, target_entropy=100.0, grad_clip=0.25)
    assert clean.temperature.item() > t0  # H < target: the temperature rises
    assert clean.log_temperature.grad is None  # cleared after its own step
    # hand: the loss is -(log-likelihood + temperature * H) at the pre-step temperature
    assert out["actor_loss"] == pytest.approx(-(-out["nll"] + t0 * out["entropy"]), rel=1e-5)
    low, opt2, sched2, topt2 = make()
    odt_td3.odt_actor_step(low, opt2, sched2, topt2, batch, target_entropy=-100.0, grad_clip=0.25)
    assert low.temperature.item() < t0  # H > target: it falls
    # a stale, huge temperature gradient must not shrink the policy's clipped step
    stale, opt3, sched3, topt3 = make()
    stale.log_temperature.grad = torch.tensor(1e6)
    odt_td3.odt_actor_step(stale, opt3, sched3, topt3, batch, target_entropy=100.0, grad_clip=0.25)
    for (name, p), q in zip(clean.named_parameters(), stale.parameters()):
        if name != "log_temperature":
            torch.testing.assert_close(p, q)


# ---- per-environment settings ------------------------------------------------------------------


def test_layer_norm_off_on_mujoco_on_elsewhere_and_parameter_free():
    assert not odt_td3.critic_uses_layer_norm("hopper-random-v2")
    assert not odt_td3.critic_uses_layer_norm("ant-medium-v2")
    assert odt_td3.critic_uses_layer_norm("door-human-v1") and odt_td3.critic_uses_layer_norm("antmaze-umaze-v2")
    plain = odt_td3.TwinCritic(11, 3, 256, odt_td3.critic_uses_layer_norm("hopper-random-v2"))
    assert not any(isinstance(m, nn.LayerNorm) for m in plain.modules())
    normed = odt_td3.TwinCritic(39, 28, 256, odt_td3.critic_uses_layer_norm("door-human-v1"))
    lns = [m for m in normed.modules() if isinstance(m, nn.LayerNorm)]
    assert len(lns) == 4  # 2 hidden layers x 2 Q networks
    assert all(sum(p.numel() for p in ln.parameters()) == 0 for ln in lns)
    # the same weights: LayerNorm changes the function
    n_plain = sum(p.numel() for p in odt_td3.TwinCritic(39, 28, 256, False).parameters())
    assert sum(p.numel() for p in normed.parameters()) == n_plain


def test_reward_transforms_per_family():
    r = np.array([0.0, 1.0, 200.0], np.float32)
    np.testing.assert_allclose(odt_td3.reward_transform(r, "hammer-human-v1"), [0.0, 0.001, 0.2])
    np.testing.assert_allclose(odt_td3.reward_transform(r, "pen-cloned-v1"), [0.0, 0.01, 2.0])
    np.testing.assert_allclose(odt_td3.reward_transform(r, "door-human-v1"), [0.0, 0.01, 2.0])
    np.testing.assert_allclose(odt_td3.reward_transform(r, "antmaze-umaze-v2"), [-1.0, 0.0, 199.0])
    np.testing.assert_allclose(odt_td3.reward_transform(r, "hopper-random-v2"), r)


def read_commands():
    import csv

    with open(os.path.join(ROOT, "tests", "data", "odt_td3_commands.csv")) as f:
        rows = {r["dataset"]: r for r in csv.DictReader(f)}
    defaults = rows.pop("defaults")
    # an empty cell: the command does not set the flag, so get_args.py's default holds
    return {name: {k: float(v if v != "" else defaults[k]) for k, v in r.items() if k not in ("dataset", "readme_env")}
            for name, r in rows.items()}  # fmt: skip


def test_presets_match_the_published_commands():
    """Every preset value is the one Yan et al.'s readme command (or get_args.py's default) gives."""
    rows = read_commands()
    assert set(rows) == set(odt_td3.PRESETS) == set(DATASETS)
    for name, c in rows.items():
        got = odt_td3.resolve(odt_td3.Args(env_id=name))
        want = {
            "context": c["K"], "eval_context": c["eval_context_length"], "batch_size": c["batch_size"],
            "eval_rtg": c["eval_rtg"], "online_rtg": c["online_rtg"], "learning_rate": c["learning_rate"],
            "weight_decay": c["weight_decay"],
            "pretrain_updates": c["num_updates_per_pretrain_iter"] * c["max_pretrain_iters"],
            "actor_update_interval": c["num_actor_update_interval"], "critic_lr": c["critic_learning_rate"],
            "gamma": c["gamma"], "replay_size": c["replay_size"], "min_env_steps": c["minimum_sapairs_per_iter"],
            # --RL_from_start 1: pretraining uses the online RL coefficient; otherwise 0 (main.py pretrain())
            "pretrain_alpha": c["actor_rl_coeff"] if c["RL_from_start"] else 0.0,
            "alpha": c["actor_rl_coeff"],
        }  # fmt: skip
        for key, value in want.items():
            assert float(getattr(got, key)) == pytest.approx(value), (name, key)
        # ODT: the same command with --actor_rl_coeff 0 (readme)
        odt = odt_td3.resolve(odt_td3.Args(env_id=name, mode="odt"))
        assert (odt.alpha, odt.pretrain_alpha, odt.eval_rtg, odt.context) == (0.0, 0.0, c["eval_rtg"], c["K"])


def test_rtg_scale_is_their_main_py_reward_scale():
    """main.py: reward_scale 1.0 where the name has pen or hammer, 0.001 elsewhere (door and AntMaze too)."""
    for name in DATASETS:
        expected = 1.0 if ("pen" in name or "hammer" in name) else 0.001
        assert odt_td3.resolve(odt_td3.Args(env_id=name)).rtg_scale == expected, name
    assert odt_td3.resolve(odt_td3.Args(env_id="door-human-v1", rtg_scale=0.5)).rtg_scale == 0.5  # explicit wins
    assert odt_td3.resolve(odt_td3.Args(env_id="hopper-medium-v2", eval_rtg=1000)).eval_rtg == 1000


def test_the_baselines_model_uses_relu():
    assert odt_td3.Args().activation == "relu"  # their get_args.py: --activation_function relu


# ---- the replay's samples ----------------------------------------------------------------------------


def test_sampling_is_length_proportional_and_right_aligned():
    trajs = []
    for n in (10, 30, 60):
        t = {"observations": np.full((n, 1), n, np.float32), "actions": np.zeros((n, 1), np.float32),
             "rewards": np.ones(n, np.float32), "terminals": np.zeros(n, bool)}  # fmt: skip
        trajs.append(odt_td3.hindsight_relabel(with_next_observations(t), 1.0))
    flat = odt_td3.flatten_replay(trajs, np.zeros(1, np.float32), np.ones(1, np.float32))
    batch = odt_td3.sample_segments(flat, 4, 20000, np.random.default_rng(0), "cpu")
    assert batch["mask"][:, -1].all()  # the newest position is always a real step
    owner = batch["states"][:, -1, 0].numpy()
    frac = [(owner == n).mean() for n in (10, 30, 60)]
    np.testing.assert_allclose(frac, [0.1, 0.3, 0.6], atol=0.01)
    # relabeled RTG at the newest position = steps left in the trajectory (reward 1, scale 1)
    t_last = batch["timesteps"][:, -1].numpy()
    np.testing.assert_allclose(batch["rtg"][:, -1, 0].numpy(), owner - t_last)


# ---- end to end: both modes, metrics rows, resume ------------------------------------------------

TINY = [*HOPPER, *helpers.TINY["odt_td3.py"], "--no-cuda"]


def run_script(extra, run_dir, cache):
    """(metrics rows, stdout) of an odt_td3.py run with the tiny flags, which must succeed."""
    out = ok(helpers.run_script("odt_td3.py", [*TINY, "--run-dir", str(run_dir), *extra], script_env(cache)))
    return metrics_rows(run_dir), out.stdout


def test_odt_mode_end_to_end(tmp_path, cache):
    rows, stdout = run_script(["--mode", "odt", "--iterations", "2"], tmp_path / "odt", cache)
    assert [r["iteration"] for r in rows] == [0, 1, 2]
    assert all(np.isfinite(r["eval/normalized_score"]) for r in rows)
    assert rows[2]["env_steps"] > rows[1]["env_steps"] >= 40  # at least min_env_steps per iteration
    assert "train/critic_loss" not in rows[2] and np.isfinite(rows[2]["train/nll"])
    assert 0 < rows[2]["train/temperature"] < 1 and "iter 2/2" in stdout
    assert (cache / "generated").is_dir()  # the tmp cache, not the real one, holds the generated data


def test_odt_td3_end_to_end_and_resume_gives_the_same_numbers(tmp_path, cache):
    full, stdout = run_script(["--iterations", "3"], tmp_path / "full", cache)
    assert [r["iteration"] for r in full] == [0, 1, 2, 3]
    assert all(np.isfinite(r["eval/normalized_score"]) for r in full)
    assert all(r["env_steps"] >= 40 * r["iteration"] for r in full)  # at least min_env_steps per iteration
    assert full[3]["env_steps"] > full[2]["env_steps"] > full[1]["env_steps"] > 0
    assert np.isfinite(full[3]["train/critic_loss"]) and np.isfinite(full[3]["train/mse"])
    assert "iter 3/3" in stdout
    # a 2-iteration run (the smoke run of this mode) interrupted there (checkpoint every iteration), resumed to 3
    part, _ = run_script(["--iterations", "2", "--save-every", "1"], tmp_path / "part", cache)
    assert [r["iteration"] for r in part] == [0, 1, 2]
    resumed, out = run_script(["--iterations", "3", "--resume"], tmp_path / "part", cache)
    assert "resumed from" in out and "pretrain " not in out
    assert [r["iteration"] for r in resumed] == [0, 1, 2, 3]
    # resume is exact: the same rollouts, metrics and weights (DT, critic, both targets) as the uninterrupted run
    untimed = [[{k: v for k, v in r.items() if not k.startswith("time/")} for r in rows] for rows in (full, resumed)]
    assert untimed[1] == untimed[0]
    ends = [torch.load(d / "checkpoint.pt", weights_only=False) for d in (tmp_path / "full", tmp_path / "part")]
    for key in ("model_state", "critic_state", "critic_target_state", "target_model_state", "optimizer"):
        helpers.assert_same(ends[1][key], ends[0][key], key)
    # the resumed run read its offline trajectories from the dataset: its checkpoint keeps them by index
    saved = ends[1]["replay"]
    assert saved[0].keys() == {"offline", "steps", "return"} and "observations" in saved[-1]  # newest: online, whole
    helpers.assert_same(saved, ends[0]["replay"], "replay")


def test_a_resume_on_a_dataset_file_that_changed_is_one_line_and_keeps_the_checkpoint(tmp_path, cache):
    """The checkpoint keeps the replay's offline trajectories by index: other data under the same path must not
    silently become another replay."""
    data = tmp_path / "hopper.hdf5"

    def write(seed):
        cmd = [sys.executable, "-m", "common.datasets", "--env-id", "hopper-random-v2", "--n-steps", "2000",
               "--seed", str(seed), "--out", str(data)]  # fmt: skip
        ok(subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True))

    write(1)
    run_script(["--iterations", "1", "--save-every", "1", "--dataset-path", str(data)], tmp_path / "run", cache)
    before = (tmp_path / "run" / "checkpoint.pt").read_bytes()
    write(2)  # the same file name, other episodes
    flags = [*TINY, "--run-dir", str(tmp_path / "run"), "--iterations", "2", "--dataset-path", str(data), "--resume"]
    refused = helpers.run_script("odt_td3.py", flags, script_env(cache))
    assert refused.returncode != 0 and "Traceback" not in refused.stderr
    assert refused.stderr.strip().splitlines()[-1].endswith("the dataset file changed since the run started")
    assert (tmp_path / "run" / "checkpoint.pt").read_bytes() == before


def test_odt_mode_finetunes_a_pretrain_dt_checkpoint(tiny_checkpoint, tmp_path, cache):
    path = tiny_checkpoint
    # pretrain_dt.py's checkpoints use the paper's SiLU; ODT's GPT-2 uses ReLU: a one-line error unless asked for
    flags = [*TINY, "--run-dir", str(tmp_path / "refused"), "--mode", "odt", "--iterations", "1"]
    flags += ["--pretrained-path", path]
    refused = helpers.run_script("odt_td3.py", flags, script_env(cache))
    assert refused.returncode != 0 and "--activation silu" in refused.stderr and "Traceback" not in refused.stderr
    rows, stdout = run_script(["--mode", "odt", "--iterations", "1", "--pretrained-path", path, "--activation", "silu"],
                              tmp_path / "ft", cache)  # fmt: skip
    assert [r["iteration"] for r in rows] == [0, 1] and "pretrain " not in stdout
    # the run's checkpoint is the loaded model, finetuned: same shape, other weights
    ck = torch.load(tmp_path / "ft" / "checkpoint.pt", weights_only=False)
    assert ck["model_config"]["hidden_size"] == 16 and ck["mode"] == "odt"
    before = torch.load(path, weights_only=False)["model_state"]["action_head.weight"]
    assert not torch.equal(before, ck["model_state"]["action_head.weight"])


# ---- the update schedule and the rollout rounds (Yan et al.'s main.py online_tuning, trainer.py train_iteration) ----


def test_actor_step_schedule_is_one_actor_step_every_interval_critic_steps():
    # main.py: num_updates_per_online_iter * num_actor_update_interval batches; trainer.py: actor step when i % k == 0
    assert odt_td3.actor_step_schedule(3, 2) == [True, False, True, False, True, False]
    assert odt_td3.actor_step_schedule(2, 3) == [True, False, False, True, False, False]
    assert odt_td3.actor_step_schedule(4, 1) == [True] * 4  # Adroit, AntMaze; and ODT's block


def update_counts(run_dir):
    """(actor updates, scheduler steps, critic optimiser steps or None) of a run's final checkpoint."""
    ck = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    critic_steps = None
    if ck["critic_optimizer"] is not None:
        critic_steps = {int(s["step"]) for s in ck["critic_optimizer"]["state"].values()}
    return ck["n_updates"], ck["scheduler"]["last_epoch"], critic_steps


# ---- the study's protocol flags: extra evaluations that draw no training randomness ----------------------------


def test_protocol_flags_change_no_training_value_and_match_the_native_score(tmp_path, cache):
    plain, _ = run_script(["--iterations", "2"], tmp_path / "plain", cache)
    # C, G = the native context (5 capped at K 5) and target (3600: on hopper the transform is the identity)
    flags = ["--protocol-context", "5", "--protocol-rtg", "3600", "--eval-stochastic"]
    flagged, _ = run_script(["--iterations", "2", *flags], tmp_path / "flagged", cache)
    assert len(plain) == len(flagged) == 3
    for a, b in zip(plain, flagged):
        assert {k: v for k, v in a.items() if not k.startswith("time/")} == {
            k: v for k, v in b.items() if k in a and not k.startswith("time/")
        }
        assert b["eval/protocol_score"] == pytest.approx(b["eval/normalized_score"], rel=1e-6)
        assert b["eval/protocol_length"] == b["eval/length"]
        assert np.isfinite(b["eval/stochastic_score"]) and np.isfinite(b["eval/stochastic_entropy"])
    a = torch.load(tmp_path / "plain" / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "flagged" / "checkpoint.pt", weights_only=False)
    for key in (
        "model_state",
        "optimizer",
        "scheduler",
        "critic_state",
        "critic_target_state",
        "target_model_state",
        "critic_optimizer",
        "numpy_rng",
        "torch_rng",
        "replay",
        "n_updates",
        "env_steps",
    ):
        helpers.assert_same(a[key], b[key], key)
    # the schedule: 4 pretraining + 2 x 2 online actor updates, 2 critic steps per actor step on hopper
    assert update_counts(tmp_path / "plain") == (8, 8, {16})
    # a protocol context above the model's K is one line
    bad = helpers.run_script(
        "odt_td3.py",
        [
            *TINY,
            "--run-dir",
            str(tmp_path / "bad"),
            "--iterations",
            "1",
            "--protocol-context",
            "6",
            "--protocol-rtg",
            "3600",
        ],
        script_env(cache),
    )
    assert "--protocol-context 6" in helpers.one_line_error(bad)


@pytest.mark.parametrize("stochastic", [False, True])
def test_one_protocol_evaluation_leaves_every_training_rng_and_mode_alone(stochastic):
    from common.evaluation import protocol_evaluations

    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(11, 3, hidden_size=16, n_layer=1, n_head=1, dropout=0.1, max_length=2,
                                         stochastic=stochastic)).train()  # fmt: skip
    rng = np.random.default_rng(3)
    torch_state, np_state, rng_state = torch.get_rng_state(), np.random.get_state()[1].copy(), rng.bit_generator.state
    out = protocol_evaluations(model, "hopper-random-v2", lambda r: r / 10, 2, 10_001, 1, np.zeros(11, np.float32),
                               np.ones(11, np.float32), 1e-3, "cpu", 2, 3600.0, (2, 7200.0), 0.1,
                               reward_fn=lambda r: odt_td3.reward_transform(r, "hopper-random-v2"))  # fmt: skip
    assert {"eval/protocol_score", "eval/stochastic_score", "eval/stochastic_entropy"} <= set(out)
    assert torch.equal(torch.get_rng_state(), torch_state) and np.array_equal(np.random.get_state()[1], np_state)
    assert rng.bit_generator.state == rng_state and model.training
    again = protocol_evaluations(model, "hopper-random-v2", lambda r: r / 10, 2, 10_001, 1, np.zeros(11, np.float32),
                                 np.ones(11, np.float32), 1e-3, "cpu", 2, 3600.0, (2, 7200.0), 0.1,
                                 reward_fn=lambda r: odt_td3.reward_transform(r, "hopper-random-v2"))  # fmt: skip
    assert again["eval/stochastic_score"] == out["eval/stochastic_score"]  # its own generator, seeded by iteration


# ---- ODT+TD3's pretraining apart from its online phase: one pretraining for several finetuning seeds ---------------


def test_pretrain_seed_gives_every_finetuning_seed_one_bitwise_pretraining(tmp_path, cache):
    recipe = ["--iterations", "1", "--pretrain-learning-rate", "2e-3", "--pretrain-batch-size", "4"]
    a, _ = run_script([*recipe, "--seed", "1", "--pretrain-seed", "5"], tmp_path / "a", cache)
    b, _ = run_script([*recipe, "--seed", "2", "--pretrain-seed", "5"], tmp_path / "b", cache)
    c, _ = run_script([*recipe, "--seed", "5"], tmp_path / "c", cache)  # one stream from seed 5, as before
    pre = sorted(k for k in a[0] if k.startswith("pretrain/"))
    assert {"pretrain/critic_loss", "pretrain/mse", "pretrain/actor_loss"} <= set(pre)
    assert [a[0][k] for k in pre] == [b[0][k] for k in pre] == [c[0][k] for k in pre]
    # the online phase draws from --seed: the two finetuning seeds part there
    assert a[1]["train/critic_loss"] != b[1]["train/critic_loss"]
    assert a[1]["rollout/return"] != b[1]["rollout/return"]
    # the pretraining's learning rate gives way to the online one (1e-4 on hopper) at the warmup's factor: 6 of 10
    ck = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    assert ck["scheduler"]["last_epoch"] == 6
    assert ck["optimizer"]["param_groups"][0]["lr"] == pytest.approx(1e-4 * 7 / 10)
    refused = helpers.run_script(
        "odt_td3.py",
        [*TINY, "--run-dir", str(tmp_path / "r"), "--mode", "odt", "--pretrained-path", "x.pt", "--pretrain-seed", "3"],
        script_env(cache),
    )
    assert "--pretrain-seed" in helpers.one_line_error(refused)


def without_run_specific(ck: dict) -> dict:
    """A checkpoint without what names its own run (its folder, the flags that found its start)."""
    for key in ("run_dir", "resume", "pretraining_from"):
        ck["args"].pop(key)
    return ck


def test_a_run_from_a_shared_pretraining_is_bitwise_the_run_that_pretrains_itself(tmp_path, cache):
    recipe = ["--pretrain-learning-rate", "2e-3", "--pretrain-batch-size", "4", "--pretrain-seed", "5"]
    own, _ = run_script([*recipe, "--iterations", "2", "--seed", "2"], tmp_path / "own", cache)
    shared, stdout = run_script([*recipe, "--iterations", "0", "--seed", "5"], tmp_path / "shared", cache)
    assert [r["iteration"] for r in shared] == [0] and "iter 1" not in stdout  # pretrain, evaluate, save, stop
    source = str(tmp_path / "shared" / "checkpoint.pt")
    started, stdout = run_script([*recipe, "--iterations", "2", "--seed", "2", "--pretraining-from", source],
                                 tmp_path / "from", cache)  # fmt: skip
    assert "pretrain 2/4" not in stdout  # no pretraining here
    assert [r["iteration"] for r in started] == [0, 1, 2]
    for a, b in zip(own, started):  # every logged number but the timings, the pretrain/* row included
        assert {k: v for k, v in a.items() if not k.startswith("time/")} == {
            k: v for k, v in b.items() if not k.startswith("time/")
        }
    assert "pretrain/critic_loss" in started[0] and "train/critic_loss" in started[2]
    helpers.assert_same(
        without_run_specific(torch.load(tmp_path / "own" / "checkpoint.pt", weights_only=False)),
        without_run_specific(torch.load(tmp_path / "from" / "checkpoint.pt", weights_only=False)),
    )

    def refusal(*extra):
        out = helpers.run_script("odt_td3.py", [*TINY, "--run-dir", str(tmp_path / "refused"), *extra],
                                 script_env(cache))  # fmt: skip
        assert not (tmp_path / "refused").exists()  # refused before anything is written
        return helpers.one_line_error(out)

    other = refusal("--pretrain-learning-rate", "1e-3", "--pretrain-batch-size", "4", "--pretrain-seed", "5",
                    "--pretraining-from", source)  # fmt: skip
    assert "--pretrain-learning-rate 0.002 there, 0.001 here" in other
    assert "--pretrain-seed" in refusal(*recipe[:4], "--pretraining-from", source)  # this run sets none
    assert "after its pretraining" in refusal(*recipe, "--pretraining-from", str(tmp_path / "own" / "checkpoint.pt"))
    ok(helpers.run_script("odt_td3.py", [*TINY, "--iterations", "0", "--seed", "5", "--run-dir",
                                         str(tmp_path / "unseeded")], script_env(cache)))  # fmt: skip
    unseeded = str(tmp_path / "unseeded" / "checkpoint.pt")
    assert "without --pretrain-seed" in refusal("--seed", "5", "--pretraining-from", unseeded)


def test_a_pretraining_killed_in_the_middle_resumes_there_bitwise(tmp_path, cache):
    # 200 pretraining updates with a checkpoint every 10: the kill lands inside the pretraining
    flags = ["--pretrain-updates", "200", "--pretrain-save-every", "10", "--iterations", "1"]
    full, _ = run_script(flags, tmp_path / "full", cache)
    part = tmp_path / "part"
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "odt_td3.py"), *TINY, *flags, "--run-dir", str(part)],
                            cwd=ROOT, env=script_env(cache), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.time() + 300
    while proc.poll() is None and time.time() < deadline and not (part / "checkpoint.pt").exists():
        time.sleep(0.01)
    proc.kill()
    assert proc.wait() == -signal.SIGKILL
    inside = torch.load(part / "checkpoint.pt", weights_only=False)
    assert inside["iteration"] == 0 and 10 <= inside["pretrain_done"] < 200 and inside["pretrain_done"] % 10 == 0
    assert not (part / "metrics.jsonl").exists() or metrics_rows(part) == []  # no row before the pretraining ends
    refused = helpers.run_script("odt_td3.py", [*TINY, *flags, "--run-dir", str(tmp_path / "r"), "--pretrain-seed",
                                                "1", "--pretraining-from", str(part / "checkpoint.pt")],
                                 script_env(cache))  # fmt: skip
    assert "--resume that run" in helpers.one_line_error(refused)
    resumed, stdout = run_script([*flags, "--resume"], part, cache)
    assert f"pretrain {inside['pretrain_done'] + 2}/200" in stdout and "pretrain 2/200" not in stdout
    assert [r["iteration"] for r in resumed] == [0, 1]
    for a, b in zip(full, resumed):
        assert {k: v for k, v in a.items() if not k.startswith("time/")} == {
            k: v for k, v in b.items() if not k.startswith("time/")
        }
    helpers.assert_same(
        without_run_specific(torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)),
        without_run_specific(torch.load(part / "checkpoint.pt", weights_only=False)),
    )
