"""Q-guided GRPO-DT's pieces (q_grpo_dt.py) with values that can fail, and a resumable end-to-end run."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn as nn

import q_grpo_dt
from common.envs import DATASETS
from common.model import DecisionTransformer, DTConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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

    out = q_grpo_dt.q_scored_groups(model, FakeCritic(), [(0, 1), (0, 3)], replay, 4, "q1", "cpu")
    a = out["actions"].view(2, 4, 2)
    np.testing.assert_allclose(out["q"], a.sum(-1).numpy(), rtol=1e-6)
    out_min = q_grpo_dt.q_scored_groups(model, FakeCritic(), [(0, 1)], replay, 4, "min", "cpu")
    np.testing.assert_allclose(out_min["q"], -np.abs(out_min["actions"].sum(-1).numpy())[None], rtol=1e-6)
    # the 4 members of a point share its window; old_logp is the current policy's log-prob of each action
    torch.testing.assert_close(out["w_states"][:4], torch.as_tensor(windows["states"][[1] * 4]))
    with torch.no_grad():
        mu, log_std = q_grpo_dt.policy_on_windows(model, {k[2:]: v for k, v in out.items() if k.startswith("w_")})
        logp = q_grpo_dt.tanh_gaussian_log_prob(mu, log_std, out["actions"])
    torch.testing.assert_close(logp, out["old_logp"])


# ---- the TD3 target --------------------------------------------------------------------------------


def test_td3_target_noise_clip_action_clip_min_of_twins_and_done_masking():
    seen = {}

    def critic(s, a):  # Q1 = 10 * sum(a) + s, Q2 = 10 * sum(a) + s + 1 for row 0, - 1 for row 1
        seen["a"] = a.clone()
        base = 10 * a.sum(-1) + s[:, 0]
        return base, base + torch.tensor([1.0, -1.0])

    next_state = torch.tensor([[1.0], [2.0]])
    mean_action = torch.tensor([[0.9, 0.0], [-0.2, 0.1]])
    noise = torch.tensor([[0.7, -0.1], [-0.8, 0.3]])  # clipped to +-0.5 -> [[0.5, -0.1], [-0.5, 0.3]]
    reward = torch.tensor([1.0, 2.0])
    y, a = q_grpo_dt.td3_target(critic, next_state, mean_action, reward, torch.tensor([False, False]), 0.9,
                                0.2, 0.5, noise=noise)  # fmt: skip
    # a' = clip(mean + clip(noise)): [[1.4 -> 1.0, -0.1], [-0.7, 0.4]]
    torch.testing.assert_close(a, torch.tensor([[1.0, -0.1], [-0.7, 0.4]]))
    torch.testing.assert_close(seen["a"], a)
    # min of twins: row 0 Q1 = 9 + 1 = 10 (Q2 = 11); row 1 Q2 = -3 + 2 - 1 = -2 (Q1 = -1)
    torch.testing.assert_close(y, torch.tensor([1.0 + 0.9 * 10.0, 2.0 + 0.9 * -2.0]))
    # termination: no bootstrap, y = r
    y_done, _ = q_grpo_dt.td3_target(critic, next_state, mean_action, reward, torch.tensor([True, False]), 0.9,
                                     0.2, 0.5, noise=noise)  # fmt: skip
    torch.testing.assert_close(y_done, torch.tensor([1.0, 2.0 + 0.9 * -2.0]))


def test_td3_target_drawn_noise_stays_within_the_clip():
    torch.manual_seed(0)
    mean = torch.zeros(20000, 3)
    _, a = q_grpo_dt.td3_target(lambda s, a: (a.sum(-1), a.sum(-1)), torch.zeros(20000, 1), mean,
                                torch.zeros(20000), torch.zeros(20000, dtype=torch.bool), 0.99, 0.2, 0.5)  # fmt: skip
    assert a.abs().max().item() == pytest.approx(0.5)  # 0.2 * N(0,1) reaches 2.5 sigma in 20000 * 3 draws
    assert a.std().item() == pytest.approx(0.2, rel=0.05)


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
    # the Q-guided policy values of the appendix, not GRPO-DT's table; Delta_r 0 (a margin on Q
    # values, see PRESET_UNUSED); the rest from the preset
    assert (h.learning_rate, h.kappa_init, h.clip_eps, h.delta_r, h.g_online, h.n_batch) == (1e-5, 1e-2, 0.2, 0.0,
                                                                                             7200, 256)  # fmt: skip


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
    data = q_grpo_dt.replay_transitions(eps, "hopper", "cpu")
    n0 = eps[0]["length"]
    # next window of step t = stored window of step t + 1; after the last step, the final window
    torch.testing.assert_close(
        data["next_windows"]["states"][: n0 - 1], torch.as_tensor(eps[0]["windows"]["states"][1:])
    )
    torch.testing.assert_close(
        data["next_windows"]["states"][n0 - 1], torch.as_tensor(eps[0]["final_window"]["states"])
    )
    assert data["terminated"].tolist() == [False] * (n0 - 1) + [True] + [False] * (eps[1]["length"] - 1) + [True]
    torch.testing.assert_close(data["state"][:n0], torch.as_tensor(eps[0]["windows"]["states"][:, -1]))


# ---- end to end: runs, only full trajectories touch the env, resumes with the same numbers -----------------


SMALL = ["--env-id", "hopper-random-v2", "--n-traj-sample", "2", "--n-score-points", "2", "--group-size", "4",
         "--n-batch", "8", "--n-updates", "2", "--eval-episodes", "2", "--critic-steps", "5", "--critic-batch", "16",
         "--critic-hidden", "32", "--delta-r", "0.0", "--no-cuda"]  # fmt: skip


def run_q_grpo(extra, run_dir):
    cmd = [sys.executable, os.path.join(ROOT, "q_grpo_dt.py"), *SMALL, "--run-dir", str(run_dir), *extra]
    # One BLAS thread: on a shared 2-core machine, 2 threads per process can be ~30x slower (measured).
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [json.loads(r) for r in f], out.stdout


def test_end_to_end_and_resume_gives_the_same_numbers(tiny_checkpoint, tmp_path):
    full, stdout = run_q_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "2"], tmp_path / "full")
    assert [r["iteration"] for r in full] == [0, 1, 2]
    assert "iter 2/2" in stdout
    # the environment is touched only by the full trajectories (1 per iteration on MuJoCo)
    for prev, row in zip(full, full[1:]):
        assert row["env_steps"] - prev["env_steps"] == row["rollout/env_steps"] == row["rollout/full_length"]
    assert "train/ratio_mean" in full[2] and math.isfinite(full[2]["train/kl"])
    assert math.isfinite(full[2]["critic/q1_loss"]) and full[2]["sub/kept_fraction"] > 0
    assert full[2]["critic/replay_transitions"] == sum(r["rollout/full_length"] for r in full[1:])
    # interrupted after 1 iteration (checkpoint every iteration), then resumed to 2
    run_q_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "1", "--save-every", "1"], tmp_path / "part")
    resumed, _ = run_q_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "2", "--resume"], tmp_path / "part")
    assert [r["iteration"] for r in resumed] == [0, 1, 2]
    # Rollouts continue exactly; the weights agree to float rounding only, because MKL's matmul
    # results depend on memory alignment, which differs between the two processes.
    for a, b in zip(full, resumed):
        assert a["env_steps"] == b["env_steps"]
        assert a.get("rollout/full_length") == b.get("rollout/full_length")
        assert a["eval/normalized_score"] == pytest.approx(b["eval/normalized_score"], rel=1e-5)
        if "critic/q1_loss" in a:
            assert a["critic/q1_loss"] == pytest.approx(b["critic/q1_loss"], rel=1e-3)


def test_the_copied_grpo_table_is_grpo_dts():
    import grpo_dt

    assert q_grpo_dt._TABLE == grpo_dt._TABLE  # the same paper table in both scripts (no drift)
