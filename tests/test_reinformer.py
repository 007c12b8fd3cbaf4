"""The Reinformer backbone (Dragon-Zhuang/Reinformer): token order, causal visibility, the expectile return loss, the
two-pass inference, GRPO-DT on Reinformer rollouts (ratio 1 before an update, the detached return
head), checkpoints that record the backbone, and tiny end-to-end runs of both scripts with resume."""

import json

import numpy as np
import pytest
import torch
from helpers import HOPPER, TINY, isolated_env, metrics_rows
from helpers import run_script as run

import grpo_dt
from common.checkpoint import load_checkpoint, save_checkpoint
from common.model import ContextWindow, DecisionTransformer, DTConfig, Reinformer, build_model
from common.state import BatchEnv
from pretrain_dt import expectile_loss

S, A, K = 11, 3, 4  # hopper's state and action sizes, a context of 4 steps


def reinformer(seed=0, context=K, n_layer=2, weight_std=None):
    """A small Reinformer; ``weight_std`` re-draws every Linear weight and bias so that any dependence shows.

    (Zero biases would hide an RTG's magnitude behind the embedding LayerNorm: LN(w r) = LN(w) for r > 0.)
    """
    torch.manual_seed(seed)
    cfg = DTConfig(S, A, hidden_size=16, n_layer=n_layer, n_head=2, dropout=0.0, max_length=context,
                   backbone="reinformer")  # fmt: skip
    model = build_model(cfg).eval()
    if weight_std is not None:
        with torch.no_grad():
            for module in model.modules():
                if isinstance(module, torch.nn.Linear):
                    module.weight.normal_(0.0, weight_std)
                    module.bias.normal_(0.0, weight_std)
    return model


def window_inputs(B=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, K, S, generator=g), torch.rand(B, K, A, generator=g) * 2 - 1,
            torch.rand(B, K, 1, generator=g) * 3)  # fmt: skip


def perturbed(x, t_slice, value=5.0):
    y = x.clone()
    y[:, t_slice] += value
    return y


# ---- token order (s_t, R_t, a_t) and causal visibility -------------------------------------------


@pytest.mark.parametrize("t", [0, 2, 3])
def test_action_at_t_sees_s_and_r_up_to_t_but_not_a_t(t):
    model = reinformer(weight_std=0.3)
    s, a, r = window_inputs()
    (mu, log_std), _ = model.forward_with_return(s, a, r)
    # a_t and everything later: invisible to the action at t (and to everything before it)
    (mu2, log_std2), _ = model.forward_with_return(s, perturbed(a, slice(t, None)), perturbed(r, slice(t + 1, None)))
    torch.testing.assert_close(mu2[:, : t + 1], mu[:, : t + 1], rtol=0, atol=1e-6)
    torch.testing.assert_close(log_std2[:, : t + 1], log_std[:, : t + 1], rtol=0, atol=1e-6)
    # R_t and s_t: visible (the action is read from the RTG token, which comes after s_t)
    for inputs in ((s, a, perturbed(r, slice(t, t + 1))), (perturbed(s, slice(t, t + 1)), a, r)):
        (mu3, _), _ = model.forward_with_return(*inputs)
        assert (mu3[:, t] - mu[:, t]).abs().max() > 1e-3
    if t > 0:  # a_{t-1} is visible
        (mu4, _), _ = model.forward_with_return(s, perturbed(a, slice(t - 1, t)), r)
        assert (mu4[:, t] - mu[:, t]).abs().max() > 1e-3


@pytest.mark.parametrize("t", [0, 2, 3])
def test_return_head_at_t_sees_s_t_but_not_r_t(t):
    model = reinformer(weight_std=0.3)
    s, a, r = window_inputs()
    _, r_hat = model.forward_with_return(s, a, r)
    assert r_hat.shape == (2, K)
    # R_t (and a_t, and all later tokens) cannot reach R_hat_t: it is read from the state token s_t,
    # the first token of step t. A DT-ordered (R, s, a) model would fail this at every t.
    _, r_hat2 = model.forward_with_return(perturbed(s, slice(t + 1, None)), perturbed(a, slice(t, None)),
                                          perturbed(r, slice(t, None)))  # fmt: skip
    torch.testing.assert_close(r_hat2[:, : t + 1], r_hat[:, : t + 1], rtol=0, atol=1e-6)
    _, r_hat3 = model.forward_with_return(perturbed(s, slice(t, t + 1)), a, r)  # s_t is visible
    assert (r_hat3[:, t] - r_hat[:, t]).abs().max() > 1e-3
    if t > 0:  # R_{t-1} and a_{t-1} are visible
        for inputs in ((s, a, perturbed(r, slice(t - 1, t))), (s, perturbed(a, slice(t - 1, t)), r)):
            _, r_hat4 = model.forward_with_return(*inputs)
            assert (r_hat4[:, t] - r_hat[:, t]).abs().max() > 1e-3


def test_forward_has_the_dt_signature_and_left_padding_is_invisible():
    model = reinformer(weight_std=0.3)
    s, a, r = window_inputs(B=1)
    mu, log_std = model(s, a, r)  # same call and outputs as DecisionTransformer
    assert mu.shape == log_std.shape == (1, K, A)
    # a window whose first two steps are padding gives, at the real steps, what the 2-step window gives
    mask = torch.tensor([[False, False, True, True]])
    junk = perturbed(s, slice(0, 2), 100.0), perturbed(a, slice(0, 2), 100.0), perturbed(r, slice(0, 2), 100.0)
    (mu_p, _), r_hat_p = model.forward_with_return(*junk, mask=mask)
    (mu_s, _), r_hat_s = model.forward_with_return(s[:, 2:], a[:, 2:], r[:, 2:])
    torch.testing.assert_close(mu_p[:, 2:], mu_s, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(r_hat_p[:, 2:], r_hat_s, rtol=1e-5, atol=1e-5)


# ---- the expectile return loss (Reinformer trainer.py) --------------------------------------------


def test_expectile_loss_by_hand():
    r_hat = torch.tensor([[1.0, 2.0, 6.0, 50.0]])
    rtg = torch.tensor([[2.0, 2.0, 4.0, -70.0]])
    mask = torch.tensor([[True, True, True, False]])  # the padded step counts for nothing
    # norm = mean |RTG| over real steps = 8/3; u = (RTG - R_hat) / norm = [3/8, 0, -6/8]
    # weights |tau - 1(u < 0)| with tau 0.9: [0.9, 0.9, 0.1]
    expected = (0.9 * (3 / 8) ** 2 + 0.9 * 0.0 + 0.1 * (6 / 8) ** 2) / 3
    assert expectile_loss(r_hat, rtg, mask, 0.9).item() == pytest.approx(expected, rel=1e-6)
    # tau = 0.5 is half the (normalised) mean squared error
    mse = ((3 / 8) ** 2 + (6 / 8) ** 2) / 3
    assert expectile_loss(r_hat, rtg, mask, 0.5).item() == pytest.approx(0.5 * mse, rel=1e-6)


def test_expectile_loss_minimiser_is_the_upper_expectile():
    # targets 0 and 1 in equal number: tau (1 - c) = (1 - tau) c, so the best constant is c = tau
    rtg = torch.tensor([[0.0, 1.0, 0.0, 1.0]])
    mask = torch.ones(1, 4, dtype=torch.bool)
    grid = torch.linspace(0.0, 1.0, 1001)
    losses = torch.stack([expectile_loss(torch.full((1, 4), float(c)), rtg, mask, 0.99) for c in grid])
    assert grid[losses.argmin()].item() == pytest.approx(0.99, abs=1e-3)
    r_hat = torch.zeros(1, 4, requires_grad=True)  # an under-prediction is pushed up, hard
    expectile_loss(r_hat, rtg, mask, 0.99).backward()
    assert (r_hat.grad[0, [1, 3]] < 0).all()


# ---- two-pass inference ---------------------------------------------------------------------------


def test_two_pass_inference_equals_a_direct_forward_with_r_hat_in_place():
    model = reinformer(weight_std=0.3)
    n = 3
    g = torch.Generator().manual_seed(3)
    window = ContextWindow(n, K, S, A)
    window.start(np.arange(n), torch.randn(n, S, generator=g).numpy(), np.full(n, 7.2))  # 7.2: a user RTG
    r_hats = []
    for step in range(5):
        before = window.get_rows(np.arange(n))  # numpy copies
        action, logp, mu, log_std = window.act(model, deterministic=False, generator=g)
        after = window.get_rows(np.arange(n))
        # the first pass wrote R_hat_t into the newest slot, and only there
        r_hat = model.predict_return(*(torch.as_tensor(before[k]) for k in ("states", "actions", "rtg")),
                                     None, torch.as_tensor(before["mask"]))[:, -1]  # fmt: skip
        np.testing.assert_allclose(after["rtg"][:, -1, 0], r_hat.detach().numpy(), rtol=1e-6)
        np.testing.assert_array_equal(after["rtg"][:, :-1], before["rtg"][:, :-1])
        assert not np.allclose(after["rtg"][:, -1, 0], 7.2)
        # the second pass equals one direct forward on the window with R_hat in place
        m = torch.as_tensor(after["mask"])
        mu_d, log_std_d = model(*(torch.as_tensor(after[k]) for k in ("states", "actions", "rtg")), None,
                                None if bool(m.all()) else m)  # fmt: skip
        torch.testing.assert_close(mu, mu_d[:, -1], rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(log_std, log_std_d[:, -1], rtol=1e-6, atol=1e-6)
        r_hats.append(r_hat.detach())
        window.push_action(np.arange(n), action.numpy())
        window.push_step(np.arange(n), torch.randn(n, S, generator=g).numpy(), np.full(n, -99.0))
    # the context keeps the R_hat values the policy saw at the earlier steps (Reinformer eval.py)
    np.testing.assert_allclose(window.rtg[:, -2, 0].numpy(), r_hats[-1].numpy(), rtol=1e-6)
    np.testing.assert_allclose(window.rtg[:, -4, 0].numpy(), r_hats[-3].numpy(), rtol=1e-6)


def test_act_on_a_subset_of_rows_writes_r_hat_only_there():
    model = reinformer(weight_std=0.3)
    window = ContextWindow(3, K, S, A)
    window.start(np.arange(3), np.random.default_rng(0).standard_normal((3, S)), np.full(3, 7.2))
    window.act(model, deterministic=True, rows=np.array([0, 2]))
    assert window.rtg[1, -1, 0].item() == pytest.approx(7.2)
    assert window.rtg[0, -1, 0].item() != pytest.approx(7.2) and window.rtg[2, -1, 0].item() != pytest.approx(7.2)


def test_the_dt_window_keeps_the_users_rtg():
    torch.manual_seed(0)
    dt = DecisionTransformer(DTConfig(S, A, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=K))
    window = ContextWindow(2, K, S, A)
    window.start(np.arange(2), np.zeros((2, S)), np.full(2, 7.2))
    window.act(dt.eval(), deterministic=True)
    np.testing.assert_allclose(window.rtg[:, -1, 0].numpy(), 7.2)


# ---- GRPO-DT on Reinformer rollouts ---------------------------------------------------------------


def unsaturated(model):
    """Shrink the action head so tanh(x) does not round to +-1 in float32 (a saturated sample's stored
    log-prob and the log-prob recomputed from the stored action differ for any backbone)."""
    with torch.no_grad():
        model.action_head.weight.normal_(0.0, 0.05)
        model.action_head.bias.zero_()
    return model


def grpo_rollouts(model, context=3, l_traj=4, seed=123):
    mean, std = np.zeros(S, np.float32), np.ones(S, np.float32)
    trajs, _ = grpo_dt.collect_full_trajectories(model, "hopper-random-v2", 2, seed, 3600.0, context, mean, std, 1e-3,
                                                 "cpu")  # fmt: skip
    args = grpo_dt.resolve(grpo_dt.Args(env_id="hopper-random-v2", group_size=4, l_traj=l_traj, l_eval=2,
                                        c_online=context))  # fmt: skip
    args.rtg_scale = 1e-3
    points = [(0, min(3, trajs[0]["length"] - 1)), (1, min(1, trajs[1]["length"] - 1))]
    envs = BatchEnv("hopper-random-v2", 8)
    rec, _ = grpo_dt.generate_groups(model, envs, points, trajs, args, mean, std, "cpu")
    envs.close()
    return trajs, points, rec


def test_stored_contexts_hold_the_predicted_returns():
    """The windows grpo_dt stores carry R_hat in the RTG slots, not g_online minus the rewards."""
    model = reinformer(context=3, weight_std=0.3)
    trajs, points, rec = grpo_rollouts(model)
    for tr in trajs:
        w = {k: torch.as_tensor(v) for k, v in tr["windows"].items()}
        r_hat = model.predict_return(w["states"], w["actions"], w["rtg"], None, w["mask"])[:, -1].detach()
        # equal up to float32 rounding: the rollout predicted these in batches of another shape, and a CPU's SIMD
        # kernels round a product by its shape (1.3e-6 apart on an AVX-512 EPYC, for values of order 1); the
        # alternative below, g_online less the rewards, is 2.7 or more away (measured)
        np.testing.assert_allclose(tr["windows"]["rtg"][:, -1, 0], r_hat.numpy(), rtol=1e-5, atol=1e-5)
        assert not np.allclose(tr["windows"]["rtg"][:, -1, 0], tr["rtg"] * 1e-3)
    # members of a group start from the reset point's context, its stored R_hat values included
    first = rec["windows"][0]
    for g, (j, h) in enumerate(points):
        stored = trajs[j]["windows"]["rtg"][h]
        for member in range(4 * g, 4 * g + 4):
            np.testing.assert_allclose(first["rtg"][member], stored, rtol=1e-5, atol=1e-6)
            np.testing.assert_array_equal(first["states"][member], trajs[j]["windows"]["states"][h])


@pytest.mark.parametrize("return_grad", [False, True])
def test_ratio_is_one_before_an_update_on_reinformer_rollouts(return_grad):
    model = unsaturated(reinformer(context=3, weight_std=0.3))
    _, _, rec = grpo_rollouts(model)
    entries = grpo_dt.records_to_entries(rec, "cpu")
    grpo_dt.store_old_log_probs(model, entries)  # pi_old, as the loop stores it after each generation
    with torch.no_grad():
        logp, _, _ = grpo_dt.step_log_probs(model, entries, return_grad)
    m = entries["step_mask"]
    assert m.sum() > 8
    torch.testing.assert_close(logp[m], entries["old_logp"][m], rtol=1e-4, atol=1e-4)
    ratio = grpo_dt.importance_ratio(logp, entries["old_logp"], m, "sequence")
    torch.testing.assert_close(ratio, torch.ones_like(ratio), rtol=1e-3, atol=1e-3)


def test_rl_gradient_reaches_the_return_head_only_when_asked():
    model = reinformer(context=3, weight_std=0.3)
    _, _, rec = grpo_rollouts(model)
    entries = grpo_dt.records_to_entries(rec, "cpu")
    grads = {}
    for return_grad in (False, True):
        model.zero_grad(set_to_none=True)
        logp, _, _ = grpo_dt.step_log_probs(model, entries, return_grad)
        (logp * entries["step_mask"]).sum().backward()
        grads[return_grad] = model.return_head.weight.grad
        assert model.action_head.weight.grad.abs().sum() > 0  # the action path trains either way
    assert grads[False] is None  # default: R_hat is data (stored), the return head gets nothing
    assert grads[True].abs().sum() > 0


# ---- checkpoints and loaders ---------------------------------------------------------------------


def save_tiny(path, model):
    save_checkpoint(str(path), model, state_mean=np.zeros(S, np.float32), state_std=np.ones(S, np.float32),
                    rtg_scale=1e-3, eval_rtg=3600, eval_context=1, dataset="hopper-random-v2",
                    dataset_source="test", finished=True)  # fmt: skip


def test_checkpoint_records_the_backbone_and_rebuilds_it(tmp_path):
    model = reinformer(context=3, weight_std=0.3)
    save_tiny(tmp_path / "rf.pt", model)
    loaded, ckpt = load_checkpoint(str(tmp_path / "rf.pt"))
    assert ckpt["model_config"]["backbone"] == "reinformer" and isinstance(loaded, Reinformer)
    s, a, r = window_inputs()
    s, a, r = s[:, :3], a[:, :3], r[:, :3]
    (mu, _), r_hat = model.forward_with_return(s, a, r)
    (mu_l, _), r_hat_l = loaded.eval().forward_with_return(s, a, r)
    torch.testing.assert_close(mu_l, mu)
    torch.testing.assert_close(r_hat_l, r_hat)
    # a checkpoint written before the field existed is a DT
    old = torch.load(tmp_path / "rf.pt", weights_only=False)
    dt = DecisionTransformer(DTConfig(S, A, hidden_size=16, n_layer=1, n_head=1, max_length=3))
    old["model_config"] = {k: v for k, v in dt.cfg.__dict__.items() if k != "backbone"}
    old["model_state"] = dt.state_dict()
    torch.save(old, tmp_path / "old.pt")
    assert type(load_checkpoint(str(tmp_path / "old.pt"))[0]) is DecisionTransformer
    with pytest.raises(ValueError, match="backbone must be one of"):
        build_model(DTConfig(S, A, backbone="gpt"))


@pytest.fixture
def cache(tmp_path):
    """The scripts' environment variables, every data folder under tmp_path."""
    return isolated_env(tmp_path)


def one_error_line(out):
    errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    return out.returncode != 0 and len(errors) == 1 and "Traceback" not in out.stderr, out.stderr[-2000:]


@pytest.mark.parametrize(
    "script, extra",
    [("ppo_dt.py", []), ("q_grpo_dt.py", ["--generated-steps", "600"]), ("grpo_dt.py", []),
     ("odt_td3.py", ["--mode", "odt", "--generated-steps", "600"]),  # it loads the data before the checkpoint
     ("grpo_dt.py", ["--backbone", "reinformer", "--hindsight-relabel"])],
)  # fmt: skip
def test_scripts_that_cannot_finetune_it_refuse_in_one_line(script, extra, tmp_path, cache):
    save_tiny(tmp_path / "rf.pt", reinformer(context=3))
    out = run(script, ["--env-id", "hopper-random-v2", "--pretrained-path", str(tmp_path / "rf.pt"), "--no-cuda",
                       "--run-dir", str(tmp_path / "run"), *extra], cache)  # fmt: skip
    ok, stderr = one_error_line(out)
    assert ok, stderr
    # grpo_dt without --backbone reinformer, and the others, name the backbone they found
    assert "reinformer" in out.stderr


def test_grpo_dt_refuses_a_dt_checkpoint_for_reinformer(tiny_checkpoint, tmp_path, cache):
    out = run("grpo_dt.py", ["--env-id", "hopper-random-v2", "--pretrained-path", tiny_checkpoint, "--no-cuda",
                             "--backbone", "reinformer", "--run-dir", str(tmp_path / "run")], cache)  # fmt: skip
    ok, stderr = one_error_line(out)
    assert ok and "holds a dt model, not --backbone reinformer" in out.stderr, stderr


# ---- end to end: pretrain_dt.py and grpo_dt.py with --backbone reinformer, and resume ----------------


TINY_PRE = [
    "--env-id",
    "hopper-random-v2",
    "--backbone",
    "reinformer",
    "--hidden-size",
    "16",
    "--n-layer",
    "1",
    "--n-head",
    "1",
    "--batch-size",
    "8",
    "--generated-steps",
    "600",
    "--eval-every",
    "10",
    "--eval-episodes",
    "2",
    "--log-every",
    "5",
    "--warmup-steps",
    "5",
    "--save-every",
    "10",
    "--no-cuda",
]
TINY_GRPO = [*HOPPER, "--backbone", "reinformer", *TINY["grpo_dt.py"], "--no-cuda"]


def test_end_to_end_pretraining_finetuning_and_resume(tmp_path, cache):
    # pretraining: Reinformer's K and tau by default, the expectile loss logged, resumable
    out = run("pretrain_dt.py", [*TINY_PRE, "--num-updates", "20", "--run-dir", str(tmp_path / "pre")], cache)
    assert out.returncode == 0, out.stderr[-3000:]
    model, ckpt = load_checkpoint(str(tmp_path / "pre" / "checkpoint.pt"))
    assert isinstance(model, Reinformer) and ckpt["args"]["context"] == 5 and ckpt["args"]["expectile"] == 0.99
    losses = [r["train/return_loss"] for r in metrics_rows(tmp_path / "pre") if "train/return_loss" in r]
    assert len(losses) == 4 and all(np.isfinite(losses))
    run("pretrain_dt.py", [*TINY_PRE, "--num-updates", "10", "--run-dir", str(tmp_path / "half")], cache)
    resumed = run("pretrain_dt.py", [*TINY_PRE, "--num-updates", "20", "--run-dir", str(tmp_path / "half"), "--resume"],
                  cache)  # fmt: skip
    assert "at update 10" in resumed.stdout, resumed.stderr[-2000:]
    a = torch.load(tmp_path / "pre" / "checkpoint.pt", weights_only=False)["model_state"]
    b = torch.load(tmp_path / "half" / "checkpoint.pt", weights_only=False)["model_state"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)
    # a DT run cannot resume a Reinformer run directory
    wrong = run("pretrain_dt.py", [*TINY_PRE[4:], "--env-id", "hopper-random-v2", "--num-updates", "30",
                                   "--run-dir", str(tmp_path / "pre"), "--resume"], cache)  # fmt: skip
    # (refused before any work by the run directory's config check, which names the backbone flag)
    assert one_error_line(wrong)[0] and "--backbone 'reinformer' -> 'dt'" in wrong.stderr, wrong.stderr

    # GRPO-DT on it: row 0 is the pretrained score, the ratio starts at 1, and resume gives the same numbers
    pre = ["--pretrained-path", str(tmp_path / "pre" / "checkpoint.pt")]
    out = run("grpo_dt.py", [*TINY_GRPO, *pre, "--iterations", "3", "--run-dir", str(tmp_path / "full")], cache)
    assert out.returncode == 0, out.stderr[-3000:]
    full = metrics_rows(tmp_path / "full")
    assert [r["iteration"] for r in full] == [0, 1, 2, 3]
    final_pre = [r for r in metrics_rows(tmp_path / "pre") if "eval/normalized_score" in r][-1]
    assert full[0]["eval/normalized_score"] == pytest.approx(final_pre["eval/normalized_score"], rel=1e-6)
    assert all(np.isfinite(r["train/kl"]) for r in full[1:])
    assert abs(full[1]["train/ratio_mean"] - 1.0) < 0.2  # the first update starts from ratio 1 (tested exactly above)
    part = ["--run-dir", str(tmp_path / "part")]
    assert run("grpo_dt.py", [*TINY_GRPO, *pre, "--iterations", "2", "--save-every", "1", *part], cache).returncode == 0
    assert run("grpo_dt.py", [*TINY_GRPO, *pre, "--iterations", "3", "--resume", *part], cache).returncode == 0
    for x, y in zip(full, metrics_rows(tmp_path / "part")):
        assert x["iteration"] == y["iteration"] and x["env_steps"] == y["env_steps"]
        assert x.get("rollout/full_return") == y.get("rollout/full_return")
        assert x["eval/normalized_score"] == pytest.approx(y["eval/normalized_score"], rel=1e-5)
    with open(tmp_path / "full" / "config.json") as f:
        assert json.load(f)["backbone"] == "reinformer"
