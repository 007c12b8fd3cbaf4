"""GRPO-DT's pieces (grpo_dt.py) with values that can fail, and a resumable end-to-end run."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import grpo_dt
from common.model import DecisionTransformer, DTConfig
from common.state import BatchEnv

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---- advantages and the Delta_r filter (Eq. normalization, appendix) --------------------------


def test_group_advantages_hand_computed():
    rewards = np.array([[1.0, 2.0, 3.0, 6.0], [5.0, 5.0, 5.0, 5.0]])
    adv, keep = grpo_dt.group_advantages(rewards, delta_r=1.5)
    # group 0: mean 3, unbiased std sqrt(((-2)^2 + (-1)^2 + 0 + 3^2) / 3) = sqrt(14/3)
    std = math.sqrt(14 / 3)
    np.testing.assert_allclose(adv[0], np.array([-2, -1, 0, 3]) / std)
    assert keep[0].tolist() == [True, False, False, True]  # |r - 3| > 1.5
    # group 1: zero spread -> advantage 0, not NaN, and the whole group is dropped
    assert np.all(adv[1] == 0) and np.isfinite(adv).all()
    assert not keep[1].any()


def test_delta_r_zero_keeps_everything_off_the_mean():
    adv, keep = grpo_dt.group_advantages(np.array([[0.0, 1.0, 1.0, 2.0]]), delta_r=0.0)
    assert keep[0].tolist() == [True, False, False, True]
    np.testing.assert_allclose(adv.sum(), 0.0, atol=1e-12)


# ---- active sampling (section 3.2) ------------------------------------------------------------


def test_active_sampling_probs_are_softmax_of_mean_variance():
    var = np.array([[1.0, 3.0], [0.0, 0.0], [2.0, 2.0]])  # mean variances 2, 0, 2
    p = grpo_dt.active_sampling_probs(var)
    e = np.exp([2.0, 0.0, 2.0])
    np.testing.assert_allclose(p, e / e.sum())
    # shift invariance keeps large variances finite
    assert np.isfinite(grpo_dt.active_sampling_probs(var + 1000.0)).all()


# ---- ratios and clipping (Eq. grpo_advantage, Eq. originegrpoadv) -------------------------------


def test_sequence_token_and_geometric_ratios():
    logp_new = torch.tensor([[0.1, 0.2, 0.3], [0.0, 0.5, 9.0]])
    logp_old = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    mask = torch.tensor([[True, True, True], [True, True, False]])  # last step of row 1 after the episode end
    seq = grpo_dt.importance_ratio(logp_new, logp_old, mask, "sequence")
    torch.testing.assert_close(seq, torch.exp(torch.tensor([0.6, 0.5])))
    geo = grpo_dt.importance_ratio(logp_new, logp_old, mask, "geometric")
    torch.testing.assert_close(geo, torch.exp(torch.tensor([0.2, 0.25])))
    tok = grpo_dt.importance_ratio(logp_new, logp_old, mask, "token")
    torch.testing.assert_close(tok, torch.exp(torch.tensor([[0.1, 0.2, 0.3], [0.0, 0.5, 0.0]])))
    # the sequence ratio is the product of the token ratios; the geometric mean is not
    torch.testing.assert_close(seq, (tok * mask + ~mask).prod(-1))
    assert not torch.allclose(geo, seq)


def test_clipped_objective_sequence_level():
    ratio = torch.tensor([1.5, 0.5, 1.1, 0.7])
    adv = torch.tensor([1.0, 1.0, -1.0, -1.0])
    obj, clip_frac = grpo_dt.clipped_objective(ratio, adv, 0.2, None)
    # min(w A, clip(w) A): 1.2, 0.5, -1.1, -0.8
    assert obj.item() == pytest.approx((1.2 + 0.5 - 1.1 - 0.8) / 4)
    assert clip_frac.item() == pytest.approx(0.75)  # 1.5, 0.5 and 0.7 are outside [0.8, 1.2]


def test_clipped_objective_token_level_averages_valid_steps():
    ratio = torch.tensor([[1.5, 1.0, 9.0]])
    mask = torch.tensor([[True, True, False]])
    obj, clip_frac = grpo_dt.clipped_objective(ratio, torch.tensor([2.0]), 0.2, mask)
    assert obj.item() == pytest.approx((1.2 * 2 + 1.0 * 2) / 2)
    assert clip_frac.item() == pytest.approx(0.5)


def test_clipping_stops_the_gradient_outside_the_trust_region():
    logp = torch.tensor([[0.5]], requires_grad=True)  # ratio e^0.5 = 1.65 > 1.2
    ratio = grpo_dt.importance_ratio(logp, torch.zeros(1, 1), torch.ones(1, 1, dtype=torch.bool), "sequence")
    obj, _ = grpo_dt.clipped_objective(ratio, torch.tensor([1.0]), 0.2, None)
    obj.backward()
    assert logp.grad.abs().item() == 0.0
    logp2 = torch.tensor([[0.05]], requires_grad=True)  # inside: gradient = ratio * A
    ratio2 = grpo_dt.importance_ratio(logp2, torch.zeros(1, 1), torch.ones(1, 1, dtype=torch.bool), "sequence")
    grpo_dt.clipped_objective(ratio2, torch.tensor([1.0]), 0.2, None)[0].backward()
    assert logp2.grad.item() == pytest.approx(math.exp(0.05))


def test_hindsight_relabel_gives_the_achieved_return_to_go():
    # g_online 10, rewards 1, 2, 3 then the episode ends: tokens 10, 9, 7, final token 4
    rewards = np.array([1.0, 2.0, 3.0])
    tokens = 10.0 - np.concatenate([[0.0], np.cumsum(rewards)[:-1]])
    scale = 0.1
    window_rtg = torch.tensor(tokens * scale, dtype=torch.float32).view(1, 3, 1, 1)
    relabeled = grpo_dt.hindsight_relabel(window_rtg, np.array([10.0 - rewards.sum()]), scale)
    achieved = np.array([6.0, 5.0, 3.0])  # sum of rewards from each step to the end
    np.testing.assert_allclose(relabeled.view(-1).numpy(), achieved * scale, rtol=1e-6)


def test_discounted_sum():
    r = np.array([[1.0, 1.0, 1.0, 0.0], [2.0, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(grpo_dt.discounted_sum(r, 0.5), [1.75, 2.0])


def test_presets_match_the_papers_table():
    import csv

    with open(os.path.join(ROOT, "tests", "data", "grpo_dt_hyperparameters.csv")) as f:
        rows = {r["dataset"]: r for r in csv.DictReader(f)}
    assert set(rows) == set(grpo_dt.PRESETS)
    names = {"n_batch": "n_batch", "c_offline": "c_offline", "c_online": "c_online", "g_online": "g_online",
             "l_traj": "L_traj", "l_eval": "L_eval", "gamma": "gamma", "clip_eps": "epsilon", "delta_r": "delta_r",
             "learning_rate": "lr_policy", "kappa_init": "kappa_initial"}  # fmt: skip
    for name, preset in grpo_dt.PRESETS.items():
        for ours, theirs in names.items():
            assert float(preset[ours]) == pytest.approx(float(rows[name][theirs])), (name, ours)


def test_preset_is_applied_and_explicit_flags_win():
    args = grpo_dt.resolve(grpo_dt.Args(env_id="door-human-v1", l_eval=7))
    assert (args.n_batch, args.c_online, args.g_online, args.l_traj, args.l_eval) == (512, 1, 3000, 10, 7)
    assert args.delta_r == 0.4 and args.n_full == 5 and args.kappa_init == 0.04


# ---- replay sampling and reset-point groups ----------------------------------------------------


def tiny_model(state_dim, act_dim, seed=0):
    torch.manual_seed(seed)
    cfg = DTConfig(state_dim, act_dim, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=2)
    return DecisionTransformer(cfg).eval()


def test_replay_sampling_is_proportional_to_length():
    replay = [{"length": n, "windows": None} for n in (10, 30, 60)]
    rng = np.random.default_rng(0)
    points = grpo_dt.choose_reset_points(None, replay, 20000, 1, rng, "uniform", "cpu")
    counts = np.bincount([j for j, _ in points], minlength=3) / len(points)
    np.testing.assert_allclose(counts, [0.1, 0.3, 0.6], atol=0.01)
    assert all(0 <= h < replay[j]["length"] for j, h in points)


def collect(model, name="hopper-random-v2", n=2, context=1):
    spec_mean, spec_std = np.zeros(model.cfg.state_dim, np.float32), np.ones(model.cfg.state_dim, np.float32)
    trajs, steps = grpo_dt.collect_full_trajectories(model, name, n, 123, 3600.0, context, spec_mean, spec_std,
                                                     1e-3, "cpu")  # fmt: skip
    return trajs, steps, spec_mean, spec_std


def test_full_trajectories_store_snapshots_rtg_and_context():
    model = tiny_model(11, 3)
    trajs, steps, _, _ = collect(model)
    assert steps == sum(t["length"] for t in trajs)
    for t in trajs:
        T = t["length"]
        assert len(t["snapshots"]) == T and t["windows"]["states"].shape == (T, 1, 11)
        assert t["rtg"][0] == 3600.0  # g_online, then decremented by the rewards received
        np.testing.assert_allclose(t["windows"]["rtg"][:, -1, 0], t["rtg"] * 1e-3, rtol=1e-6)
        np.testing.assert_allclose(t["windows"]["states"][:, -1], t["obs"], rtol=1e-6)


def test_group_members_start_from_the_same_state_and_then_diverge():
    model = tiny_model(11, 3)
    trajs, _, mean, std = collect(model)
    args = grpo_dt.resolve(grpo_dt.Args(env_id="hopper-random-v2", group_size=4, l_traj=3, l_eval=5, c_online=1))
    args.rtg_scale = 1e-3
    points = [(0, 2), (1, 0)]
    envs = BatchEnv("hopper-random-v2", 8)
    rec, steps = grpo_dt.generate_groups(model, envs, points, trajs, args, mean, std, "cpu")
    first_obs = rec["obs"][0]  # [8, obs] the state at the reset point, before any action
    for g, (j, h) in enumerate(points):
        members = first_obs[4 * g : 4 * (g + 1)]
        for m in members:  # bitwise the stored state of the reset point
            np.testing.assert_array_equal(m, trajs[j]["obs"][h])
        rtg0 = rec["rtg"][0][4 * g : 4 * (g + 1)]
        assert np.all(rtg0 == trajs[j]["rtg"][h])  # the RTG token used there
    # sampled actions differ, so the members' next states differ
    assert not np.array_equal(rec["obs"][1][0], rec["obs"][1][1])
    assert rec["discounted"].shape == (8,) and steps > 8
    envs.close()


def test_inconsistent_states_ablation_gives_each_member_its_own_point():
    model = tiny_model(11, 3)
    trajs, _, mean, std = collect(model)
    args = grpo_dt.resolve(grpo_dt.Args(env_id="hopper-random-v2", group_size=2, l_traj=2, l_eval=0,
                                        c_online=1, inconsistent_states=True))  # fmt: skip
    args.rtg_scale = 1e-3
    points = [(0, 0), (1, 0)]
    envs = BatchEnv("hopper-random-v2", 2)
    rec, _ = grpo_dt.generate_groups(model, envs, points, trajs, args, mean, std, "cpu")
    np.testing.assert_array_equal(rec["obs"][0][0], trajs[0]["obs"][0])
    np.testing.assert_array_equal(rec["obs"][0][1], trajs[1]["obs"][0])
    envs.close()


def test_old_log_prob_is_what_the_current_policy_gives_on_the_stored_context():
    """The stored windows reproduce the rollout's log-probs: the ratio starts at exactly 1."""
    model = tiny_model(11, 3)
    trajs, _, mean, std = collect(model)
    args = grpo_dt.resolve(grpo_dt.Args(env_id="hopper-random-v2", group_size=4, l_traj=4, l_eval=2, c_online=1))
    args.rtg_scale = 1e-3
    envs = BatchEnv("hopper-random-v2", 8)
    rec, _ = grpo_dt.generate_groups(model, envs, [(0, 0), (1, 1)], trajs, args, mean, std, "cpu")
    entries = grpo_dt.records_to_entries(rec, "cpu")
    with torch.no_grad():
        logp, _, _ = grpo_dt.step_log_probs(model, entries)
    m = entries["step_mask"]
    torch.testing.assert_close(logp[m], entries["old_logp"][m], rtol=1e-4, atol=1e-4)
    ratio = grpo_dt.importance_ratio(logp, entries["old_logp"], m, "sequence")
    torch.testing.assert_close(ratio, torch.ones_like(ratio), rtol=1e-3, atol=1e-3)
    envs.close()


def test_groups_that_all_finish_early_are_padded_to_l_traj():
    """Every member can fall before L_traj steps; the entries still share the buffer's length."""
    model = tiny_model(11, 3)
    trajs, _, mean, std = collect(model)
    args = grpo_dt.resolve(grpo_dt.Args(env_id="hopper-random-v2", group_size=2, l_traj=400, l_eval=0, c_online=1))
    args.rtg_scale = 1e-3
    envs = BatchEnv("hopper-random-v2", 2)
    rec, _ = grpo_dt.generate_groups(model, envs, [(0, 0)], trajs, args, mean, std, "cpu")
    envs.close()
    assert len(rec["windows"]) < 400  # a random policy falls long before 400 steps
    entries = grpo_dt.records_to_entries(rec, "cpu", length=400)
    assert entries["w_states"].shape[:3] == (2, 400, 1) and entries["old_logp"].shape == (2, 400)
    assert not entries["step_mask"][:, len(rec["windows"]) :].any()
    buf = grpo_dt.append_fifo(None, entries, 8)
    buf = grpo_dt.append_fifo(buf, entries, 8)  # entries of another length would fail here
    assert buf["step_mask"].shape == (4, 400)


def test_fifo_keeps_the_newest():
    buf = grpo_dt.append_fifo(None, {"a": torch.arange(3)}, 4)
    buf = grpo_dt.append_fifo(buf, {"a": torch.arange(3, 6)}, 4)
    assert buf["a"].tolist() == [2, 3, 4, 5]


# ---- end to end: runs, learns nothing silly, resumes with the same numbers ------------------------


SMALL = ["--env-id", "hopper-random-v2", "--n-traj-sample", "2", "--n-reset-points", "2", "--group-size", "4",
         "--l-traj", "3", "--l-eval", "10", "--n-batch", "8", "--n-updates", "2", "--eval-episodes", "2",
         "--delta-r", "0.0", "--no-cuda"]  # fmt: skip


def run_grpo(extra, run_dir):
    cmd = [sys.executable, os.path.join(ROOT, "grpo_dt.py"), *SMALL, "--run-dir", str(run_dir), *extra]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [json.loads(r) for r in f], out.stdout


def test_end_to_end_and_resume_gives_the_same_numbers(tiny_checkpoint, tmp_path):
    full, stdout = run_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "3"], tmp_path / "full")
    assert [r["iteration"] for r in full] == [0, 1, 2, 3]
    assert all(r["env_steps"] > 0 for r in full[1:]) and full[3]["env_steps"] > full[1]["env_steps"]
    assert "train/ratio_mean" in full[3] and math.isfinite(full[3]["train/kl"])
    assert "iter 3/3" in stdout
    with open(tmp_path / "full" / "config.json") as f:  # the resolved configuration is logged
        config = json.load(f)
    assert config["l_traj"] == 3 and config["rtg_scale"] == 1e-3 and config["clip_eps"] == 0.2
    # interrupted after 2 iterations (checkpoint every iteration), then resumed to 3
    run_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "2", "--save-every", "1"], tmp_path / "part")
    resumed, _ = run_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "3", "--resume"], tmp_path / "part")
    assert [r["iteration"] for r in resumed] == [0, 1, 2, 3]
    # Rollouts continue exactly; the weights agree to float rounding only, because MKL's matmul
    # results depend on memory alignment, which differs between the two processes.
    for a, b in zip(full, resumed):
        assert a["env_steps"] == b["env_steps"]
        assert a.get("rollout/full_return") == b.get("rollout/full_return")
        assert a["eval/normalized_score"] == pytest.approx(b["eval/normalized_score"], rel=1e-5)


@pytest.mark.parametrize(
    "flags",
    [["--ratio", "token"], ["--ratio", "geometric", "--reset-sampling", "uniform"], ["--inconsistent-states"],
     ["--hindsight-relabel"], ["--full-trajectory"]],
)  # fmt: skip
def test_ablations_run(tiny_checkpoint, tmp_path, flags):
    rows, _ = run_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "1", *flags], tmp_path / "abl")
    assert rows[-1]["iteration"] == 1 and rows[-1]["sub/env_steps"] > 0


def test_kl_term_is_zero_against_itself_and_grows_with_the_change():
    """The KL(pi || pi_ref) term of the update, on stored sub-trajectories, as grpo_dt computes it."""
    model = tiny_model(11, 3)
    trajs, _, mean, std = collect(model)
    args = grpo_dt.resolve(grpo_dt.Args(env_id="hopper-random-v2", group_size=2, l_traj=3, l_eval=0, c_online=1))
    args.rtg_scale = 1e-3
    envs = BatchEnv("hopper-random-v2", 2)
    rec, _ = grpo_dt.generate_groups(model, envs, [(0, 0)], trajs, args, mean, std, "cpu")
    envs.close()
    batch = grpo_dt.records_to_entries(rec, "cpu")
    m = batch["step_mask"].float()
    ref = tiny_model(11, 3)  # same seed: the same weights
    _, mu, log_std = grpo_dt.step_log_probs(model, batch)
    _, mu_ref, log_std_ref = grpo_dt.step_log_probs(ref, batch)
    kl = (grpo_dt.tanh_gaussian_kl(mu, log_std, mu_ref, log_std_ref) * m).sum() / m.sum()
    assert kl.item() == pytest.approx(0.0, abs=1e-10)
    small, large = [], []
    for scale, out in ((0.01, small), (0.1, large)):
        moved = tiny_model(11, 3)
        with torch.no_grad():
            moved.action_head.bias += scale
        _, mu2, ls2 = grpo_dt.step_log_probs(moved, batch)
        out.append(((grpo_dt.tanh_gaussian_kl(mu2, ls2, mu_ref, log_std_ref) * m).sum() / m.sum()).item())
    assert 0 < small[0] < large[0]


def test_hindsight_ablation_rolls_each_sub_trajectory_to_the_episode_end(tiny_checkpoint, tmp_path):
    """With relabeling, the achieved return-to-go needs the rest of the episode: more env steps, same start."""
    base, _ = run_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "1"], tmp_path / "base")
    relabel, _ = run_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "1", "--hindsight-relabel"],
                          tmp_path / "relabel")  # fmt: skip
    assert relabel[1]["rollout/full_return"] == base[1]["rollout/full_return"]  # the same full rollout
    assert relabel[1]["sub/env_steps"] > base[1]["sub/env_steps"]
    # the scored reward still covers only L_traj + L_eval steps
    assert relabel[1]["sub/reward_mean"] == pytest.approx(base[1]["sub/reward_mean"])
