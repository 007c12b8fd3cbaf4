"""IQL (iql.py): the critic and actor math with hand values, a trained critic, presets, and resumable runs."""

import csv
import functools
import json
import math
import os

import helpers
import numpy as np
import pytest
import torch
import torch.nn as nn
from helpers import HOPPER, ROOT, metrics_rows, script_env

import iql
from common.envs import DATASETS
from common.model import tanh_gaussian_log_prob
from common.replay import with_next_observations

# ---- the expectile regression of V (Kostrikov et al. 2021, Eq. 5) --------------------------------------------


def test_expectile_loss_hand_computed_with_weights_on_both_sides_of_zero():
    diff = torch.tensor([[2.0, -1.0, 0.5], [-3.0, 4.0, 0.0]])  # u = Q - V
    mask = torch.tensor([[True, True, True], [False, True, True]])
    # real positions: 0.7*4 + 0.3*1 + 0.7*0.25 + 0.7*16 + 0 = 14.475 over 5; the padded -3 (0.3*9) is left out
    assert iql.expectile_loss(diff, 0.7, mask).item() == pytest.approx(14.475 / 5)
    # tau 0.1 weighs the negative side 0.9: 0.1*4 + 0.9*1 + 0.1*0.25 + 0.1*16 = 2.925
    assert iql.expectile_loss(diff, 0.1, mask).item() == pytest.approx(2.925 / 5)
    # tau 0.5 is half the squared error
    assert iql.expectile_loss(diff, 0.5, mask).item() == pytest.approx(0.5 * (4 + 1 + 0.25 + 16) / 5)


@pytest.mark.parametrize("tau", [0.1, 0.5, 0.9])
def test_expectile_regression_of_a_constant_lands_on_the_expectile(tau):
    # Q samples {0, 1} with equal mass: the tau-expectile v solves tau (1 - v) = (1 - tau) v, so v = tau
    q = torch.tensor([[0.0, 1.0, 0.0, 1.0]])
    v = torch.zeros((), requires_grad=True)
    opt = torch.optim.SGD([v], lr=0.5)
    for _ in range(300):
        opt.zero_grad()
        iql.expectile_loss(q - v, tau, torch.ones_like(q, dtype=torch.bool)).backward()
        opt.step()
    assert v.item() == pytest.approx(tau, abs=1e-4)


# ---- the Q target and the critic step ----------------------------------------------------------------------


def test_q_target_with_and_without_done():
    r = torch.tensor([1.0, 2.0, -0.5])
    done = torch.tensor([0.0, 1.0, 0.0])
    next_v = torch.tensor([10.0, 10.0, 4.0])
    # r + 0.9 * next_v where not done; r alone at the terminal
    np.testing.assert_allclose(iql.q_target(r, done, next_v, 0.9).numpy(), [10.0, 2.0, 3.1], rtol=1e-6)


class ToyTarget(nn.Module):
    """The target critic: Q1' = sum(s) + sum(a) + 1, Q2' = Q1' - 1 (the smaller), V'(s, t) = 10 sum(s) + t."""

    def forward(self, s, a, t=None):
        q = s.sum(-1) + a.sum(-1)
        return q + 1.0, q

    def value(self, s, t=None):
        return 10.0 * s.sum(-1) + t.float()


class ToyOnline(nn.Module):
    """The online critic: constants V = 2, Q1 = 20, Q2 = 30 (as parameters, so the loss has gradients)."""

    def __init__(self):
        super().__init__()
        self.v0, self.q1_0, self.q2_0 = (nn.Parameter(torch.tensor(x)) for x in (2.0, 20.0, 30.0))

    def forward(self, s, a, t=None):
        shape = s.shape[:-1]
        return self.q1_0.expand(shape), self.q2_0.expand(shape)

    def value(self, s, t=None):
        return self.v0.expand(s.shape[:-1])


def test_critic_loss_targets_come_from_the_target_critic_at_the_data_action_and_the_next_step():
    batch = {
        "states": torch.tensor([[[1.0], [2.0], [3.0]]]),  # [B=1, K=3, obs=1]
        "actions": torch.tensor([[[0.5], [0.5], [-1.0]]]),
        "next_states": torch.tensor([[[2.0], [3.0], [4.0]]]),
        "rewards": torch.tensor([[1.0, 1.0, 2.0]]),
        "terminals": torch.tensor([[0.0, 0.0, 1.0]]),
        "timesteps": torch.tensor([[0, 1, 2]]),
        "mask": torch.tensor([[False, True, True]]),  # position 0 is padding
    }
    loss, adv, stats = iql.iql_critic_loss(ToyOnline(), ToyTarget(), batch, expectile=0.7, gamma=0.9)
    # min of the target twins at the data action: s + a = [1.5, 2.5, 2.0]; advantage = that - V = [-0.5, 0.5, 0.0]
    np.testing.assert_allclose(adv.numpy(), [[-0.5, 0.5, 0.0]])
    # V loss over the real positions: (0.7 * 0.25 + 0.7 * 0) / 2
    assert stats["v_loss"].item() == pytest.approx(0.0875)
    # V'(s', t + 1) = [21, 32, 43]; y = r + 0.9 (1 - done) V' = [., 29.8, 2.0]
    # Q loss: ((20 - 29.8)^2 + (30 - 29.8)^2 + (20 - 2)^2 + (30 - 2)^2) / 2 = (96.08 + 1108) / 2
    assert stats["q_loss"].item() == pytest.approx(602.04, rel=1e-5)
    assert loss.item() == pytest.approx(602.04 + 0.0875, rel=1e-5)


def test_trained_critic_learns_q_and_the_upper_expectile_v():
    # One state, actions -1 and +1 with reward = action, each transition terminal: Q(s, a) = a and
    # V(s) = the tau-expectile of Q over the data actions, tau (1 - v) = (1 - tau)(v + 1): v = 2 tau - 1 = 0.8.
    torch.manual_seed(0)
    critic = iql.IQLCritic(2, 1, hidden=32)
    target = iql.IQLCritic(2, 1, hidden=32)
    target.load_state_dict(critic.state_dict())
    opt = torch.optim.Adam(critic.parameters(), lr=3e-3)
    K = 8
    actions = torch.tensor([-1.0, 1.0] * (K // 2)).view(1, K, 1)
    batch = {"states": torch.ones(1, K, 2), "actions": actions, "next_states": torch.zeros(1, K, 2),
             "rewards": actions[..., 0], "terminals": torch.ones(1, K), "timesteps": torch.zeros(1, K).long(),
             "mask": torch.ones(1, K, dtype=torch.bool)}  # fmt: skip
    for _ in range(1500):
        loss, _, _ = iql.iql_critic_loss(critic, target, batch, expectile=0.9, gamma=0.99)
        opt.zero_grad()
        loss.backward()
        opt.step()
        iql.polyak_update(target, critic, 0.05)
    with torch.no_grad():
        q1, q2 = critic(batch["states"], actions)
        v = critic.value(batch["states"][:, :1])
    np.testing.assert_allclose(q1[0, :2].numpy(), [-1.0, 1.0], atol=0.02)
    np.testing.assert_allclose(q2[0, :2].numpy(), [-1.0, 1.0], atol=0.02)
    assert v.item() == pytest.approx(0.8, abs=0.03)  # not the mean 0, not the max 1


# ---- the actor: AWR weights, the AWR loss, the combined loss ---------------------------------------------------


def test_awr_weights_and_their_clamp():
    adv = torch.tensor([-1.0, 0.0, 1.0, 2.0], requires_grad=True)
    w = iql.awr_weights(adv, beta=3.0)
    np.testing.assert_allclose(w.detach().numpy(), [math.exp(-3), 1.0, math.exp(3), 100.0], rtol=1e-6)  # e^6 -> 100
    assert not w.requires_grad  # the weights are constants for the actor
    np.testing.assert_allclose(iql.awr_weights(adv, beta=1.0).numpy()[-1], math.exp(2), rtol=1e-6)  # below the clamp


def test_awr_loss_is_the_weighted_mean_over_real_positions():
    log_prob = torch.tensor([[1.0, 2.0, 3.0]])
    weights = torch.tensor([[10.0, 1.0, 2.0]])
    mask = torch.tensor([[False, True, True]])
    assert iql.awr_loss(log_prob, weights, mask).item() == pytest.approx(-(1 * 2 + 2 * 3) / 2)


def test_awr_training_moves_the_policy_to_the_advantage_weighted_action():
    # Two replay actions at one context, +0.5 with advantage +1 and -0.5 with advantage -1, beta 3. The pre-tanh
    # Gaussian that maximises the weighted log-likelihood has the weighted mean of atanh(a): atanh(0.5) * tanh(3).
    mu = torch.zeros(1, 1, 1, requires_grad=True)
    log_std = torch.zeros(1, 1, 1, requires_grad=True)
    actions = torch.tensor([[[0.5], [-0.5]]])  # [B=1, K=2, act=1]
    weights = iql.awr_weights(torch.tensor([[1.0, -1.0]]), beta=3.0)
    mask = torch.ones(1, 2, dtype=torch.bool)
    opt = torch.optim.Adam([mu, log_std], lr=0.02)
    for _ in range(2000):
        lp = tanh_gaussian_log_prob(mu.expand(1, 2, 1), log_std.expand(1, 2, 1), actions)
        loss = iql.awr_loss(lp, weights, mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert mu.item() == pytest.approx(math.atanh(0.5) * math.tanh(3.0), abs=2e-3)
    assert math.tanh(mu.item()) > 0.45  # the high-advantage action, not the mean action 0


def test_actor_loss_combines_supervised_and_awr_terms_with_their_coefficients():
    torch.manual_seed(0)
    mu, log_std = torch.randn(2, 3, 2), torch.full((2, 3, 2), -0.5)
    actions = torch.tanh(torch.randn(2, 3, 2))
    mask = torch.tensor([[False, True, True], [True, True, True]])
    adv = torch.tensor([[5.0, 0.1, -0.2], [0.3, 40.0, 0.0]])
    args = iql.Args(sup_coeff=0.5, rl_coeff=0.1, entropy_reg=False, beta=3.0)
    loss, _, stats = iql.iql_actor_loss(mu, log_std, actions, mask, adv, torch.tensor(0.2), args)
    lp = tanh_gaussian_log_prob(mu, log_std, actions).numpy()
    m = mask.numpy()
    w = np.minimum(np.exp(3.0 * adv.numpy().astype(np.float64)), 100.0)
    expected = 0.5 * -(lp[m].mean()) + 0.1 * -((w * lp)[m].mean())
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    assert stats["awr_clip_frac"].item() == pytest.approx(1 / 5)  # only the advantage 40 hits the clamp
    pure = iql.iql_actor_loss(mu, log_std, actions, mask, adv, torch.tensor(0.2), iql.Args(beta=3.0))[0]
    assert pure.item() == pytest.approx(0.1 * -((w * lp)[m].mean()), rel=1e-5)  # defaults: pure IQL, AWR x 0.1


# ---- Polyak, the timestep input, reward transforms ---------------------------------------------------------


def test_polyak_update():
    target, source = nn.Linear(2, 1), nn.Linear(2, 1)
    nn.init.zeros_(target.weight), nn.init.ones_(source.weight)
    iql.polyak_update(target, source, 0.005)
    np.testing.assert_allclose(target.weight.detach().numpy(), 0.005)
    iql.polyak_update(target, source, 0.005)
    np.testing.assert_allclose(target.weight.detach().numpy(), 1 - 0.995**2, rtol=1e-6)


def test_binarized_timesteps_and_the_time_aware_critic():
    bits = iql.binarize_timesteps(torch.tensor([0, 5, 1023, 2000]), 10)
    assert bits[0].sum() == 0
    assert bits[1].tolist() == [0.0] * 7 + [1.0, 0.0, 1.0]  # 5 = 101, most significant bit first
    assert bits[2].sum() == 10 and bits[3].sum() == 10  # 2000 saturates at 2^10 - 1
    torch.manual_seed(0)
    critic = iql.IQLCritic(3, 2, hidden=8, time_bits=10)
    s, a = torch.zeros(2, 3), torch.zeros(2, 2)
    v = critic.value(s, torch.tensor([0, 7]))
    q1, _ = critic(s, a, torch.tensor([0, 7]))
    assert v[0] != v[1] and q1[0] != q1[1]  # the same state at two timesteps
    assert critic.v[0].in_features == 3 + 10 and critic.q1[0].in_features == 3 + 2 + 10


def test_critic_layer_norm_is_off_on_mujoco_and_parameter_free_elsewhere():
    assert iql.resolve(iql.Args(env_id="hopper-medium-v2")).critic_layer_norm is False
    assert iql.resolve(iql.Args(env_id="door-human-v1")).critic_layer_norm is True
    lns = [m for m in iql.IQLCritic(3, 2, hidden=8, layer_norm=True).modules() if isinstance(m, nn.LayerNorm)]
    assert len(lns) == 6 and all(m.weight is None for m in lns)  # 2 per MLP, no scale or shift


def test_the_critic_sees_the_familys_transformed_rewards_and_the_dt_the_raw_ones():
    r = np.array([0.0, 1.0, 200.0])
    traj = {"observations": np.zeros((3, 1)), "next_observations": np.zeros((3, 1)), "actions": np.zeros((3, 1)),
            "rewards": r, "rtg": r[::-1].cumsum()[::-1], "terminals": np.zeros(3)}  # fmt: skip
    for name, expected in (("hammer-human-v1", [0.0, 0.001, 0.2]), ("antmaze-umaze-v2", [-1.0, 0.0, 199.0]),
                           ("walker2d-random-v2", r)):  # fmt: skip
        reward_fn = functools.partial(iql.critic_rewards, env_id=name)  # as iql.py's main flattens its replay
        flat = iql.flatten_replay([traj], np.zeros(1, np.float32), np.ones(1, np.float32), reward_fn)
        np.testing.assert_allclose(flat["rewards"], expected, rtol=1e-6)
        assert flat["rewards"].dtype == np.float32
        np.testing.assert_allclose(flat["rtg"], [201.0, 201.0, 200.0])  # RTG tokens stay raw


# ---- presets ----------------------------------------------------------------------------------------------------


def test_presets_match_their_published_values():
    with open(os.path.join(ROOT, "tests", "data", "iql_presets.csv")) as f:
        rows = list(csv.DictReader(f))
    assert {r["dataset"] for r in rows} == set(iql.PRESETS) == set(DATASETS)
    for r in rows:
        preset = iql.PRESETS[r["dataset"]]
        assert set(preset) == set(r) - {"dataset"}
        for key, value in preset.items():
            assert value == pytest.approx(float(r[key])), (r["dataset"], key)


def test_preset_is_applied_and_explicit_flags_win():
    a = iql.resolve(iql.Args(env_id="door-human-v1", beta=5.0))
    assert (a.expectile, a.beta, a.critic_lr, a.replay_size, a.eval_context) == (0.9, 5.0, 2e-4, 5000, 1)
    w = iql.resolve(iql.Args(env_id="walker2d-random-v2"))
    assert (w.learning_rate, w.weight_decay, w.min_env_steps, w.online_rtg) == (1e-3, 1e-3, 1000, 10000)
    h = iql.resolve(iql.Args(env_id="hopper-medium-v2"))
    assert (h.sup_coeff, h.rl_coeff, h.gamma, h.tau, h.min_env_steps) == (0.0, 0.1, 0.99, 0.005, 0)


def test_pretrain_flags_carry_this_runs_data_source():
    a = iql.Args(dataset_path="/d/x.hdf5", pretrain_flags="--num-updates 3")
    assert iql.pretrain_flags_for(a) == "--num-updates 3 --dataset-path /d/x.hdf5"
    b = iql.Args(dataset_path="/d/x.hdf5", pretrain_flags="--dataset-path /d/y.hdf5")
    assert iql.pretrain_flags_for(b) == "--dataset-path /d/y.hdf5"  # the user's choice is kept
    assert iql.pretrain_flags_for(iql.Args(generated_steps=2000)) == "--generated-steps 2000"
    assert iql.pretrain_flags_for(iql.Args()) == ""


# ---- the replay and its samples -----------------------------------------------------------------------------


def test_replay_seeding_relabeling_and_right_aligned_samples():
    trajs = []
    for n, ret in ((10, 5.0), (30, 1.0), (60, 9.0)):
        t = {"observations": np.full((n, 1), n, np.float32), "actions": np.zeros((n, 1), np.float32),
             "rewards": np.full(n, ret / n, np.float32), "terminals": np.zeros(n, bool)}  # fmt: skip
        t["terminals"][-1] = True
        trajs.append(iql.hindsight_relabel(with_next_observations(t), 1.0))
    replay = iql.seed_replay(trajs, 2)
    assert [len(t["rewards"]) for t in replay] == [10, 60]  # the best two, ascending by return
    assert [len(t["rewards"]) for t in iql.push_fifo(replay, [trajs[1]], 2)] == [60, 30]
    flat = iql.flatten_replay(trajs, np.zeros(1, np.float32), np.ones(1, np.float32))
    batch = iql.sample_segments(flat, 4, 20000, np.random.default_rng(0), "cpu")
    assert batch["mask"][:, -1].all()
    owner = batch["states"][:, -1, 0].numpy()
    np.testing.assert_allclose([(owner == n).mean() for n in (10, 30, 60)], [0.1, 0.3, 0.6], atol=0.01)
    t_last = batch["timesteps"][:, -1].numpy()
    # the terminal is the last step only; the RTG token is the achieved return-to-go
    np.testing.assert_array_equal(batch["terminals"][:, -1].numpy(), (t_last == owner - 1).astype(np.float32))
    ret = {10: 5.0, 30: 1.0, 60: 9.0}
    expected_rtg = np.array([ret[n] / n * (n - t) for n, t in zip(owner.astype(int), t_last)])
    np.testing.assert_allclose(batch["rtg"][:, -1, 0].numpy(), expected_rtg, rtol=1e-5)


# ---- end to end: metrics, checkpoint, resume, non-finite numbers ------------------------------------------------

TINY = [*HOPPER, *helpers.TINY["iql.py"], "--updates-per-iter", "3", "--no-cuda"]


def run_script(extra, run_dir, cache, ok=True):
    """iql.py with the tiny flags: (metrics rows, stdout) of a run that must succeed, else the finished process."""
    out = helpers.run_script("iql.py", [*TINY, "--run-dir", str(run_dir), *extra], script_env(cache))
    if not ok:
        return out
    helpers.ok(out)
    return metrics_rows(run_dir), out.stdout


def test_end_to_end_and_resume_gives_the_same_numbers(tiny_checkpoint, tmp_path, cache):
    pre = ["--pretrained-path", tiny_checkpoint]
    full, stdout = run_script([*pre, "--iterations", "3", "--capture-video"], tmp_path / "full", cache)
    # recording the video changes no logged number: the resumed run below, made without it, must match
    assert (tmp_path / "full" / "videos" / "final.gif").read_bytes()[:6] == b"GIF89a"
    assert [r["iteration"] for r in full] == [0, 1, 2, 3]
    assert all(np.isfinite(r["eval/normalized_score"]) for r in full)
    assert full[3]["env_steps"] > full[2]["env_steps"] > full[1]["env_steps"] >= 40  # min_env_steps each iteration
    for key in ("train/v_loss", "train/q_loss", "train/awr_loss", "train/awr_weight", "train/actor_loss"):
        assert np.isfinite(full[3][key]), key
    assert "train/v_loss" in full[0] and "train/actor_loss" not in full[0]  # iteration 0: critic pretraining only
    assert "critic pretrain 4/4" in stdout and "iter 3/3" in stdout
    config = json.load(open(tmp_path / "full" / "config.json"))
    assert (config["expectile"], config["beta"], config["context"], config["eval_context"]) == (0.7, 3.0, 5, 5)
    ck = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)
    assert ck["iteration"] == 3 and ck["model_config"]["hidden_size"] == 16 and "critic_target_state" in ck
    before = torch.load(tiny_checkpoint, weights_only=False)["model_state"]["action_head.weight"]
    assert not torch.equal(before, ck["model_state"]["action_head.weight"])  # the DT was finetuned
    # interrupted after iteration 2 (a checkpoint every iteration), resumed to 3
    part, _ = run_script([*pre, "--iterations", "2", "--save-every", "1"], tmp_path / "part", cache)
    assert [r["iteration"] for r in part] == [0, 1, 2]
    # the schedule (Yan et al.'s train_iteration, actor interval 1): 4 critic pretraining steps, then per iteration
    # 3 critic steps each followed by an actor step; the warmup counts actor steps only
    ck2 = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=False)
    assert (ck2["n_updates"], ck2["scheduler"]["last_epoch"]) == (6, 6)
    assert {int(s["step"]) for s in ck2["critic_optimizer"]["state"].values()} == {10}
    # the study's protocol flags log more and change nothing else: metrics, weights, optimisers, RNG states
    flags = ["--protocol-context", "5", "--protocol-rtg", "3600", "--eval-stochastic"]  # = the native C and G
    flagged, _ = run_script([*pre, "--iterations", "2", "--save-every", "1", *flags], tmp_path / "flagged", cache)
    for a, b in zip(part, flagged):
        assert {k: v for k, v in a.items() if not k.startswith("time/")} == {
            k: v for k, v in b.items() if k in a and not k.startswith("time/")
        }
        assert b["eval/protocol_score"] == b["eval/normalized_score"]  # the same evaluation: same C, G, seeds
        assert np.isfinite(b["eval/stochastic_score"]) and np.isfinite(b["eval/stochastic_entropy"])
    ckf = torch.load(tmp_path / "flagged" / "checkpoint.pt", weights_only=False)
    for key in (
        "model_state",
        "critic_state",
        "critic_target_state",
        "optimizer",
        "critic_optimizer",
        "numpy_rng",
        "torch_rng",
        "env_steps",
        "n_updates",
    ):
        helpers.assert_same(ckf[key], ck2[key], key)
    resumed, out = run_script([*pre, "--iterations", "3", "--resume"], tmp_path / "part", cache)
    assert "resumed from" in out and "critic pretrain" not in out
    assert [r["iteration"] for r in resumed] == [0, 1, 2, 3]
    # resume is exact: the same rollouts, metrics and weights as the uninterrupted run (the temperature's own
    # gradient is kept out of the policy's clip, so nothing depends on what a fresh process lacks)
    untimed = [[{k: v for k, v in r.items() if not k.startswith("time/")} for r in rows] for rows in (full, resumed)]
    assert untimed[1] == untimed[0]
    end = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=False)
    assert all(torch.equal(end["model_state"][k], ck["model_state"][k]) for k in end["model_state"])
    # the resumed run read its offline trajectories from the dataset: its checkpoint keeps them by index
    assert end["replay"][0].keys() == {"offline", "steps", "return"}
    assert "observations" in end["replay"][-1]  # the newest: online, whole
    helpers.assert_same(end["replay"], ck["replay"], "replay")
    # a diverging critic (lr 1e30: its loss overflows) stops the run with one line; the last good checkpoint stays
    bad = run_script([*pre, "--iterations", "4", "--resume", "--critic-lr", "1e30"], tmp_path / "part", cache,
                     ok=False)  # fmt: skip
    assert bad.returncode != 0
    assert bad.stderr.strip().splitlines()[-1].startswith("error: non-finite critic_loss")
    kept = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=False)
    assert kept["iteration"] == 3 and all(torch.isfinite(v).all() for v in kept["critic_state"].values())


def test_user_mistakes_are_one_line_errors(tmp_path, cache):
    out = run_script(["--pretrained-path", str(tmp_path / "missing.pt")], tmp_path / "r", cache, ok=False)
    assert out.returncode != 0 and out.stderr.strip().endswith("does not exist")
    out = run_script(["--expectile", "1.5"], tmp_path / "r", cache, ok=False)
    assert out.returncode != 0 and out.stderr.strip().splitlines()[-1].startswith("error: --expectile")
