"""PPO-DT's pieces (ppo_dt.py) with values that can fail, and an end-to-end run killed and resumed."""

import copy
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
import torch_optimizer
from helpers import HOPPER, ROOT, TINY, metrics_rows, ok, run_script, saturated_model, script_env

import ppo_dt
from common.model import DecisionTransformer, DTConfig

torch.set_num_threads(1)  # tiny models: on a shared 2-core CPU extra threads only contend


# ---- GAE (Eq. gae) ------------------------------------------------------------------------------


def test_gae_hand_computed_terminated_does_not_bootstrap():
    r, v = np.array([1.0, 2.0, 3.0]), np.array([0.5, 1.0, 1.5])
    g, lam = 0.9, 0.5
    adv, target = ppo_dt.compute_gae(r, v, next_value=100.0, terminated=True, gamma=g, lam=lam)
    # deltas: 1 + .9*1 - .5 = 1.4;  2 + .9*1.5 - 1 = 2.35;  3 + .9*0 - 1.5 = 1.5 (V = 0 after the terminal)
    a2 = 1.5
    a1 = 2.35 + g * lam * a2  # 3.025
    a0 = 1.4 + g * lam * a1  # 2.76125
    np.testing.assert_allclose(adv, [a0, a1, a2])
    np.testing.assert_allclose(target, adv + v)  # value target = A + V


def test_gae_hand_computed_truncated_bootstraps_from_the_next_value():
    r, v = np.array([1.0, 2.0, 3.0]), np.array([0.5, 1.0, 1.5])
    g, lam = 0.9, 0.5
    adv, target = ppo_dt.compute_gae(r, v, next_value=10.0, terminated=False, gamma=g, lam=lam)
    a2 = 3 + g * 10.0 - 1.5  # 10.5: the time limit cut the episode, V(s_T) = 10 stands in for the rest
    a1 = 2.35 + g * lam * a2
    a0 = 1.4 + g * lam * a1
    np.testing.assert_allclose(adv, [a0, a1, a2])
    np.testing.assert_allclose(target, [a0 + 0.5, a1 + 1.0, a2 + 1.5])


def test_gae_lambda_one_is_the_discounted_return_minus_v():
    r, v = np.array([1.0, 1.0, 1.0, 1.0]), np.array([0.3, -0.2, 0.7, 0.1])
    adv, target = ppo_dt.compute_gae(r, v, 0.0, True, gamma=0.5, lam=1.0)
    returns = np.array([1 + 0.5 + 0.25 + 0.125, 1 + 0.5 + 0.25, 1.5, 1.0])
    np.testing.assert_allclose(target, returns)
    np.testing.assert_allclose(adv, returns - v)


def test_replay_gae_uses_each_trajectorys_final_observation():
    def traj(obs0, rewards, terminated):
        T = len(rewards)
        obs = np.arange(T, dtype=np.float64)[:, None] + obs0  # V(s) = s[0] below
        return {"obs": obs, "final_obs": np.array([obs0 + T]), "rewards": np.asarray(rewards, float),
                "terminated": terminated, "length": T}  # fmt: skip

    replay = [traj(0.0, [1.0, 1.0], True), traj(5.0, [0.0, 2.0, 1.0], False)]
    ppo_dt.replay_gae(replay, lambda o: o[:, 0].astype(np.float64), gamma=0.9, lam=0.8)
    for tr, next_v in zip(replay, [2.0, 8.0]):
        exp_adv, exp_t = ppo_dt.compute_gae(tr["rewards"], tr["obs"][:, 0], next_v, tr["terminated"], 0.9, 0.8)
        np.testing.assert_allclose(tr["advantages"], exp_adv)
        np.testing.assert_allclose(tr["targets"], exp_t)
        np.testing.assert_allclose(tr["values"], tr["obs"][:, 0])
    # the truncated trajectory's last advantage bootstraps from V(final_obs) = 8
    assert replay[1]["advantages"][-1] == pytest.approx(1.0 + 0.9 * 8.0 - 7.0)
    assert replay[0]["advantages"][-1] == pytest.approx(1.0 - 1.0)


# ---- advantage normalisation, ratio, clipping, value loss -----------------------------------------


def test_batch_advantage_normalisation_ignores_padding():
    adv = torch.tensor([[1.0, 2.0, 99.0], [3.0, 6.0, -50.0]])
    mask = torch.tensor([[True, True, False], [True, True, False]])
    out = ppo_dt.normalize_advantages(adv, mask)
    valid = torch.tensor([1.0, 2.0, 3.0, 6.0])
    expected = (valid - 3.0) / (valid.std() + 1e-8)  # unbiased std, as torch / CleanRL
    torch.testing.assert_close(out[mask], expected)
    assert out[~mask].abs().sum().item() == 0.0
    assert out[mask].mean().item() == pytest.approx(0.0, abs=1e-6)


def test_token_level_ratio_and_clipping():
    logp_new = torch.tensor([[math.log(1.5), math.log(1.1), 5.0], [math.log(0.5), math.log(0.7), 0.0]])
    logp_old = torch.zeros(2, 3)
    adv = torch.tensor([[1.0, -1.0, 7.0], [1.0, -1.0, 0.0]])
    mask = torch.tensor([[True, True, False], [True, True, True]])
    obj, ratio, clip_frac, approx_kl = ppo_dt.ppo_clip_objective(logp_new, logp_old, adv, mask, 0.2)
    torch.testing.assert_close(ratio, torch.tensor([[1.5, 1.1, 1.0], [0.5, 0.7, 1.0]]))  # padding -> ratio 1
    # per step min(w A, clip(w) A): row 0: 1.2, -1.1; row 1: 0.5, -0.8, 0 -> per-row means, then batch mean
    assert obj.item() == pytest.approx(((1.2 - 1.1) / 2 + (0.5 - 0.8 + 0.0) / 3) / 2)
    assert clip_frac.item() == pytest.approx(3 / 5)  # 1.5, 0.5, 0.7 of the 5 valid steps
    w = torch.tensor([1.5, 1.1, 0.5, 0.7, 1.0])
    assert approx_kl.item() == pytest.approx(((w - 1) - w.log()).mean().item(), rel=1e-5)


def test_clipping_stops_the_gradient_outside_the_trust_region():
    one = torch.ones(1, 1, dtype=torch.bool)
    logp = torch.tensor([[0.5]], requires_grad=True)  # ratio e^0.5 = 1.65 > 1.2 with A > 0: clipped
    ppo_dt.ppo_clip_objective(logp, torch.zeros(1, 1), torch.tensor([[1.0]]), one, 0.2)[0].backward()
    assert logp.grad.abs().item() == 0.0
    logp_neg = torch.tensor([[-0.5]], requires_grad=True)  # ratio 0.61 < 0.8 with A < 0: clipped
    ppo_dt.ppo_clip_objective(logp_neg, torch.zeros(1, 1), torch.tensor([[-1.0]]), one, 0.2)[0].backward()
    assert logp_neg.grad.abs().item() == 0.0
    logp_in = torch.tensor([[0.05]], requires_grad=True)  # inside: d(w A)/d logp = w A
    ppo_dt.ppo_clip_objective(logp_in, torch.zeros(1, 1), torch.tensor([[2.0]]), one, 0.2)[0].backward()
    assert logp_in.grad.item() == pytest.approx(2.0 * math.exp(0.05))
    # the pessimistic side is not clipped: ratio 0.61 with A > 0 keeps its gradient
    logp_low = torch.tensor([[-0.5]], requires_grad=True)
    ppo_dt.ppo_clip_objective(logp_low, torch.zeros(1, 1), torch.tensor([[1.0]]), one, 0.2)[0].backward()
    assert logp_low.grad.item() == pytest.approx(math.exp(-0.5))


def test_value_loss_regresses_the_gae_target():
    r, v = np.array([1.0, 0.0, 2.0]), np.array([0.2, 0.4, 0.1])
    _, target = ppo_dt.compute_gae(r, v, 0.0, True, 0.99, 0.95)
    pred = torch.tensor([[0.0, 1.0, 2.0, 123.0]])
    tgt = torch.tensor([[*target, -7.0]], dtype=torch.float32)
    mask = torch.tensor([[True, True, True, False]])
    loss = ppo_dt.value_loss(pred, tgt, mask)
    assert loss.item() == pytest.approx(float(np.mean((np.array([0.0, 1.0, 2.0]) - target) ** 2)), rel=1e-6)
    # at the target the loss is zero
    assert ppo_dt.value_loss(tgt, tgt, mask).item() == 0.0


def test_state_values_normalise_raw_observations_with_the_fixed_statistics():
    torch.manual_seed(0)
    net = ppo_dt.ValueNetwork(3, 8, layer_norm=False)
    obs = np.array([[1.0, 2.0, 3.0], [-1.0, 0.0, 5.0]])  # float64, as the environments return them
    mean, std = torch.tensor([1.0, 0.0, -1.0]), torch.tensor([2.0, 1.0, 4.0])
    values = ppo_dt.state_values(net, obs, mean, std)
    normalised = torch.tensor([[0.0, 2.0, 1.0], [-1.0, 0.0, 1.5]])  # (obs - mean) / std by hand, exact in float32
    with torch.no_grad():
        assert values.dtype == np.float64 and values.tolist() == net(normalised).double().tolist()
        assert not np.allclose(values, net(torch.as_tensor(obs, dtype=torch.float32)).double().numpy())


def test_explained_variance():
    y = np.array([1.0, 2.0, 3.0, 4.0])
    assert ppo_dt.explained_variance(y, y) == 1.0
    assert ppo_dt.explained_variance(np.full(4, y.mean()), y) == pytest.approx(0.0)


# ---- presets -----------------------------------------------------------------------------------


def test_presets_match_the_papers_table():
    with open(os.path.join(ROOT, "tests", "data", "ppo_dt_hyperparameters.csv")) as f:
        rows = {r["dataset"]: r for r in csv.DictReader(f)}
    assert set(rows) == set(ppo_dt.PRESETS)
    names = {"n_batch": "n_batch", "c_offline": "c_offline", "c_online": "c_online", "g_online": "g_online",
             "k_ppo": "K_ppo", "learning_rate": "lr_policy", "value_learning_rate": "lr_value",
             "kappa_init": "kappa_initial"}  # fmt: skip
    for name, preset in ppo_dt.PRESETS.items():
        assert set(preset) == set(names)
        for ours, theirs in names.items():
            assert float(preset[ours]) == pytest.approx(float(rows[name][theirs])), (name, ours)


def test_preset_is_applied_and_explicit_flags_win():
    args = ppo_dt.resolve(ppo_dt.Args(env_id="door-human-v1", g_online=123.0))
    assert (args.n_batch, args.c_online, args.g_online, args.k_ppo) == (512, 1, 123.0, 16)
    assert (args.learning_rate, args.value_learning_rate, args.kappa_init) == (3e-5, 2e-4, 0.002)
    assert args.replay_size == 64 and args.c_train == 5  # 4 * K_PPO; c_train defaults to c_offline
    assert args.value_hidden == 512 and args.value_layer_norm is True
    mj = ppo_dt.resolve(ppo_dt.Args(env_id="hopper-random-v2", c_train=7, value_layer_norm=True))
    assert (mj.k_ppo, mj.replay_size, mj.c_train, mj.kappa_init, mj.value_hidden) == (8, 32, 7, 0.04, 256)
    assert mj.value_layer_norm is True and (mj.gamma, mj.gae_lambda, mj.clip_eps) == (0.99, 0.95, 0.2)


def test_value_network_shape_and_layer_norm():
    net = ppo_dt.ValueNetwork(11, 32, layer_norm=True)
    assert net(torch.zeros(4, 5, 11)).shape == (4, 5)
    linears = [m for m in net.net if isinstance(m, torch.nn.Linear)]
    assert [lin.out_features for lin in linears] == [32, 32, 1]  # 2 hidden layers
    assert sum(isinstance(m, torch.nn.LayerNorm) for m in net.net) == 2
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in ppo_dt.ValueNetwork(11, 32, False).net)


# ---- rollouts, sub-trajectory sampling, stored windows ---------------------------------------------


def tiny_model(state_dim=11, act_dim=3, seed=0, context=2):
    torch.manual_seed(seed)
    cfg = DTConfig(state_dim, act_dim, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=context)
    return DecisionTransformer(cfg).eval()


def collect(model, n=3, context=2):
    mean, std = np.zeros(11, np.float32), np.ones(11, np.float32)
    torch.manual_seed(1)
    trajs, steps = ppo_dt.rollout_trajectories(model, "hopper-random-v2", n, 123, 3600.0, context, mean, std, 1e-3,
                                               "cpu")  # fmt: skip
    return trajs, steps


def test_rollouts_store_rtg_tokens_flags_and_context():
    trajs, steps = collect(tiny_model())
    assert steps == sum(t["length"] for t in trajs) and len(trajs) == 3
    for t in trajs:
        T = t["length"]
        assert t["windows"]["states"].shape == (T, 2, 11) and t["actions"].shape == (T, 3)
        # no relabeling: the token is g_online minus the rewards received so far
        np.testing.assert_allclose(t["rtg"], 3600.0 - np.concatenate([[0.0], np.cumsum(t["rewards"])[:-1]]))
        np.testing.assert_allclose(t["windows"]["rtg"][:, -1, 0], t["rtg"] * 1e-3, rtol=1e-6)
        np.testing.assert_allclose(t["windows"]["states"][:, -1], t["obs"], rtol=1e-6)
        # the previous step's action is in the window at the next step (context 2)
        np.testing.assert_allclose(t["windows"]["actions"][1:, 0], t["actions"][:-1], rtol=1e-6)
        assert t["terminated"] != t["truncated"] and t["terminated"]  # a random tiny policy falls quickly
        assert t["return"] == pytest.approx(t["rewards"].sum())
        assert not np.array_equal(t["final_obs"], t["obs"][-1])


def test_stored_windows_reproduce_the_rollout_log_probs():
    """The token-level ratio pi/pi_old starts at exactly 1 on the stored windows."""
    model = tiny_model()
    trajs, _ = collect(model)
    for tr in trajs:
        tr["advantages"] = tr["targets"] = np.zeros(tr["length"])
    picks = [(j, 0, min(5, trajs[j]["length"])) for j in range(3)]
    batch = ppo_dt.gather_batch(trajs, picks, 5, "cpu")
    with torch.no_grad():
        logp, _, _ = ppo_dt.step_log_probs(model, batch)
    m = batch["step_mask"]
    torch.testing.assert_close(logp[m], batch["logp"][m], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(batch["obs"][0, 0], torch.as_tensor(trajs[0]["obs"][0], dtype=torch.float32))


def test_sub_trajectory_sampling_is_proportional_to_length_and_contiguous():
    replay = [{"length": n} for n in (10, 30, 60, 3)]
    rng = np.random.default_rng(0)
    picks = ppo_dt.sample_sub_trajectories(replay, 100_000, 5, rng)
    counts = np.bincount([j for j, _, _ in picks], minlength=4) / len(picks)
    np.testing.assert_allclose(counts, np.array([10, 30, 60, 3]) / 103, atol=0.006)
    for j, start, stop in picks:
        T = replay[j]["length"]
        assert 0 <= start and stop <= T and stop - start == min(5, T)
    starts = [s for j, s, _ in picks if j == 0]
    assert set(starts) == set(range(6))  # every valid start of a 10-step trajectory occurs


def test_gather_batch_pads_short_sub_trajectories():
    model = tiny_model()
    trajs, _ = collect(model, n=1)
    tr = trajs[0]
    tr["advantages"], tr["targets"] = np.arange(tr["length"], dtype=float), np.ones(tr["length"])
    L = tr["length"] + 3
    batch = ppo_dt.gather_batch(trajs, [(0, 0, tr["length"])], L, "cpu")
    assert batch["step_mask"].sum().item() == tr["length"] and not batch["step_mask"][0, -1]
    with torch.no_grad():
        logp, _, _ = ppo_dt.step_log_probs(model, batch)
    assert torch.isfinite(logp).all()


# ---- end to end: runs, resumes with the same numbers ---------------------------------------------------


SMALL = [*HOPPER, *TINY["ppo_dt.py"], "--no-cuda"]


def run_ppo(extra, run_dir):
    """(metrics rows, stdout) of a ppo_dt.py run with the tiny flags, which must succeed."""
    cache = os.path.join(os.path.dirname(str(run_dir)), "puredt_cache")
    out = ok(run_script("ppo_dt.py", [*SMALL, "--run-dir", str(run_dir), *extra], script_env(cache)))
    assert "requires_grad=True to a scalar" not in out.stderr  # no torch warning printed every iteration
    return metrics_rows(run_dir), out.stdout


def same(a, b) -> bool:
    """Bitwise equality of checkpoint contents: tensors, arrays, and dicts / lists / scalars of them."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if torch.is_tensor(a):
        return torch.is_tensor(b) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    return a == b


def test_end_to_end_and_a_killed_run_resumed_gives_the_same_numbers(tiny_checkpoint, tmp_path):
    full, stdout = run_ppo(["--pretrained-path", tiny_checkpoint, "--iterations", "3"], tmp_path / "full")
    assert [r["iteration"] for r in full] == [0, 1, 2, 3]
    assert 0 < full[1]["env_steps"] < full[2]["env_steps"] < full[3]["env_steps"]
    last = full[3]
    for key in ("train/ratio_mean", "train/clip_frac", "train/approx_kl", "train/entropy", "train/kappa",
                "train/value_loss", "gae/explained_variance", "rollout/return", "time/updates"):  # fmt: skip
        assert key in last, key
    assert math.isfinite(last["train/value_loss"]) and last["replay/trajectories"] == 6  # 3 x K_PPO, FIFO of 8
    assert "iter 3/3" in stdout and '"c_train": 5' in stdout
    with open(tmp_path / "full" / "config.json") as f:
        config = json.load(f)
    assert (config["k_ppo"], config["replay_size"], config["kappa_init"], config["rtg_scale"]) == (2, 8, 0.04, 1e-3)
    ck = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)
    assert ck["iteration"] == 3 and len(ck["replay"]) == 6 and "value_state" in ck
    # the same run killed (SIGKILL: no clean-up of its own) in iteration 2, once iteration 1's checkpoint is written
    part = tmp_path / "part"
    flags = [*SMALL, "--pretrained-path", tiny_checkpoint, "--run-dir", str(part), "--iterations", "3"]
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "ppo_dt.py"), *flags, "--save-every", "1"], cwd=ROOT,
                            env=script_env(tmp_path / "puredt_cache"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.time() + 300
    while proc.poll() is None and time.time() < deadline and not (part / "checkpoint.pt").exists():
        time.sleep(0.02)
    proc.kill()
    assert proc.wait() == -signal.SIGKILL  # killed in the middle, not finished
    assert torch.load(part / "checkpoint.pt", weights_only=False)["iteration"] < 3
    resumed, stdout = run_ppo(["--pretrained-path", tiny_checkpoint, "--iterations", "3", "--resume"], part)
    assert "resumed from" in stdout and [r["iteration"] for r in resumed] == [0, 1, 2, 3]
    # Bitwise: every logged number but the timings, and everything in the checkpoint
    for a, b in zip(full, resumed):
        assert {k: v for k, v in a.items() if not k.startswith("time/")} == {
            k: v for k, v in b.items() if not k.startswith("time/")
        }
    assert "train/value_loss" in full[3] and "eval/normalized_score" in full[3]  # the numbers compared include these
    resumed_ck = torch.load(part / "checkpoint.pt", weights_only=False)
    assert {"value_state", "value_optimizer", "kappa_optimizer", "replay", "numpy_rng", "torch_rng"} <= ck.keys()
    for c in (ck, resumed_ck):
        del c["args"]["run_dir"], c["args"]["resume"]  # the two runs' own folders, and the flag that resumed one
    assert ck.keys() == resumed_ck.keys() and all(same(ck[k], resumed_ck[k]) for k in ck), [
        k for k in ck if not same(ck[k], resumed_ck.get(k))
    ]


# ---- ratios exactly 1 before an update, bounded ratios, the update step with hand values -----------------


def saturated_batch(env_id, state_dim, act_dim, length, positive=False):
    """Trajectories of a saturated policy through ppo_dt's own rollout and storage path, as a batch."""
    model = saturated_model(state_dim, act_dim, positive=positive)
    mean, std = np.zeros(state_dim, np.float32), np.ones(state_dim, np.float32)
    trajs, _ = ppo_dt.rollout_trajectories(model, env_id, 3, 11, 3600.0, 1, mean, std, 1e-3, "cpu")
    for tr in trajs:
        tr["advantages"], tr["targets"] = np.linspace(-1.0, 1.0, tr["length"]), np.zeros(tr["length"])
    picks = [(j, s, s + length) for j in range(3) for s in (0, 1) if trajs[j]["length"] >= s + length]
    assert len(picks) >= 4
    return model, trajs, ppo_dt.gather_batch(trajs, picks, length, "cpu")


@pytest.fixture(scope="module")
def saturated_cases():
    return {
        "hopper 3 dims x 15 steps": saturated_batch("hopper-random-v2", 11, 3, 15, positive=True),
        "door 28 dims x 10 steps": saturated_batch("door-human-v1", 39, 28, 10),
    }


@pytest.mark.parametrize("case", ["hopper 3 dims x 15 steps", "door 28 dims x 10 steps"])
def test_ratios_are_one_before_any_update_for_a_saturated_policy(saturated_cases, case):
    """Had the pre-tanh sample's own log-prob been stored, these token ratios would be 0 to 1e-22 (measured)."""
    model, _, batch = saturated_cases[case]
    m = batch["step_mask"]
    with torch.no_grad():
        logp, mu, log_std = ppo_dt.step_log_probs(model, batch)
    assert m.all() and 5.8 < mu.abs().min() and mu.abs().max() < 8.2 and torch.allclose(log_std, torch.tensor(-5.0))
    adv = ppo_dt.normalize_advantages(batch["advantages"], m)
    _, ratio, clip_frac, _ = ppo_dt.ppo_clip_objective(logp, batch["logp"], adv, m, 0.2)
    np.testing.assert_allclose(ratio.numpy(), 1.0, atol=1e-5, rtol=0)  # token level, every entry
    log_w = logp - batch["logp"]
    np.testing.assert_allclose(log_w.sum(1).exp().numpy(), 1.0, atol=1e-5, rtol=0)  # sequence
    np.testing.assert_allclose(log_w.mean(1).exp().numpy(), 1.0, atol=1e-5, rtol=0)  # geometric
    assert clip_frac.item() == 0.0


def make_ppo(model, args):
    """The optimizers and value net ppo_dt.py builds."""
    value_net = ppo_dt.ValueNetwork(model.cfg.state_dim, 16, False)
    opt = torch_optimizer.Lamb(model.optim_groups(args.weight_decay), lr=args.learning_rate, eps=1e-8)
    kopt = torch.optim.Adam([model.log_temperature], lr=args.kappa_lr)
    vopt = torch.optim.AdamW(value_net.parameters(), lr=args.value_learning_rate)
    return value_net, opt, kopt, vopt


def run_update(model, ref, batch, args, target_entropy, stale_kappa_grad=None):
    value_net, opt, kopt, vopt = make_ppo(model, args)
    if stale_kappa_grad is not None:
        model.log_temperature.grad = torch.tensor(stale_kappa_grad)
    zero, one = torch.zeros(model.cfg.state_dim), torch.ones(model.cfg.state_dim)
    return ppo_dt.ppo_update_step(model, ref, value_net, opt, kopt, vopt, batch, args, target_entropy, zero, one)


def test_a_token_drifting_100_nats_gives_a_finite_loss_and_gradients(saturated_cases):
    """A saturated policy: exp(100) overflows float32; the bounded log-ratio keeps loss and step finite."""
    model, _, batch = saturated_cases["door 28 dims x 10 steps"]
    model = copy.deepcopy(model)
    batch = dict(batch, logp=batch["logp"] - 100.0)
    logp, _, _ = ppo_dt.step_log_probs(model, batch)
    adv = -torch.ones_like(batch["advantages"])  # A < 0 with w = e^100: the term that was -inf
    obj, ratio, _, approx_kl = ppo_dt.ppo_clip_objective(logp, batch["logp"], adv, batch["step_mask"], 0.2)
    (-obj).backward()
    assert torch.isfinite(obj) and torch.isfinite(ratio).all() and torch.isfinite(approx_kl)
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    args = ppo_dt.resolve(ppo_dt.Args(env_id="door-human-v1"))
    out = run_update(model, copy.deepcopy(model), batch, args, -28.0)
    assert math.isfinite(out["policy_loss"]) and math.isfinite(out["grad_norm"])
    assert all(torch.isfinite(p).all() for p in model.parameters())


def constant_policy(mu: float, log_std: float):
    """A tiny DT whose head ignores its input (hand values for mu, log_std at every step)."""
    model = tiny_model(context=2)
    with torch.no_grad():
        model.action_head.weight.zero_()
        model.action_head.bias[:3] = mu
        model.action_head.bias[3:] = math.atanh((log_std + 5.0) / 3.5 - 1.0)  # inverse of the log_std squash
    return model


def test_update_step_loss_is_minus_surrogate_plus_beta_kl_minus_kappa_h_and_kappa_moves_toward_rho():
    log_std, delta = -2.0, 0.3
    model, ref = constant_policy(0.0, log_std), constant_policy(delta, log_std)
    trajs, _ = collect(model)
    for tr in trajs:
        tr["advantages"], tr["targets"] = np.linspace(-1.0, 2.0, tr["length"]) ** 2, np.zeros(tr["length"])
    batch = ppo_dt.gather_batch(trajs, [(j, 0, min(4, trajs[j]["length"])) for j in range(3)], 4, "cpu")
    m = batch["step_mask"]
    args = ppo_dt.resolve(ppo_dt.Args(env_id="hopper-random-v2"))
    for target_entropy, moves in ((-3.0, "down"), (0.0, "up")):  # H ~ -1.7: above rho = -3, below 0
        policy = copy.deepcopy(model)
        with torch.no_grad():
            policy.log_temperature.fill_(math.log(0.2))
        torch.manual_seed(3)
        out = run_update(policy, ref, batch, args, target_entropy)
        # ratio 1 before the step: the surrogate is the mean normalised advantage over each row's valid steps
        adv = ppo_dt.normalize_advantages(batch["advantages"], m)
        per_row = (adv * m).sum(1) / m.sum(1)
        assert out["surrogate"] == pytest.approx(per_row.mean().item(), abs=1e-6)
        assert out["ratio_mean"] == pytest.approx(1.0, abs=1e-6)
        assert out["kl_ref"] == pytest.approx(3 * delta**2 / (2 * math.exp(2 * log_std)), rel=1e-5)
        assert out["entropy"] == pytest.approx(3 * (log_std + 0.5 * math.log(2 * math.pi * math.e)), abs=0.9)
        expected = -out["surrogate"] + args.kl_beta * out["kl_ref"] - out["kappa"] * out["entropy"]
        assert out["kappa"] == pytest.approx(0.2) and out["policy_loss"] == pytest.approx(expected, rel=1e-6)
        assert (policy.temperature.item() < 0.2) if moves == "down" else (policy.temperature.item() > 0.2)
        assert policy.log_temperature.grad is None


def test_kappa_is_not_in_the_policys_gradient_clip():
    model = tiny_model()
    trajs, _ = collect(model)
    for tr in trajs:
        tr["advantages"], tr["targets"] = np.linspace(-1.0, 1.0, tr["length"]), np.zeros(tr["length"])
    batch = ppo_dt.gather_batch(trajs, [(j, 0, min(4, trajs[j]["length"])) for j in range(3)], 4, "cpu")
    args = ppo_dt.resolve(ppo_dt.Args(env_id="hopper-random-v2"))
    results = []
    for stale in (None, 1e3):
        policy = copy.deepcopy(model)
        torch.manual_seed(0)
        out = run_update(policy, copy.deepcopy(model), batch, args, -3.0, stale)
        results.append((out["grad_norm"], [p.detach().clone() for n, p in policy.named_parameters()]))
    assert results[0][0] == pytest.approx(results[1][0], rel=1e-6)
    assert all(torch.equal(a, b) for a, b in zip(results[0][1], results[1][1]))


def schedule_case(n_updates, ref_update_every, done_before):
    """update_iteration on a tiny replay (GAE from an untrained value net); returns (model before, model, ref, out)."""
    model = tiny_model()
    trajs, _ = collect(model)
    args = ppo_dt.resolve(ppo_dt.Args(env_id="hopper-random-v2", n_batch=3, c_train=4, n_updates=n_updates,
                                      ref_update_every=ref_update_every, learning_rate=1e-2))  # fmt: skip
    before, ref = copy.deepcopy(model), copy.deepcopy(model)
    value_net, opt, kopt, vopt = make_ppo(model, args)
    zero, one = torch.zeros(11), torch.ones(11)
    ppo_dt.replay_gae(trajs, lambda o: ppo_dt.state_values(value_net, o, zero, one), 0.99, 0.95)
    torch.manual_seed(0)
    out = ppo_dt.update_iteration(model, ref, value_net, opt, kopt, vopt, trajs, args, np.random.default_rng(0), -3.0,
                                  zero, one, "cpu", done_before, 1)  # fmt: skip
    return before, model, ref, out


def same_weights(a, b):
    return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_update_schedule_counts_updates_and_refreshes_pi_ref_every_ref_update_every():
    """Algorithm 2 lines 4-6 as the loop runs them: n_updates steps, pi_ref := pi after every ref_update_every-th."""
    before, model, ref, (stats, done) = schedule_case(n_updates=2, ref_update_every=2, done_before=0)
    assert done == 2 and not same_weights(model, before) and same_weights(ref, model)  # refreshed after update 2
    assert set(stats) >= {"train/ratio_mean", "train/value_loss", "train/kl_ref"} and all(
        k[:6] == "train/" for k in stats
    )
    assert stats["train/kl_ref"] > 0  # the mean of the 1st step's KL 0 and the 2nd's, taken after pi moved
    before, model, ref, (_, done) = schedule_case(n_updates=2, ref_update_every=3, done_before=0)
    assert done == 2 and same_weights(ref, before)  # no refresh yet
    before, model, ref, (_, done) = schedule_case(n_updates=2, ref_update_every=2, done_before=1)
    assert done == 3 and not same_weights(ref, before) and not same_weights(ref, model)  # refreshed after update 2


def test_rollout_windows_carry_timesteps_0_to_t_minus_1():
    trajs, _ = collect(tiny_model(context=3), context=3)
    for tr in trajs:
        w = tr["windows"]
        np.testing.assert_array_equal(w["timesteps"][:, -1], np.arange(tr["length"]))
        for t in range(tr["length"]):
            valid = w["mask"][t]
            np.testing.assert_array_equal(w["timesteps"][t][valid], np.arange(t - valid.sum() + 1, t + 1))


# ---- the study's protocol: --protocol-context / --protocol-rtg and --eval-stochastic ---------------------


def test_protocol_flags_change_no_training_value_and_score_the_native_protocol_as_the_native_evaluation(
    tiny_checkpoint, tmp_path
):
    """C and G set to the native c_online (TINY's 2) and g_online (the hopper preset's 7200)."""
    base = ["--pretrained-path", tiny_checkpoint, "--iterations", "2"]
    plain, _ = run_ppo(base, tmp_path / "plain")
    flagged, _ = run_ppo([*base, "--protocol-context", "2", "--protocol-rtg", "7200", "--eval-stochastic"],
                         tmp_path / "flagged")  # fmt: skip
    assert [r["iteration"] for r in flagged] == [0, 1, 2]
    for a, b in zip(plain, flagged):
        shared = [k for k in a if not k.startswith("time/")]
        assert {k: a[k] for k in shared} == {k: b[k] for k in shared}  # bitwise: float equality
        new = set(b) - set(a)
        assert new == {"eval/protocol_score", "eval/protocol_score_std", "eval/protocol_return",
                       "eval/protocol_length", "time/protocol_eval", "eval/stochastic_score",
                       "eval/stochastic_score_std", "eval/stochastic_entropy", "time/stochastic_eval"}  # fmt: skip
        # the same episodes at the same context and target; the returns are summed in another order (~1e-15)
        assert b["eval/protocol_score"] == pytest.approx(b["eval/normalized_score"], rel=1e-12, abs=1e-12)
        assert b["eval/protocol_return"] == pytest.approx(b["eval/return"], rel=1e-12, abs=1e-12)
        assert b["eval/protocol_length"] >= 1 and math.isfinite(b["eval/stochastic_score"])
        assert -3.0 < b["eval/stochastic_entropy"] < 10.0  # -log pi of the sampled actions, 3 dims
    ck_plain, ck_flagged = (
        torch.load(tmp_path / d / "checkpoint.pt", weights_only=False) for d in ("plain", "flagged")
    )
    for key in ("model_state", "ref_model_state", "value_state", "optimizer", "kappa_optimizer", "value_optimizer",
                "numpy_rng", "torch_rng", "replay", "env_steps", "n_policy_updates"):  # fmt: skip
        assert same(ck_plain[key], ck_flagged[key]), key


def test_one_protocol_evaluation_leaves_every_training_rng_and_the_models_mode_as_they_were():
    import random

    from common.envs import get_spec
    from common.evaluation import protocol_evaluations

    model = tiny_model(context=2).train()
    torch.manual_seed(5)
    np.random.seed(5)
    random.seed(5)
    before = (torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate())
    mean, std = np.zeros(11, np.float32), np.ones(11, np.float32)
    out = protocol_evaluations(model, "hopper-random-v2", get_spec("hopper-random-v2").normalized_score, 2, 10_001, 3,
                               mean, std, 1e-3, "cpu", 1, 3600.0, (2, 7200.0))  # fmt: skip
    assert torch.equal(torch.get_rng_state(), before[0]) and np.array_equal(np.random.get_state()[1], before[1])
    assert random.getstate() == before[2] and model.training and all(m.training for m in model.modules())
    assert {"eval/protocol_score", "eval/stochastic_score", "eval/stochastic_entropy"} <= set(out)
    again = protocol_evaluations(model, "hopper-random-v2", get_spec("hopper-random-v2").normalized_score, 2, 10_001,
                                 3, mean, std, 1e-3, "cpu", 1, 3600.0, (2, 7200.0))  # fmt: skip
    assert {k: v for k, v in out.items() if k[:5] != "time/"} == {k: v for k, v in again.items() if k[:5] != "time/"}
