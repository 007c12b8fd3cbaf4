"""GRPO-DT's pieces (grpo_dt.py) with values that can fail, and a resumable end-to-end run."""

import copy
import dataclasses
import json
import math
import os

import numpy as np
import pytest
import torch
import torch_optimizer
from helpers import HOPPER, ROOT, TINY, metrics_rows, ok, run_script, saturated_model, script_env

import grpo_dt
from common.model import DecisionTransformer, DTConfig
from common.state import BatchEnv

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


def make_optimizers(model, args):
    """The optimizers grpo_dt.py builds: LAMB on the policy's groups, Adam on log kappa."""
    opt = torch_optimizer.Lamb(model.optim_groups(args.weight_decay), lr=args.learning_rate, eps=1e-8)
    return opt, torch.optim.Adam([model.log_temperature], lr=args.kappa_lr)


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


def saturated_entries(env_id, state_dim, act_dim, l_traj, context=1, positive=False):
    """Sub-trajectories of a saturated policy through grpo_dt's own rollout and storage path."""
    model = saturated_model(state_dim, act_dim, context=context, positive=positive)
    mean, std = np.zeros(state_dim, np.float32), np.ones(state_dim, np.float32)
    trajs, _ = grpo_dt.collect_full_trajectories(model, env_id, 1, 7, 3600.0, context, mean, std, 1e-3, "cpu")
    args = grpo_dt.resolve(grpo_dt.Args(env_id=env_id, group_size=4, l_traj=l_traj, l_eval=2, c_online=context))
    args.rtg_scale = 1e-3
    envs = BatchEnv(env_id, 8)
    rec, _ = grpo_dt.generate_groups(model, envs, [(0, 0), (0, 1)], trajs, args, mean, std, "cpu")
    envs.close()
    entries = grpo_dt.records_to_entries(rec, "cpu", length=l_traj)
    mismatch = grpo_dt.store_old_log_probs(model, entries)
    return model, entries, mismatch


@pytest.fixture(scope="module")
def saturated_cases():
    return {
        "hopper 3 dims x 15 steps": saturated_entries("hopper-random-v2", 11, 3, 15, positive=True),
        "door 28 dims x 10 steps": saturated_entries("door-human-v1", 39, 28, 10),
    }


@pytest.mark.parametrize("case", ["hopper 3 dims x 15 steps", "door 28 dims x 10 steps"])
@pytest.mark.parametrize("kind", ["sequence", "token", "geometric"])
def test_ratio_is_one_before_any_update_for_a_saturated_policy(saturated_cases, case, kind):
    """The stored log-prob is the update's own, so every ratio is 1 before an update.

    On the old code (log-prob of the pre-tanh sample) these ratios were 1e-31 to 1e-4.
    """
    model, entries, mismatch = saturated_cases[case]
    m = entries["step_mask"]
    _, mu, log_std = grpo_dt.step_log_probs(model, entries)
    # the regime the test is about: saturated means, minimal std, every step of 10-15 valid for some member
    assert 5.8 < mu[m].abs().min() and mu[m].abs().max() < 8.2 and torch.allclose(log_std, torch.tensor(-5.0))
    assert m.all(1).any()
    assert mismatch < 1e-2  # the rollout's forward (other rows, other batch) agrees to rounding (logged as a metric)
    # the update draws random batches from the buffer: every row, in any batch, must give ratio 1
    for idx in (torch.arange(m.shape[0]), torch.tensor([5, 0, 3])):
        batch = {k: v[idx] for k, v in entries.items()}
        with torch.no_grad():
            logp, _, _ = grpo_dt.step_log_probs(model, batch)
        ratio = grpo_dt.importance_ratio(logp, batch["old_logp"], batch["step_mask"], kind)
        assert torch.isfinite(ratio).all()
        np.testing.assert_allclose(ratio.numpy(), 1.0, atol=1e-5, rtol=0)


def test_ratio_kind_bound_and_finite_gradients_with_100_nats_of_drift(saturated_cases):
    """A saturated policy: 28 dims x 10 steps = 280 terms drifting 100 nats; exp(100) overflows float32."""
    model, entries, _ = saturated_cases["door 28 dims x 10 steps"]
    model = copy.deepcopy(model)
    m = entries["step_mask"]
    batch = {k: v.clone() for k, v in entries.items()}
    batch["old_logp"] = batch["old_logp"] - 100.0 / m.sum(1, keepdim=True) * m  # log w = +100 nats per entry
    batch["advantage"] = torch.tensor([-1.0, 1.0] * 4)  # A < 0 is the case whose loss was -inf
    for kind in ("sequence", "token", "geometric"):
        logp, _, _ = grpo_dt.step_log_probs(model, batch)
        ratio = grpo_dt.importance_ratio(logp, batch["old_logp"], m, kind)
        assert torch.isfinite(ratio).all() and ratio.max() <= math.exp(grpo_dt.LOG_RATIO_BOUND) * (1 + 1e-6)
        surrogate, _ = grpo_dt.clipped_objective(ratio, batch["advantage"], 0.2, m)
        model.zero_grad()
        (-surrogate).backward()
        assert torch.isfinite(surrogate)
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    # and the whole update step: finite loss, finite parameters afterwards
    args = grpo_dt.resolve(grpo_dt.Args(env_id="door-human-v1"))
    opt, kopt = make_optimizers(model, args)
    out = grpo_dt.grpo_update_step(model, copy.deepcopy(model), opt, kopt, batch, args, -28.0)
    assert math.isfinite(out["loss"]) and math.isfinite(out["grad_norm"])
    assert all(torch.isfinite(p).all() for p in model.parameters())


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
    grpo_dt.store_old_log_probs(model, entries)
    assert entries["w_states"].shape[:3] == (2, 400, 1) and entries["old_logp"].shape == (2, 400)
    assert torch.isfinite(entries["old_logp"]).all()
    assert not entries["step_mask"][:, len(rec["windows"]) :].any()
    buf = grpo_dt.append_fifo(None, entries, 8)
    buf = grpo_dt.append_fifo(buf, entries, 8)  # entries of another length would fail here
    assert buf["step_mask"].shape == (4, 400)


def test_fifo_keeps_the_newest():
    buf = grpo_dt.append_fifo(None, {"a": torch.arange(3)}, 4)
    buf = grpo_dt.append_fifo(buf, {"a": torch.arange(3, 6)}, 4)
    assert buf["a"].tolist() == [2, 3, 4, 5]


# ---- end to end: runs, learns nothing silly, resumes with the same numbers ------------------------


SMALL = [*HOPPER, *TINY["grpo_dt.py"], "--no-cuda"]


def run_grpo(extra, run_dir):
    """(metrics rows, stdout, stderr) of a grpo_dt.py run with the tiny flags, which must succeed."""
    cache = os.path.join(os.path.dirname(str(run_dir)), "puredt_cache")
    out = ok(run_script("grpo_dt.py", [*SMALL, "--run-dir", str(run_dir), *extra], script_env(cache)))
    return metrics_rows(run_dir), out.stdout, out.stderr


def test_end_to_end_and_resume_gives_the_same_numbers(tiny_checkpoint, tmp_path):
    full, stdout, stderr = run_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "3"], tmp_path / "full")
    assert [r["iteration"] for r in full] == [0, 1, 2, 3]
    assert all(r["env_steps"] > 0 for r in full[1:]) and full[3]["env_steps"] > full[1]["env_steps"]
    assert "train/ratio_mean" in full[3] and math.isfinite(full[3]["train/kl"])
    assert "iter 3/3" in stdout
    assert "requires_grad=True to a scalar" not in stderr  # no torch warning printed every iteration
    with open(tmp_path / "full" / "config.json") as f:  # the resolved configuration is logged
        config = json.load(f)
    assert config["l_traj"] == 3 and config["rtg_scale"] == 1e-3 and config["clip_eps"] == 0.2
    # interrupted after 2 iterations (checkpoint every iteration), then resumed to 3
    run_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "2", "--save-every", "1"], tmp_path / "part")
    resumed, _, _ = run_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "3", "--resume"], tmp_path / "part")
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
    rows, _, _ = run_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "1", *flags], tmp_path / "abl")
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
    base, _, _ = run_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "1"], tmp_path / "base")
    relabel, _, _ = run_grpo(["--pretrained-path", tiny_checkpoint, "--iterations", "1", "--hindsight-relabel"],
                          tmp_path / "relabel")  # fmt: skip
    assert relabel[1]["rollout/full_return"] == base[1]["rollout/full_return"]  # the same full rollout
    assert relabel[1]["sub/env_steps"] > base[1]["sub/env_steps"]
    # the scored reward still covers only L_traj + L_eval steps
    assert relabel[1]["sub/reward_mean"] == pytest.approx(base[1]["sub/reward_mean"])


# ---- the loop's pieces with hand values --------------------------------------------------------


def test_sub_trajectory_score_is_a_replay_of_l_traj_sampled_and_l_eval_mean_steps():
    """rec["discounted"] = sum_t gamma^t r_t over exactly L_traj stored sampled actions, then L_eval tanh(mu) steps."""
    model = tiny_model(11, 3)
    trajs, _, mean, std = collect(model)
    l_traj, l_eval, gamma, scale = 3, 5, 0.9, 1e-3
    args = grpo_dt.resolve(grpo_dt.Args(env_id="hopper-random-v2", group_size=2, l_traj=l_traj, l_eval=l_eval,
                                        c_online=1, gamma=gamma))  # fmt: skip
    args.rtg_scale = scale
    point = (0, 1)
    envs = BatchEnv("hopper-random-v2", 2)
    rec, env_steps = grpo_dt.generate_groups(model, envs, [point], trajs, args, mean, std, "cpu")
    envs.close()
    hand_steps = 0
    for i in range(2):
        env = BatchEnv("hopper-random-v2", 1)
        obs = env.restore(np.arange(1), [trajs[0]["snapshots"][point[1]]])
        rtg, score, t = float(trajs[0]["rtg"][point[1]]), 0.0, 0
        while env.alive[0] and t < l_traj + l_eval:
            if t < l_traj:
                action = rec["actions"][t][i]  # the sampled action the rollout stored
            else:  # context 1: the window is this state and RTG token alone; the mean action tanh(mu)
                s = torch.as_tensor((obs[0] - mean) / std, dtype=torch.float32).view(1, 1, -1)
                with torch.no_grad():
                    mu, _ = model(s, torch.zeros(1, 1, 3), torch.tensor([[[rtg * scale]]]))
                action = torch.tanh(mu[0, -1]).numpy()
            obs, reward, _, _ = env.step(action[None].astype(np.float32))
            score += gamma**t * float(reward[0])
            rtg -= float(reward[0])
            t += 1
        env.close()
        hand_steps += t
        assert rec["discounted"][i] == pytest.approx(score, rel=1e-6, abs=1e-9)
    assert env_steps == hand_steps and hand_steps > 2 * l_traj  # the L_eval tail was played and counted


def test_stored_windows_carry_timesteps_0_to_t_minus_1():
    """ContextWindow.push_step: the window at step t holds timesteps t-c+1..t; sub-trajectories continue from h."""
    model = tiny_model(11, 3)
    mean, std = np.zeros(11, np.float32), np.ones(11, np.float32)
    c = 3
    trajs, _ = grpo_dt.collect_full_trajectories(model, "hopper-random-v2", 2, 5, 3600.0, c, mean, std, 1e-3, "cpu")
    for tr in trajs:
        T, w = tr["length"], tr["windows"]
        np.testing.assert_array_equal(w["timesteps"][:, -1], np.arange(T))
        for t in range(T):  # the valid (unpadded) slots hold the previous steps' timesteps
            valid = w["mask"][t]
            np.testing.assert_array_equal(w["timesteps"][t][valid], np.arange(t - valid.sum() + 1, t + 1))
    args = grpo_dt.resolve(grpo_dt.Args(env_id="hopper-random-v2", group_size=2, l_traj=3, l_eval=0, c_online=c))
    args.rtg_scale = 1e-3
    envs = BatchEnv("hopper-random-v2", 2)
    h = 2
    rec, _ = grpo_dt.generate_groups(model, envs, [(0, h)], trajs, args, mean, std, "cpu")
    envs.close()
    entries = grpo_dt.records_to_entries(rec, "cpu")
    m = entries["step_mask"]
    ts = entries["w_timesteps"][:, :, -1]  # [n, L]
    expected = (h + torch.arange(ts.shape[1])).expand_as(ts)
    assert torch.equal(ts[m], expected[m])


def constant_policy(mu: float, log_std: float, seed=0):
    """A tiny DT whose head ignores its input: mu and log_std are the same at every step (hand values)."""
    model = tiny_model(11, 3, seed)
    with torch.no_grad():
        model.action_head.weight.zero_()
        model.action_head.bias[:3] = mu
        # invert the squash log_std = -5 + 3.5 (tanh(b) + 1)
        model.action_head.bias[3:] = math.atanh((log_std + 5.0) / 3.5 - 1.0)
    return model


def stored_batch(model, l_traj=3, group=8):
    trajs, _, mean, std = collect(model)
    args = grpo_dt.resolve(grpo_dt.Args(env_id="hopper-random-v2", group_size=group, l_traj=l_traj, l_eval=0,
                                        c_online=1))  # fmt: skip
    args.rtg_scale = 1e-3
    envs = BatchEnv("hopper-random-v2", 2 * group)
    rec, _ = grpo_dt.generate_groups(model, envs, [(0, 0), (1, 0)], trajs, args, mean, std, "cpu")
    envs.close()
    batch = grpo_dt.records_to_entries(rec, "cpu", length=l_traj)
    grpo_dt.store_old_log_probs(model, batch)
    assert batch["step_mask"].all()  # every member stays up for l_traj steps: hand values below need no mask
    return batch


def test_update_step_loss_is_minus_surrogate_plus_beta_kl_minus_kappa_h_and_kappa_moves_toward_rho():
    log_std, delta = -2.0, 0.3
    model, ref = constant_policy(0.0, log_std), constant_policy(delta, log_std)
    batch = stored_batch(model)
    B = batch["step_mask"].shape[0]
    batch["advantage"] = torch.linspace(-1.5, 2.0, B)
    args = grpo_dt.resolve(grpo_dt.Args(env_id="hopper-random-v2", kappa_init=0.2))
    for target_entropy, kappa_moves in ((-3.0, "down"), (0.0, "up")):  # H ~ -1.7: above rho = -3, below 0
        policy = copy.deepcopy(model)
        with torch.no_grad():
            policy.log_temperature.fill_(math.log(0.2))
        opt, kopt = make_optimizers(policy, args)
        torch.manual_seed(3)
        out = grpo_dt.grpo_update_step(policy, ref, opt, kopt, batch, args, target_entropy)
        # ratio 1 before the step: the surrogate is the mean advantage
        assert out["surrogate"] == pytest.approx(batch["advantage"].mean().item(), abs=1e-6)
        # KL of two Gaussians with the same std, means delta apart: 3 dims x delta^2 / (2 sigma^2) per step
        assert out["kl"] == pytest.approx(3 * delta**2 / (2 * math.exp(2 * log_std)), rel=1e-5)
        # H of a narrow tanh-Gaussian at 0: about the Gaussian's 3 (log_std + 0.5 log(2 pi e)) (1-sample MC)
        assert out["entropy"] == pytest.approx(3 * (log_std + 0.5 * math.log(2 * math.pi * math.e)), abs=0.75)
        assert out["kappa"] == pytest.approx(0.2)
        expected = -out["surrogate"] + args.kl_beta * out["kl"] - out["kappa"] * out["entropy"]
        assert out["loss"] == pytest.approx(expected, rel=1e-6)
        kappa_after = policy.temperature.item()
        assert (kappa_after < 0.2) if kappa_moves == "down" else (kappa_after > 0.2)
        assert policy.log_temperature.grad is None  # no stale gradient left for the next step


def test_update_step_uses_the_ratio_kind_it_is_given():
    model = tiny_model(11, 3)
    batch = stored_batch(model)
    d = torch.tensor([0.05, 0.10, 0.15])  # per-step log-ratios: sequence 0.3 (clipped), geometric 0.1, token d
    batch["old_logp"] = batch["old_logp"] - d
    batch["advantage"] = torch.ones(batch["step_mask"].shape[0])
    hand = {"sequence": (math.exp(0.3), 1.0), "geometric": (math.exp(0.1), 0.0),
            "token": (torch.exp(d).mean().item(), 0.0)}  # fmt: skip
    for kind, (ratio_mean, clip_frac) in hand.items():
        args = grpo_dt.resolve(grpo_dt.Args(env_id="hopper-random-v2", ratio=kind))
        policy = copy.deepcopy(model)
        opt, kopt = make_optimizers(policy, args)
        out = grpo_dt.grpo_update_step(policy, copy.deepcopy(model), opt, kopt, batch, args, -3.0)
        assert out["ratio_mean"] == pytest.approx(ratio_mean, rel=1e-5), kind
        assert out["clip_frac"] == pytest.approx(clip_frac), kind


def test_kappa_is_not_in_the_policys_gradient_clip():
    """A gradient left on log kappa must not shrink the policy's clipped gradient (it did in the old loop)."""
    model = tiny_model(11, 3)
    batch = stored_batch(model)
    batch["advantage"] = torch.linspace(-1.0, 1.0, batch["step_mask"].shape[0])
    args = grpo_dt.resolve(grpo_dt.Args(env_id="hopper-random-v2"))
    results = []
    for stale in (None, 1e3):
        policy = copy.deepcopy(model)
        opt, kopt = make_optimizers(policy, args)
        if stale is not None:
            policy.log_temperature.grad = torch.tensor(stale)
        torch.manual_seed(0)
        out = grpo_dt.grpo_update_step(policy, copy.deepcopy(model), opt, kopt, batch, args, -3.0)
        results.append((out["grad_norm"], [p.detach().clone() for p in policy.parameters()]))
    assert results[0][0] == pytest.approx(results[1][0], rel=1e-6)
    assert all(torch.equal(a, b) for a, b in zip(results[0][1], results[1][1]))


def test_dual_clip_bounds_only_negative_advantage_terms_whose_ratio_grew():
    logw = torch.log(torch.tensor([5.0, 5.0, 0.5, 1.1])).requires_grad_(True)
    adv = torch.tensor([-1.0, 1.0, -1.0, -2.0])
    obj, _ = grpo_dt.clipped_objective(logw.exp(), adv, 0.2, None, dual_clip=3.0)
    # min(w A, clip(w) A) then max(., 3 A) where A < 0: -5 -> -3; 1.2; -0.8; -2.2 (inside the bound)
    assert obj.item() == pytest.approx((-3.0 + 1.2 - 0.8 - 2.2) / 4)
    obj.backward()
    assert logw.grad[0].item() == 0.0 and logw.grad[3].item() == pytest.approx(-2.2 / 4)
    plain, _ = grpo_dt.clipped_objective(torch.tensor([5.0]), torch.tensor([-1.0]), 0.2, None)
    assert plain.item() == pytest.approx(-5.0)  # the paper's objective: unbounded below for A < 0


# ---- the full-trajectory ablation (Fig. ablation a) the loop calls in place of lines 3-6 -------------------------


def test_full_trajectory_groups_are_whole_episodes_from_one_start_cut_into_chunks_sharing_the_advantage():
    model = tiny_model(11, 3)
    args = grpo_dt.resolve(grpo_dt.Args(env_id="hopper-random-v2", n_traj_sample=2, group_size=3, l_traj=4,
                                        c_online=1, g_online=3600.0, delta_r=0.0))  # fmt: skip
    args.rtg_scale = 1e-3
    mean, std = np.zeros(11, np.float32), np.ones(11, np.float32)
    iteration = 2
    rewards, entries, steps, n_chunks = grpo_dt.full_trajectory_groups(model, args, iteration, mean, std, "cpu")
    assert rewards.shape == (2, 3)
    # the group starts: the reset states of the ablation's own seeds, one per group, the same for its G members
    probe = BatchEnv("hopper-random-v2", 2)
    starts = probe.reset(args.seed * grpo_dt.ROLLOUT_SEED_STRIDE + grpo_dt.FULL_TRAJECTORY_SEED_OFFSET + 2 * 2)
    probe.close()
    first = entries["w_states"].view(6, n_chunks * 4, 1, 11)[:, 0, -1]  # each member's first window, newest state
    np.testing.assert_array_equal(first.numpy(), np.repeat(starts, 3, axis=0).astype(np.float32))
    # member i owns rows i * n_chunks ...: its valid steps are its whole episode, its reward the episode's return
    mask = entries["step_mask"].view(6, n_chunks * 4)
    lengths = mask.sum(1).numpy()
    assert steps == lengths.sum() and lengths.max() > 4 and n_chunks == -(-lengths.max() // 4)
    assert all(mask[i, : lengths[i]].all() and not mask[i, lengths[i] :].any() for i in range(6))
    assert len(set(rewards.reshape(-1).tolist())) > 1  # sampled actions: the members' episodes differ
    # lines 7-8: every chunk of a member carries that member's advantage
    buffer, stats = grpo_dt.update_sub_buffer(model, None, entries, rewards, n_chunks, iteration, args)
    adv, _ = grpo_dt.group_advantages(rewards, 0.0)
    has_step = mask.view(6 * n_chunks, 4).any(1).numpy()
    expected = np.repeat(adv.reshape(-1), n_chunks)[has_step]
    np.testing.assert_allclose(buffer["advantage"].numpy(), expected.astype(np.float32))
    assert stats["sub/buffer_size"] == has_step.sum() and (buffer["born"] == iteration).all()


# ---- the study's protocol flags: evaluations that draw on no training RNG ---------------------------------------

PROTOCOL = ["eval/protocol_score", "eval/protocol_score_std", "eval/protocol_return", "eval/protocol_length",
            "eval/stochastic_score", "eval/stochastic_score_std", "eval/stochastic_entropy"]  # fmt: skip


def assert_same(a, b, where="checkpoint"):
    """Nested dicts / lists of tensors, arrays and numbers: bitwise equal."""
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    elif dataclasses.is_dataclass(a):  # an environment snapshot
        assert_same(*({f.name: getattr(x, f.name) for f in dataclasses.fields(x)} for x in (a, b)), where)
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b, where


def test_protocol_flags_change_no_logged_value_nor_the_checkpoint(tiny_checkpoint, tmp_path):
    """With --protocol-context/--protocol-rtg and --eval-stochastic every value both runs log (all but time/*) is
    bitwise equal, and so are the final checkpoints: weights, optimisers, buffers, the numpy and torch RNG states.
    At the native context and target the protocol's score is the native one (common/evaluation.py's loop sums the
    rewards in another order: equal to 1e-9)."""
    cache = os.path.join(str(tmp_path), "puredt_cache")
    env = script_env(cache, MKL_CBWR="COMPATIBLE")  # one kernel path: two processes give bitwise-equal runs
    base = [*SMALL, "--pretrained-path", tiny_checkpoint, "--iterations", "2", "--c-online", "2"]
    ok(run_script("grpo_dt.py", [*base, "--run-dir", str(tmp_path / "plain")], env))
    flags = ["--protocol-context", "2", "--protocol-rtg", "7200", "--eval-stochastic"]  # the hopper preset's g_online
    ok(run_script("grpo_dt.py", [*base, *flags, "--run-dir", str(tmp_path / "flagged")], env))
    plain, flagged = metrics_rows(tmp_path / "plain"), metrics_rows(tmp_path / "flagged")
    assert [r["iteration"] for r in flagged] == [0, 1, 2]
    for a, b in zip(plain, flagged):
        assert {k: v for k, v in a.items() if not k.startswith("time/")} == {k: b[k] for k in a if k[:5] != "time/"}
        assert all(k in b and math.isfinite(b[k]) for k in PROTOCOL), sorted(b)
        assert "time/protocol_eval" in b and not any(k in a for k in PROTOCOL)
        assert b["eval/protocol_score"] == pytest.approx(b["eval/normalized_score"], rel=1e-9)
        assert b["eval/protocol_length"] == b["eval/length"]
    ckpts = [torch.load(tmp_path / d / "checkpoint.pt", weights_only=False) for d in ("plain", "flagged")]
    for key in ("model_state", "ref_model_state", "optimizer", "kappa_optimizer", "numpy_rng", "torch_rng",
                "replay", "sub_buffer", "env_steps", "n_policy_updates"):  # fmt: skip
        assert_same(ckpts[0][key], ckpts[1][key], key)


def test_protocol_evaluations_leave_every_rng_and_the_mode_as_they_were():
    """One call: torch's, numpy's and random's global generators and a numpy Generator are where they were, the
    model is back in train mode, the sampled score is a function of (seed, iteration) and the mean-action score
    is grpo_dt's own evaluation's at the same context and target."""
    import random

    from common.envs import get_spec
    from common.evaluation import protocol_evaluations

    model = tiny_model(11, 3).train()
    mean, std, spec = np.zeros(11, np.float32), np.ones(11, np.float32), get_spec("hopper-random-v2")
    rng = np.random.default_rng(5)
    before = (torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate(), rng.bit_generator.state)

    def call(iteration):
        return protocol_evaluations(model, "hopper-random-v2", spec.normalized_score, 3, 10_001, iteration, mean,
                                    std, 1e-3, "cpu", 2, 3600.0, stochastic=(1, 3600.0))  # fmt: skip

    out = call(4)
    assert torch.equal(before[0], torch.get_rng_state()) and (before[1] == np.random.get_state()[1]).all()
    assert before[2] == random.getstate() and before[3] == rng.bit_generator.state
    assert model.training and all(m.training for m in model.modules())
    returns, steps = grpo_dt.evaluate(model, "hopper-random-v2", 3, 3600.0, 2, mean, std, 1e-3, 10_001, "cpu", False)
    assert out["eval/protocol_return"] == pytest.approx(returns.mean(), rel=1e-9)
    assert out["eval/protocol_length"] == steps / 3
    again, other = call(4), call(5)
    assert {k: v for k, v in again.items() if k[:5] != "time/"} == {k: v for k, v in out.items() if k[:5] != "time/"}
    assert other["eval/stochastic_score"] != out["eval/stochastic_score"]  # another iteration, other samples
    assert out["eval/stochastic_entropy"] != other["eval/stochastic_entropy"]
