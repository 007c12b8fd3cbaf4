"""Q-guided GRPO-DT's pieces (q_grpo_dt.py) with values that can fail, and a resumable end-to-end run."""

import copy
import dataclasses
import math
import os

import numpy as np
import pytest
import torch
import torch.nn as nn
from helpers import HOPPER, TINY, metrics_rows, ok, run_script, script_env

import q_grpo_dt
from common.checkpoint import NonFiniteError
from common.envs import DATASETS
from common.model import DecisionTransformer, DTConfig

# ---- Q-scored group advantages (Eq. normalization with R(a_i) = Q(s, a_i)) ----------------------


def test_q_scored_group_advantages_hand_computed():
    q = np.array([[10.0, 12.0, 14.0, 20.0], [-3.0, -3.0, -3.0, -3.0]])
    adv, keep = q_grpo_dt.group_advantages(q, delta_r=2.5)
    # group 0: mean 14, unbiased std sqrt((16 + 4 + 0 + 36) / 3) = sqrt(56/3)
    np.testing.assert_allclose(adv[0], np.array([-4.0, -2.0, 0.0, 6.0]) / math.sqrt(56 / 3))
    assert keep[0].tolist() == [True, False, False, True]  # |Q - 14| > 2.5
    # group 1: zero spread -> advantage 0, no NaN, dropped whole
    assert np.isfinite(adv).all() and np.all(adv[1] == 0) and not keep[1].any()


def test_q_scored_groups_use_the_chosen_twin_and_store_pi_old():
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(3, 2, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=2)).eval()
    c = 2
    windows = {"states": np.random.default_rng(0).normal(size=(5, c, 3)).astype(np.float32),
               "actions": np.zeros((5, c, 2), np.float32), "rtg": np.ones((5, c, 1), np.float32),
               "timesteps": np.zeros((5, c), np.int64), "mask": np.ones((5, c), bool)}  # fmt: skip
    replay = [{"windows": windows, "length": 5}]

    class FakeCritic(nn.Module):  # Q1 = sum of the action, Q2 = -Q1
        def forward(self, s, a):
            return a.sum(-1), -a.sum(-1)

    out = q_grpo_dt.q_scored_groups(model, FakeCritic(), q_grpo_dt.point_windows([(0, 1), (0, 3)], replay, "cpu"), 4,
                                    "q1")  # fmt: skip
    a = out["actions"].view(2, 4, 2)
    np.testing.assert_allclose(out["q"], a.sum(-1).numpy(), rtol=1e-6)
    out_min = q_grpo_dt.q_scored_groups(model, FakeCritic(), q_grpo_dt.point_windows([(0, 1)], replay, "cpu"), 4, "min")
    np.testing.assert_allclose(out_min["q"], -np.abs(out_min["actions"].sum(-1).numpy())[None], rtol=1e-6)
    # the 4 members of a point share its window; old_logp is the current policy's log-prob of each action
    torch.testing.assert_close(out["w_states"][:4], torch.as_tensor(windows["states"][[1] * 4]))
    with torch.no_grad():
        mu, log_std = q_grpo_dt.policy_on_windows(model, {k[2:]: v for k, v in out.items() if k.startswith("w_")})
        logp = q_grpo_dt.tanh_gaussian_log_prob(mu, log_std, out["actions"])
    torch.testing.assert_close(logp, out["old_logp"])


def test_reward_transforms_per_family():
    r = np.array([100.0, -50.0])
    np.testing.assert_allclose(q_grpo_dt.transform_reward("hammer", r), [0.1, -0.05])
    np.testing.assert_allclose(q_grpo_dt.transform_reward("pen", r), [1.0, -0.5])
    np.testing.assert_allclose(q_grpo_dt.transform_reward("door", r), [1.0, -0.5])
    np.testing.assert_allclose(q_grpo_dt.transform_reward("antmaze", np.array([0.0, 1.0])), [-1.0, 0.0])
    for fam in ("hopper", "walker2d", "ant"):
        np.testing.assert_allclose(q_grpo_dt.transform_reward(fam, r), r)


def test_critic_gamma_and_lr_per_domain():
    a = q_grpo_dt.resolve(q_grpo_dt.Args(env_id="antmaze-umaze-v2"))
    h = q_grpo_dt.resolve(q_grpo_dt.Args(env_id="hopper-random-v2"))
    d = q_grpo_dt.resolve(q_grpo_dt.Args(env_id="door-human-v1"))
    assert (a.critic_gamma, a.critic_lr) == (0.998, 2e-4)
    assert (h.critic_gamma, h.critic_lr) == (0.99, 1e-3)
    assert (d.critic_gamma, d.critic_lr, d.n_full) == (0.99, 2e-4, 5)
    # the Q-guided policy values of the appendix (lr, kappa_init), the rest from GRPO-DT's table, Delta_r included
    assert (h.learning_rate, h.kappa_init, h.clip_eps, h.delta_r, h.g_online, h.n_batch) == (1e-5, 1e-2, 0.2, 2.0,
                                                                                             7200, 256)  # fmt: skip
    assert q_grpo_dt.resolve(q_grpo_dt.Args(env_id="hopper-random-v2", delta_r=0.0)).delta_r == 0.0  # explicit wins
    for name in DATASETS:  # Delta_r is the table's on every dataset
        assert q_grpo_dt.resolve(q_grpo_dt.Args(env_id=name)).delta_r == q_grpo_dt.PRESETS[name]["delta_r"]
    # the critic pretrains as long as ODT+TD3's critic does in its pretraining; its replay is ODT+TD3's size
    assert (h.critic_pretrain_steps, h.critic_replay_size) == (10_000, 1000)
    assert (a.critic_pretrain_steps, a.critic_replay_size) == (200_000, 2000)
    assert (d.critic_pretrain_steps, d.critic_replay_size) == (40_000, 5000)
    w = q_grpo_dt.resolve(q_grpo_dt.Args(env_id="walker2d-medium-v2"))  # ODT+TD3's 10000 x 2 on walker2d
    assert (w.critic_pretrain_steps, w.critic_replay_size, w.critic_lr, w.critic_gamma) == (20_000, 1000, 1e-3, 0.99)


# ---- Polyak update and the critic's LayerNorm switch ---------------------------------------------------


def test_polyak_update_hand_computed():
    target, source = nn.Linear(2, 1), nn.Linear(2, 1)
    with torch.no_grad():
        target.weight.copy_(torch.tensor([[1.0, 2.0]]))
        target.bias.fill_(4.0)
        source.weight.copy_(torch.tensor([[3.0, -2.0]]))
        source.bias.fill_(0.0)
    q_grpo_dt.polyak_update(target, source, 0.25)
    torch.testing.assert_close(target.weight.data, torch.tensor([[1.5, 1.0]]))  # 0.75 * t + 0.25 * s
    torch.testing.assert_close(target.bias.data, torch.tensor([3.0]))
    torch.testing.assert_close(source.weight.data, torch.tensor([[3.0, -2.0]]))  # the source is untouched


@pytest.mark.parametrize("name", list(DATASETS))
def test_critic_layer_norm_off_on_mujoco_on_elsewhere(name):
    critic = q_grpo_dt.make_critic(name, 32)
    norms = [m for m in critic.modules() if isinstance(m, nn.LayerNorm)]
    if DATASETS[name].domain == "mujoco":
        assert norms == []
    else:
        assert len(norms) == 4  # 2 hidden layers x 2 twins
        assert all(not m.elementwise_affine and len(list(m.parameters())) == 0 for m in norms)
    q1, q2 = critic(torch.zeros(5, DATASETS[name].obs_dim), torch.zeros(5, DATASETS[name].act_dim))
    assert q1.shape == q2.shape == (5,)


# ---- full trajectories: the transitions the critic learns from -------------------------------------------


def test_episodes_and_transitions_next_window_is_the_shifted_window():
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(11, 3, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=3)).eval()
    mean, std = np.zeros(11, np.float32), np.ones(11, np.float32)
    eps, steps = q_grpo_dt.run_episodes(model, "hopper-random-v2", 2, 7, 3600.0, 3, mean, std, 1e-3, "cpu",
                                        deterministic=False)  # fmt: skip
    assert steps == sum(e["length"] for e in eps)
    for e in eps:
        assert e["rtg"][0] == 3600.0 and np.allclose(e["rtg"][1:], 3600.0 - np.cumsum(e["rewards"])[:-1])
        np.testing.assert_allclose(
            e["windows"]["actions"][1:, -2], e["actions"][:-1], rtol=1e-6
        )  # a_t in s_{t+1}'s window
        assert e["terminated"] == (e["length"] < 1000)  # a random hopper falls before the time limit
    flat = q_grpo_dt.flatten_records([q_grpo_dt.episode_record(e, "hopper") for e in eps])
    n0, n1 = eps[0]["length"], eps[1]["length"]
    assert len(flat["rows"]) == n0 + n1
    # the window gathered at each transition is the one the policy saw; at s' it is the next step's stored
    # window, and after the last step the episode's final window
    for e, first in ((eps[0], 0), (eps[1], n0)):
        rows = flat["rows"][first : first + e["length"]]
        here = q_grpo_dt.gather_windows(flat, rows, 3, "cpu")
        nxt = q_grpo_dt.gather_windows(flat, rows + 1, 3, "cpu")
        stored_next = {k: np.concatenate([v[1:], e["final_window"][k][None]]) for k, v in e["windows"].items()}
        for k in ("states", "rtg", "timesteps", "mask"):
            np.testing.assert_allclose(here[k].numpy(), e["windows"][k], rtol=1e-6, err_msg=k)
            np.testing.assert_allclose(nxt[k].numpy(), stored_next[k], rtol=1e-6, err_msg=k)
        # the action tokens before the newest position are the actions taken
        np.testing.assert_allclose(here["actions"][:, :-1].numpy(), e["windows"]["actions"][:, :-1], rtol=1e-6)
    assert flat["terminated"].tolist() == [False] * (n0 - 1) + [True] + [False] * (n1 - 1) + [True]
    np.testing.assert_allclose(flat["states"][flat["rows"][:n0]], eps[0]["windows"]["states"][:, -1])


# ---- the critic's offline data: transitions, replay seeding, pretraining -------------------------------


def offline_traj(obs, actions, rewards, terminal, next_last=None):
    t = {"observations": np.asarray(obs, np.float32), "actions": np.asarray(actions, np.float32),
         "rewards": np.asarray(rewards, np.float32), "terminals": np.zeros(len(rewards), bool)}  # fmt: skip
    t["terminals"][-1] = terminal
    if next_last is not None:
        t["next_observations"] = np.concatenate([t["observations"][1:], np.asarray([next_last], np.float32)])
    return t


def test_offline_transitions_rtg_rewards_terminals_and_windows_by_hand():
    trajs = [offline_traj([[1.0], [2.0], [3.0]], [[0.1], [0.2], [0.3]], [100.0, 200.0, 300.0], True, [4.0]),
             offline_traj([[10.0], [20.0]], [[0.5], [0.6]], [50.0, 50.0], False, [30.0])]  # a time-out  # fmt: skip
    mean, std = np.zeros(1, np.float32), np.full(1, 2.0, np.float32)
    recs = q_grpo_dt.offline_records(trajs, mean, std, 1e-3, "door")
    flat = q_grpo_dt.flatten_records(recs)
    # rows: 3 + 1 final, 2 + 1 final; transitions are the non-final rows
    assert flat["rows"].tolist() == [0, 1, 2, 4, 5]
    np.testing.assert_allclose(flat["states"][:, 0], [0.5, 1.0, 1.5, 2.0, 5.0, 10.0, 15.0])  # normalised, s' last
    # RTG tokens: the data's returns-to-go of raw rewards, scaled; 0 after the last reward
    np.testing.assert_allclose(flat["rtg"], [0.6, 0.5, 0.3, 0.0, 0.1, 0.05, 0.0], rtol=1e-6)
    np.testing.assert_allclose(flat["reward"], [1.0, 2.0, 3.0, 0.5, 0.5])  # door: r / 100 for the critic
    assert flat["terminated"].tolist() == [False, False, True, False, False]  # the time-out bootstraps
    batch = q_grpo_dt.transition_batch(flat, np.array([2, 4]), "cpu")
    np.testing.assert_allclose(batch["state"][:, 0].numpy(), [1.5, 10.0])
    np.testing.assert_allclose(batch["next_state"][:, 0].numpy(), [2.0, 15.0])
    np.testing.assert_allclose(batch["action"][:, 0].numpy(), [0.3, 0.6])
    assert batch["terminated"].tolist() == [True, False]  # what critic_step's target sees
    np.testing.assert_allclose(batch["reward"].numpy(), [3.0, 0.5])
    # the window (c = 2) ending at s' of the first trajectory's last step: steps 2 and 3, newest action 0
    w = q_grpo_dt.gather_windows(flat, np.array([3, 4]), 2, "cpu")
    np.testing.assert_allclose(w["states"][0, :, 0].numpy(), [1.5, 2.0])
    np.testing.assert_allclose(w["actions"][0, :, 0].numpy(), [0.3, 0.0])
    assert w["timesteps"][0].tolist() == [2, 3] and w["mask"][0].tolist() == [True, True]
    # the first step of the second trajectory: left padding, never the previous trajectory's rows
    assert w["mask"][1].tolist() == [False, True] and w["states"][1, 0, 0].item() == 0.0
    # seeding: the best offline trajectories, ascending by (transformed) return; the worst leaves first
    assert [r["length"] for r in q_grpo_dt.seed_critic_replay(recs, 1)] == [3]
    assert [r["length"] for r in q_grpo_dt.seed_critic_replay(recs, 5)] == [2, 3]


class ScalarTwin(nn.Module):
    """Q1 = w1, Q2 = w2 everywhere."""

    def __init__(self):
        super().__init__()
        self.w1, self.w2 = nn.Parameter(torch.zeros(())), nn.Parameter(torch.zeros(()))

    def forward(self, s, a):
        return self.w1.expand(s.shape[:-1]), self.w2.expand(s.shape[:-1])


def test_critic_step_target_is_the_reward_on_a_terminal_row():
    critic = ScalarTwin()
    opt = torch.optim.SGD(critic.parameters(), lr=0.1)
    batch = {"state": torch.zeros(2, 1), "action": torch.zeros(2, 1), "reward": torch.tensor([2.0, 1.0]),
             "terminated": torch.tensor([True, False]), "next_state": torch.zeros(2, 1),
             "next_mean_action": torch.zeros(2, 1)}  # fmt: skip

    def target(s, a):  # Q1' = 5, Q2' = 7
        return torch.full(s.shape[:-1], 5.0), torch.full(s.shape[:-1], 7.0)

    out = q_grpo_dt.critic_step(critic, target, opt, batch, 0.9, 0.2, 0.5)
    torch.testing.assert_close(out["y"], torch.tensor([2.0, 1.0 + 0.9 * 5.0]))  # terminal: y = r
    assert out["q1_loss"] == pytest.approx((4.0 + 5.5**2) / 2)
    # dL/dw1 = mean 2 (w - y) = -7.5 -> w1 = 0.75 after one SGD step
    assert critic.w1.item() == pytest.approx(0.75) and critic.w2.item() == pytest.approx(0.75)


def test_pretrain_critic_learns_the_offline_returns_with_the_dt_as_target_policy():
    """1-step terminal trajectories, r = 2 s: the pretrained critic's Q(s, a) is about 2 s, an untrained one's not."""
    rng = np.random.default_rng(0)
    trajs = [offline_traj([[s]], [[0.0]], [2.0 * s], True, [0.0]) for s in rng.uniform(-1, 1, 200)]
    flat = q_grpo_dt.flatten_records(q_grpo_dt.offline_records(trajs, np.zeros(1, np.float32),
                                                               np.ones(1, np.float32), 1e-3, "hopper"))  # fmt: skip
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(1, 1, hidden_size=8, n_layer=1, n_head=1, dropout=0.0, max_length=1)).eval()
    critic = q_grpo_dt.TwinCritic(1, 1, 32, layer_norm=False)
    critic_target = copy.deepcopy(critic).requires_grad_(False)
    s = torch.linspace(-1, 1, 21)[:, None]
    err_before = (critic(s, torch.zeros(21, 1))[0] - 2 * s[:, 0]).abs().mean().item()
    opt = torch.optim.AdamW(critic.parameters(), lr=1e-2)
    policy_target = copy.deepcopy(model).requires_grad_(False)
    with torch.no_grad():
        policy_target.action_head.bias.add_(1.0)
    frozen = copy.deepcopy(policy_target.state_dict())
    nets = nets_of(model=model, critic=critic, critic_target=critic_target, policy_target=policy_target,
                   critic_optimizer=opt)  # fmt: skip
    args = q_grpo_dt.Args(critic_pretrain_steps=400, critic_batch=64, c_online=1, critic_gamma=0.99, tau=0.005)
    out = q_grpo_dt.pretrain_critic(nets, flat, args, np.random.default_rng(1), "cpu")
    err_after = (critic(s, torch.zeros(21, 1))[0] - 2 * s[:, 0]).abs().mean().item()
    assert err_after < 0.1 < err_before
    assert out["critic_pretrain/q1_loss"] < 0.02
    assert not any(torch.equal(a, b) for a, b in zip(critic_target.parameters(), critic.parameters()))  # Polyak
    # the DT is the target policy here and does not change: the policy target's Polyak copy does not move
    same_values(policy_target.state_dict(), frozen)
    assert q_grpo_dt.pretrain_critic(nets, flat, q_grpo_dt.Args(critic_pretrain_steps=0), None, "cpu") == {}


def test_offline_dataset_path_follows_the_checkpoint_source(tmp_path):
    f = tmp_path / "data.hdf5"
    f.write_bytes(b"")
    assert q_grpo_dt.offline_dataset_path(None, f"d4rl-hdf5:{f}") == str(f)
    assert q_grpo_dt.offline_dataset_path(None, f"generated:{f} (uniform-random policy, 20 steps, seed 1)") == str(f)
    assert q_grpo_dt.offline_dataset_path("other.hdf5", f"d4rl-hdf5:{f}") == "other.hdf5"  # --dataset-path wins
    assert q_grpo_dt.offline_dataset_path(None, "minari:D4RL/door/human-v2") is None  # looked up by name
    assert q_grpo_dt.offline_dataset_path(None, f"d4rl-hdf5:{tmp_path / 'gone.hdf5'}") is None


# ---- one policy step: loss wiring, kappa's dual step ---------------------------------------------------------


def policy_batch(model, n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = 2
    windows = {"states": torch.randn(n, c, 3, generator=g), "actions": torch.zeros(n, c, 2),
               "rtg": torch.ones(n, c, 1), "timesteps": torch.zeros(n, c, dtype=torch.long),
               "mask": torch.ones(n, c, dtype=torch.bool)}  # fmt: skip
    with torch.no_grad():
        mu, log_std = q_grpo_dt.policy_on_windows(model, windows)
        actions, _ = q_grpo_dt.tanh_gaussian_sample(mu, log_std, generator=g)
        old_logp = q_grpo_dt.tanh_gaussian_log_prob(mu, log_std, actions)
    return {**{f"w_{k}": v for k, v in windows.items()}, "actions": actions, "old_logp": old_logp,
            "advantage": torch.tensor([1.0, -1.0, 2.0, -2.0, 0.5, -0.5])}  # fmt: skip


def make_policy(kappa=0.05, lr=0.05):
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(3, 2, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=2))
    with torch.no_grad():
        model.log_temperature.fill_(math.log(kappa))
    ref = copy.deepcopy(model).requires_grad_(False)
    with torch.no_grad():  # a reference that differs, so KL > 0
        ref.action_head.bias.add_(0.3)
    opt = torch.optim.SGD([p for g in model.optim_groups(0.0) for p in g["params"]], lr=lr)
    kopt = torch.optim.SGD([model.log_temperature], lr=0.1)
    return model, ref, opt, kopt


def nets_of(**parts) -> "q_grpo_dt.Nets":
    """A Nets with the given parts and None for the others (the function under test does not touch them)."""
    return q_grpo_dt.Nets(**{**{f.name: None for f in dataclasses.fields(q_grpo_dt.Nets)}, **parts})


def test_grpo_policy_step_loss_is_minus_surrogate_plus_beta_kl_minus_kappa_h():
    model, ref, opt, kopt = make_policy()
    batch = policy_batch(model)
    with torch.no_grad():  # the three terms by hand, before the step
        mu, log_std = q_grpo_dt.entry_policy(model, batch)
        mu_r, log_std_r = q_grpo_dt.entry_policy(ref, batch)
        kl = q_grpo_dt.tanh_gaussian_kl(mu, log_std, mu_r, log_std_r).mean().item()
    out = q_grpo_dt.grpo_policy_step(model, ref, opt, kopt, batch, clip_eps=0.2, kl_beta=0.5, target_entropy=-2.0,
                                     grad_clip=1e9)  # fmt: skip
    assert out["ratio_mean"] == pytest.approx(1.0, abs=1e-6)  # stored log-probs = the update's before any step
    assert out["surrogate"] == pytest.approx(batch["advantage"].mean().item(), abs=1e-6)  # ratio 1: mean A
    assert kl > 1e-3
    # H is a 1-sample estimate (a fresh draw each call): the step's own value enters the hand sum
    assert out["loss"] == pytest.approx(-out["surrogate"] + 0.5 * kl - 0.05 * out["entropy"], rel=1e-5)
    assert out["kl"] == pytest.approx(kl, rel=1e-5) and out["kappa"] == pytest.approx(0.05)


def test_grpo_policy_step_moves_kappa_the_right_way_and_keeps_it_out_of_the_clip():
    model, ref, opt, kopt = make_policy()
    batch = policy_batch(model)
    out = q_grpo_dt.grpo_policy_step(model, ref, opt, kopt, batch, 0.2, 1e-3, target_entropy=100.0, grad_clip=0.5)
    assert model.temperature.item() > 0.05 and model.log_temperature.grad is None  # H < rho: kappa grows
    low, ref2, opt2, kopt2 = make_policy()
    q_grpo_dt.grpo_policy_step(low, ref2, opt2, kopt2, batch, 0.2, 1e-3, target_entropy=-100.0, grad_clip=0.5)
    assert low.temperature.item() < 0.05  # H > rho: kappa shrinks
    # a stale, huge kappa gradient does not enter the policy's gradient-norm clip
    stale, ref3, opt3, kopt3 = make_policy()
    stale.log_temperature.grad = torch.tensor(1e6)
    q_grpo_dt.grpo_policy_step(stale, ref3, opt3, kopt3, batch, 0.2, 1e-3, target_entropy=100.0, grad_clip=0.5)
    for (name, p), q in zip(model.named_parameters(), stale.parameters()):
        if name != "log_temperature":
            torch.testing.assert_close(p, q)
    assert np.isfinite(out["loss"])


def test_grpo_policy_step_raises_the_log_prob_of_positive_advantage_actions():
    model, ref, opt, kopt = make_policy(kappa=1e-6, lr=1e-4)  # a small step: the first-order change dominates
    batch = policy_batch(model)
    q_grpo_dt.grpo_policy_step(model, ref, opt, kopt, batch, 0.2, 0.0, -2.0, 1e9)
    with torch.no_grad():
        mu, log_std = q_grpo_dt.entry_policy(model, batch)
        logp = q_grpo_dt.tanh_gaussian_log_prob(mu, log_std, batch["actions"])
    change = (logp - batch["old_logp"]).numpy()
    adv = batch["advantage"].numpy()
    # gradient ascent on mean(ratio * A) (no clip at ratio 1): the A-weighted log-prob change is positive
    assert float((adv * change).sum()) > 0
    # with the signs of the advantages flipped the same step goes the other way
    model2, ref2, opt2, kopt2 = make_policy(kappa=1e-6, lr=1e-4)
    flipped = {**batch, "advantage": -batch["advantage"]}
    q_grpo_dt.grpo_policy_step(model2, ref2, opt2, kopt2, flipped, 0.2, 0.0, -2.0, 1e9)
    with torch.no_grad():
        mu2, log_std2 = q_grpo_dt.entry_policy(model2, batch)
        change2 = (q_grpo_dt.tanh_gaussian_log_prob(mu2, log_std2, batch["actions"]) - batch["old_logp"]).numpy()
    assert float((adv * change2).sum()) < 0


def test_grpo_policy_step_bounds_the_log_ratio_of_a_stale_entry():
    """A stale entry 200 nats below: unbounded, exp overflows float32 (an inf loss stops the run); bounded at
    LOG_RATIO_BOUND = 20 nats, as grpo_dt.py and ppo_dt.py bound theirs, its ratio is e^20 and the loss finite."""
    model, ref, opt, kopt = make_policy()
    batch = policy_batch(model)
    batch["old_logp"] = batch["old_logp"].clone()
    batch["old_logp"][1] -= 200.0  # advantage -1: min(w A, clip(w) A) = -e^20
    out = q_grpo_dt.grpo_policy_step(model, ref, opt, kopt, batch, 0.2, 0.0, -2.0, 1e9)
    assert np.isfinite(out["loss"])
    assert out["ratio_mean"] == pytest.approx((5 + math.exp(q_grpo_dt.LOG_RATIO_BOUND)) / 6, rel=1e-4)


# ---- the loop's steps as functions: lines 7-8, the critic's and the policy's update schedules --------------------


def test_push_groups_advantages_filter_and_fifo_by_hand():
    """Lines 7-8: Eq. (normalization) on the Q scores, members within Delta_r of the mean dropped, the FIFO capped."""
    q = np.array([[10.0, 12.0, 14.0, 20.0], [-3.0, -3.0, -3.0, -3.0]])
    groups = {"w_states": torch.arange(8.0)[:, None], "actions": torch.arange(8.0)[:, None] * 10,
              "old_logp": -torch.arange(8.0), "q": q}  # fmt: skip
    buf, stats = q_grpo_dt.push_groups(None, groups, 2.5, 3, "cpu")
    # group 0 keeps members 0 and 3 (|Q - 14| > 2.5), group 1 (no spread) nothing: 2 entries, in group order
    assert buf["actions"][:, 0].tolist() == [0.0, 30.0] and buf["w_states"][:, 0].tolist() == [0.0, 3.0]
    np.testing.assert_allclose(buf["advantage"].numpy(), np.array([-4.0, 6.0]) / math.sqrt(56 / 3), rtol=1e-6)
    assert "q" in groups and "advantage" not in groups  # the caller's groups are left as they were
    assert stats["sub/kept_fraction"] == 0.25 and stats["sub/filtered_fraction"] == 0.75
    assert stats["sub/q_mean"] == pytest.approx(q.mean()) and stats["sub/buffer_size"] == 2
    assert stats["sub/advantage_abs_mean"] == pytest.approx(5.0 / math.sqrt(56 / 3))
    buf, stats = q_grpo_dt.push_groups(buf, groups, 2.5, 3, "cpu")  # 2 more: the oldest one leaves
    assert buf["actions"][:, 0].tolist() == [30.0, 0.0, 30.0] and stats["sub/buffer_size"] == 3
    nothing = {**groups, "q": np.zeros((2, 4))}  # every member dropped: the buffer is unchanged
    same, stats = q_grpo_dt.push_groups(buf, nothing, 2.5, 3, "cpu")
    assert same is buf and stats["sub/kept_fraction"] == 0.0 and stats["sub/advantage_abs_mean"] == 0.0


def test_policy_updates_count_the_run_and_refresh_pi_ref_on_its_schedule():
    """pi_ref <- pi after every ref_update_every-th update of the run, counted across iterations."""
    model, ref, opt, kopt = make_policy(lr=0.05)
    nets = nets_of(model=model, ref_model=ref, optimizer=opt, kappa_optimizer=kopt)
    buf = policy_batch(model)
    args = q_grpo_dt.Args(n_updates=2, n_batch=4, clip_eps=0.2, kl_beta=1e-3, grad_clip=0.5, ref_update_every=3)
    stats, done = q_grpo_dt.policy_updates(nets, buf, args, -2.0, np.random.default_rng(0), "cpu", 1, 0)
    assert done == 2 and set(stats) >= {"train/ratio_mean", "train/kl", "train/kappa"}
    assert not torch.equal(ref.action_head.bias, model.action_head.bias)  # 2 updates: no refresh yet
    args.n_updates = 1
    _, done = q_grpo_dt.policy_updates(nets, buf, args, -2.0, np.random.default_rng(1), "cpu", 2, done)
    assert done == 3
    for p, r in zip(model.parameters(), ref.parameters()):  # the 3rd update of the run refreshed pi_ref
        assert torch.equal(p, r)
    args.n_updates = 8
    assert q_grpo_dt.policy_updates(nets, None, args, -2.0, np.random.default_rng(2), "cpu", 3, 3) == ({}, 3)  # empty


def test_critic_updates_move_both_targets_and_name_the_step_of_a_nan():
    """After each TD3 step the critic's and the policy's Polyak copies follow; tau 1 copies them exactly."""
    rng = np.random.default_rng(0)
    trajs = [offline_traj(rng.normal(size=(4, 3)), rng.uniform(-1, 1, (4, 2)), rng.normal(size=4), True, [0.0] * 3)
             for _ in range(3)]  # fmt: skip
    replay = q_grpo_dt.offline_records(trajs, np.zeros(3, np.float32), np.ones(3, np.float32), 1e-3, "hopper")
    model, _, _, _ = make_policy()
    policy_target = copy.deepcopy(model).requires_grad_(False)
    with torch.no_grad():
        policy_target.action_head.bias.add_(1.0)
    critic = q_grpo_dt.TwinCritic(3, 2, 16, layer_norm=False)
    critic_target = copy.deepcopy(critic).requires_grad_(False)
    opt = torch.optim.AdamW(critic.parameters(), lr=1e-2)
    nets = nets_of(model=model, critic=critic, critic_target=critic_target, policy_target=policy_target,
                   critic_optimizer=opt)  # fmt: skip
    args = q_grpo_dt.Args(critic_steps=3, critic_batch=5, c_online=2, critic_gamma=0.99, tau=1.0)
    stats = q_grpo_dt.critic_updates(nets, replay, args, rng, "cpu", 1, 0)
    assert stats["critic/replay_transitions"] == 12 and np.isfinite(stats["critic/q1_loss"])
    for a, b in [*zip(critic_target.parameters(), critic.parameters()), *zip(policy_target.parameters(),
                                                                              model.parameters())]:  # fmt: skip
        assert torch.equal(a, b)
    for record in replay:  # every batch holds a NaN reward: the first step stops, and says which it was
        record["rewards"][:] = np.nan
    args.critic_steps, args.critic_batch, args.tau = 2, 64, 0.005
    with pytest.raises(NonFiniteError, match="iteration 2, critic step 4"):
        q_grpo_dt.critic_updates(nets, replay, args, rng, "cpu", 2, 3)


def test_nets_start_from_the_pretrained_dt_and_come_back_from_the_checkpoint_at_this_runs_rates():
    """build_nets: dropout off, kappa = kappa_init, pi_ref and the policy target copies of the DT; nets_state and
    load_nets restore every part exactly (optimiser moments included), with the resumed run's learning rates."""
    args = q_grpo_dt.resolve(q_grpo_dt.Args(env_id="hopper-random-v2", critic_hidden=16))

    def pretrained(seed):
        torch.manual_seed(seed)
        return DecisionTransformer(DTConfig(11, 3, hidden_size=16, n_layer=1, n_head=1, dropout=0.1, max_length=2))

    saved = q_grpo_dt.build_nets(pretrained(0), args, "cpu")
    assert all(m.p == 0.0 for m in saved.model.modules() if isinstance(m, nn.Dropout))
    assert saved.model.temperature.item() == pytest.approx(args.kappa_init)
    same_values(saved.ref_model.state_dict(), saved.model.state_dict())
    same_values(saved.policy_target.state_dict(), saved.model.state_dict())
    for opt in (saved.optimizer, saved.kappa_optimizer, saved.critic_optimizer):  # one step each: moments to restore
        for group in opt.param_groups:
            for p in group["params"]:
                p.grad = torch.ones_like(p)
        opt.step()
    with torch.no_grad():
        for net in (saved.ref_model, saved.policy_target, saved.critic_target):
            for p in net.parameters():
                p.add_(1.0)
    ck = {"model_state": saved.model.state_dict(), **q_grpo_dt.nets_state(saved)}
    assert set(ck) == {"model_state", *q_grpo_dt.CHECKPOINT_PARTS}
    resumed_args = q_grpo_dt.resolve(q_grpo_dt.Args(env_id="hopper-random-v2", critic_hidden=16, learning_rate=3e-5,
                                                    kappa_lr=2e-4, critic_lr=5e-4))  # fmt: skip
    restored = q_grpo_dt.build_nets(pretrained(1), resumed_args, "cpu")
    q_grpo_dt.load_nets(restored, ck, resumed_args)
    same_values(restored.model.state_dict(), saved.model.state_dict())
    for key, field in q_grpo_dt.CHECKPOINT_PARTS.items():
        restored_state = getattr(restored, field).state_dict()
        if "optimizer" in key:  # the saved moments, this run's rates
            assert [g["lr"] for g in restored_state["param_groups"]] == [
                {"optimizer": 3e-5, "kappa_optimizer": 2e-4, "critic_optimizer": 5e-4}[key]
            ] * len(restored_state["param_groups"])
            same_values(restored_state["state"], ck[key]["state"], key)
        else:
            same_values(restored_state, ck[key], key)


def test_probe_groups_scores_offline_points_with_the_critic():
    """Row 0: the Delta_r filter on groups the critic scores at offline windows (Q1 = sum of the action here)."""

    class FakeCritic(nn.Module):
        def forward(self, s, a):
            return a.sum(-1), a.sum(-1) + 1.0

    trajs = [offline_traj([[0.1, 0.2, 0.3]] * 5, [[0.0, 0.0]] * 5, [1.0] * 5, True, [0.0] * 3)]
    flat = q_grpo_dt.flatten_records(q_grpo_dt.offline_records(trajs, np.zeros(3, np.float32),
                                                               np.ones(3, np.float32), 1e-3, "hopper"))  # fmt: skip
    model, _, _, _ = make_policy()
    args = q_grpo_dt.Args(n_traj_sample=3, n_score_points=2, c_online=2, group_size=4, q_score="min", delta_r=0.0)
    torch.manual_seed(0)
    wide = q_grpo_dt.probe_groups(model, FakeCritic(), flat, args, np.random.default_rng(0), "cpu")
    assert wide["sub/kept_fraction"] == 1.0 and wide["sub/q_group_std"] > 0  # sampled actions differ
    torch.manual_seed(0)
    args.delta_r = 1e9
    none = q_grpo_dt.probe_groups(model, FakeCritic(), flat, args, np.random.default_rng(0), "cpu")
    assert none["sub/kept_fraction"] == 0.0 and none["sub/q_mean"] == wide["sub/q_mean"]


# ---- end to end: runs, only full trajectories touch the env, resumes with the same numbers -----------------


SMALL = [*HOPPER, *TINY["q_grpo_dt.py"], "--critic-pretrain-steps", "20", "--no-cuda"]


def run_q_grpo(extra, run_dir):
    """(metrics rows, stdout) of a q_grpo_dt.py run with the tiny flags, which must succeed."""
    # The offline data (a generated stand-in: the tiny checkpoint names no file) goes to a cache of the test's own.
    cache = os.path.join(os.path.dirname(str(run_dir)), "puredt_cache")
    out = ok(run_script("q_grpo_dt.py", [*SMALL, "--run-dir", str(run_dir), *extra], script_env(cache)))
    return metrics_rows(run_dir), out.stdout


def test_end_to_end_and_resume_gives_the_same_numbers(tiny_checkpoint, tmp_path):
    full, stdout = run_q_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "2"], tmp_path / "full")
    assert [r["iteration"] for r in full] == [0, 1, 2]
    assert "iter 2/2" in stdout
    # the environment is touched only by the full trajectories (1 per iteration on MuJoCo)
    for prev, row in zip(full, full[1:]):
        assert row["env_steps"] - prev["env_steps"] == row["rollout/env_steps"] == row["rollout/full_length"]
    assert "train/ratio_mean" in full[2] and math.isfinite(full[2]["train/kl"])
    assert math.isfinite(full[2]["critic/q1_loss"]) and full[2]["sub/kept_fraction"] > 0
    # the critic pretrained on the offline data first (row 0), and its replay holds the offline steps (2000
    # generated steps, fewer than 1000 trajectories) plus every online one
    assert math.isfinite(full[0]["critic_pretrain/q1_loss"]) and 0.0 <= full[0]["sub/kept_fraction"] <= 1.0
    assert full[2]["critic/replay_transitions"] == 2000 + sum(r["rollout/full_length"] for r in full[1:])
    # interrupted after 1 iteration (checkpoint every iteration), then resumed to 2
    run_q_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "1", "--save-every", "1"], tmp_path / "part")
    resumed, _ = run_q_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "2", "--resume"], tmp_path / "part")
    assert [r["iteration"] for r in resumed] == [0, 1, 2]
    # the resumed run is the uninterrupted one, bitwise: every logged value but the clock, and the checkpoint
    # (weights, the three optimisers, both targets, the three buffers, the RNG states and counters)
    for a, b in zip(full, resumed):
        assert {k: v for k, v in a.items() if not k.startswith("time/")} == {
            k: v for k, v in b.items() if not k.startswith("time/")
        }
    ck = [torch.load(tmp_path / d / "checkpoint.pt", map_location="cpu", weights_only=False) for d in ("full", "part")]
    same_values({k: v for k, v in ck[0].items() if k != "args"}, {k: v for k, v in ck[1].items() if k != "args"})
    # the critic replay's offline trajectories are in it by index (the resumed run read them from the data again)
    saved = ck[1]["critic_replay"]
    assert saved[0].keys() == {"offline", "steps", "return"} and "states" in saved[-1]  # the newest: online, whole


def test_a_checkpoint_whose_pretraining_file_is_gone_is_said_and_the_critic_reads_the_stand_in(tiny_checkpoint,
                                                                                               tmp_path):  # fmt: skip
    """The critic reads the file the checkpoint was pretrained on; where that file is gone the same command reads
    other data, so the run says so (the reference runs once passed only where a recording's /tmp still held it)."""
    ckpt = torch.load(tiny_checkpoint, map_location="cpu", weights_only=False)
    gone = tmp_path / "gone" / "hopper-random-v2_uniform-random_20000steps_seed1.hdf5"
    ckpt["dataset_source"] = f"generated:{gone} (uniform-random policy, 20000 steps, seed 1)"
    moved = tmp_path / "moved.pt"
    torch.save(ckpt, moved)
    _, stdout = run_q_grpo(["--pretrained-path", str(moved), "--iterations", "1"], tmp_path / "run")
    source = next(line for line in stdout.splitlines() if line.startswith("offline data for the critic: "))
    assert source.startswith("offline data for the critic: generated:") and str(gone) not in source
    assert f"note: the checkpoint was pretrained on {gone}, which is not on this machine" in stdout
    _, stdout = run_q_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "1"], tmp_path / "named")
    assert "note: the checkpoint" not in stdout  # it names no file: nothing to say


def test_the_copied_grpo_table_is_grpo_dts():
    import grpo_dt

    assert q_grpo_dt.PRESETS is grpo_dt.PRESETS  # one paper table for both scripts (common/presets.py)


# ---- the study's protocol flags: extra evaluations that change nothing the run trains or logs -------------------


def same_values(a, b, where="") -> None:
    """Checkpoint contents equal exactly: tensors, arrays, dicts, lists and scalars, recursively."""
    assert type(a) is type(b), where
    if isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            same_values(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            same_values(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b, where


def test_protocol_flags_log_the_same_training_values_and_save_the_same_checkpoint(tiny_checkpoint, tmp_path):
    """With --protocol-context 2 --protocol-rtg 3600 --eval-stochastic every value both runs log (all but time/*) is
    bitwise the same, and so is the final checkpoint (weights, optimisers, buffers, both RNG states)."""
    flags = ["--pretrained-path", tiny_checkpoint, "--iterations", "2"]
    plain, _ = run_q_grpo(flags, tmp_path / "plain")
    study, _ = run_q_grpo([*flags, "--protocol-context", "2", "--protocol-rtg", "3600", "--eval-stochastic"],
                          tmp_path / "study")  # fmt: skip
    new = {"eval/protocol_score", "eval/protocol_score_std", "eval/protocol_return", "eval/protocol_length",
           "eval/stochastic_score", "eval/stochastic_score_std", "eval/stochastic_entropy"}  # fmt: skip
    assert [r["iteration"] for r in study] == [0, 1, 2]
    for a, b in zip(plain, study):
        assert set(b) - set(a) == new | {"time/protocol_eval", "time/stochastic_eval"}  # iteration 0 too
        assert {k: v for k, v in a.items() if not k.startswith("time/")} == {k: b[k] for k in a if
                                                                            not k.startswith("time/")}  # fmt: skip
        assert all(math.isfinite(b[k]) for k in new) and b["eval/protocol_length"] >= 1
    ck = [
        torch.load(tmp_path / d / "checkpoint.pt", map_location="cpu", weights_only=False) for d in ("plain", "study")
    ]
    assert ck[0]["args"]["protocol_context"] is None and ck[1]["args"]["protocol_context"] == 2
    same_values({k: v for k, v in ck[0].items() if k != "args"}, {k: v for k, v in ck[1].items() if k != "args"})


def test_protocol_evaluations_at_the_native_context_and_target_give_the_native_score_and_touch_no_rng():
    """The protocol at (c_online, g_online) scores what the script's own evaluation scores; the sampled evaluation
    draws only from its own generator: torch's, numpy's and random's global states and the model's mode stay."""
    import random

    from common.envs import get_spec
    from common.evaluation import protocol_evaluations

    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(11, 3, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=3))
    mean, std, spec = np.zeros(11, np.float32), np.ones(11, np.float32), get_spec("hopper-random-v2")
    episodes, _ = q_grpo_dt.run_episodes(model, spec.name, 3, 10_000, 3600.0, 2, mean, std, 1e-3, "cpu",
                                         deterministic=True)  # the native evaluation's episodes  # fmt: skip
    returns, lengths = np.array([e["return"] for e in episodes]), np.array([e["length"] for e in episodes])
    model.train()
    rng = np.random.default_rng(5)
    before = (torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate(), rng.bit_generator.state)
    out = protocol_evaluations(model, spec.name, spec.normalized_score, 3, 10_000, 4, mean, std, 1e-3, "cpu", 2,
                               3600.0, stochastic=(2, 3600.0))  # fmt: skip
    assert torch.equal(torch.get_rng_state(), before[0]) and np.array_equal(np.random.get_state()[1], before[1])
    assert random.getstate() == before[2] and rng.bit_generator.state == before[3] and model.training
    assert out["eval/protocol_score"] == pytest.approx(float(spec.normalized_score(returns).mean()), rel=1e-12)
    assert out["eval/protocol_return"] == pytest.approx(returns.mean(), rel=1e-12)
    assert out["eval/protocol_length"] == lengths.mean()
    # the sampled policy acts otherwise than its mean, and the same iteration draws the same episodes
    again = protocol_evaluations(model, spec.name, spec.normalized_score, 3, 10_000, 4, mean, std, 1e-3, "cpu",
                                 stochastic=(2, 3600.0))  # fmt: skip
    assert again["eval/stochastic_score"] == out["eval/stochastic_score"] != out["eval/protocol_score"]
    assert math.isfinite(out["eval/stochastic_entropy"])
