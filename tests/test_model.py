"""The Decision Transformer and its tanh-Gaussian policy, checked against torch.distributions."""

import math

import pytest
import torch
from torch.distributions import Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform

from common.checkpoint import load_checkpoint, save_checkpoint
from common.model import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    ContextWindow,
    DecisionTransformer,
    DTConfig,
    action_variance,
    build_optimizer,
    tanh_gaussian_entropy,
    tanh_gaussian_kl,
    tanh_gaussian_log_prob,
    tanh_gaussian_mean_action,
    tanh_gaussian_sample,
)


def tiny(stochastic=True, **kw):
    torch.manual_seed(0)
    cfg = DTConfig(
        state_dim=5, act_dim=3, hidden_size=32, n_layer=2, n_head=2, dropout=0.0, stochastic=stochastic, **kw
    )
    return DecisionTransformer(cfg).eval()


def reference(mu, log_std):
    return TransformedDistribution(Normal(mu, log_std.exp()), [TanhTransform(cache_size=1)])


def test_log_prob_matches_torch_distributions():
    g = torch.Generator().manual_seed(1)
    mu, log_std = torch.randn(64, 3, generator=g), torch.randn(64, 3, generator=g).clamp(-3, 1)
    a = torch.tanh(torch.randn(64, 3, generator=g) * 1.5)
    ours = tanh_gaussian_log_prob(mu, log_std, a)
    ref = reference(mu, log_std).log_prob(a).sum(-1)
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-4)


def test_log_prob_is_finite_at_the_bounds():
    mu, log_std = torch.zeros(2, 3), torch.zeros(2, 3)
    a = torch.tensor([[1.0, -1.0, 0.0], [1.0, 1.0, 1.0]])
    lp = tanh_gaussian_log_prob(mu, log_std, a)
    assert torch.isfinite(lp).all()
    # clamped to 1 - 1e-6: x = atanh(1 - 1e-6) ~ 7.25, far in the tail -> very negative
    assert (lp[1] < -20).item()


def test_sample_log_prob_equals_log_prob_of_the_sample():
    g = torch.Generator().manual_seed(2)
    mu, log_std = torch.randn(256, 3, generator=g), torch.full((256, 3), -1.0)
    a, lp = tanh_gaussian_sample(mu, log_std, generator=g)
    assert a.abs().max() < 1
    torch.testing.assert_close(lp, tanh_gaussian_log_prob(mu, log_std, a), rtol=1e-3, atol=1e-3)


def test_entropy_estimate_matches_reference_entropy():
    torch.manual_seed(3)
    mu, log_std = torch.tensor([[0.3, -0.5, 1.0]]), torch.tensor([[-0.5, 0.0, -1.0]])
    ours = tanh_gaussian_entropy(mu.expand(20000, 3), log_std.expand(20000, 3)).mean()
    d = reference(mu, log_std)
    samples = d.sample((20000,))
    ref = -d.log_prob(samples).sum(-1).mean()
    assert abs(ours.item() - ref.item()) < 0.05
    # and it is not the Gaussian's entropy (the tanh Jacobian matters)
    gauss = Normal(mu, log_std.exp()).entropy().sum()
    assert abs(ours.item() - gauss.item()) > 0.3


def test_kl_matches_gaussian_kl_and_is_zero_on_itself():
    g = torch.Generator().manual_seed(4)
    mp, sp, mq, sq = (torch.randn(16, 3, generator=g) * 0.5 for _ in range(4))
    ours = tanh_gaussian_kl(mp, sp, mq, sq)
    ref = torch.distributions.kl_divergence(Normal(mp, sp.exp()), Normal(mq, sq.exp())).sum(-1)
    torch.testing.assert_close(ours, ref)
    assert torch.allclose(tanh_gaussian_kl(mp, sp, mp, sp), torch.zeros(16), atol=1e-6)
    # Monte-Carlo check of invariance under tanh: E_p[log p(a) - log q(a)] over tanh samples
    # (moderate parameters, float64: no saturation of tanh in the samples)
    mp, sp = torch.tensor([0.2, -0.1, 0.3], dtype=torch.float64), torch.tensor([-0.7, -0.5, -0.9], dtype=torch.float64)
    mq, sq = torch.tensor([0.0, 0.2, -0.2], dtype=torch.float64), torch.tensor([-0.3, -0.6, -0.4], dtype=torch.float64)
    p, q = reference(mp, sp), reference(mq, sq)
    torch.manual_seed(5)
    a = p.sample((200000,))
    mc = (p.log_prob(a).sum(-1) - q.log_prob(a).sum(-1)).mean()
    exact = tanh_gaussian_kl(mp, sp, mq, sq)
    assert exact.item() > 0.2
    assert abs(mc.item() - exact.item()) < 0.02


def test_log_std_is_bounded_and_variance_is_exp_two_log_std():
    model = tiny()
    with torch.no_grad():
        model.action_head.bias[3:] = 100.0  # push log_std far up
    mu, log_std = model(torch.randn(2, 3, 5), torch.zeros(2, 3, 3), torch.zeros(2, 3, 1))
    assert log_std.max() <= LOG_STD_MAX + 1e-6 and log_std.min() >= LOG_STD_MIN - 1e-6
    assert torch.allclose(log_std, torch.full_like(log_std, LOG_STD_MAX))
    torch.testing.assert_close(action_variance(log_std), torch.full_like(log_std, math.exp(2 * LOG_STD_MAX)))


def test_action_at_t_does_not_see_action_t_or_later_steps():
    model = tiny()
    s, a, r = torch.randn(1, 5, 5), torch.randn(1, 5, 3), torch.randn(1, 5, 1)
    mu, _ = model(s, a, r)
    a2, s2 = a.clone(), s.clone()
    a2[:, 2:] = 9.0  # change a_2 and later
    s2[:, 3:] = -9.0  # change s_3 and later
    mu2, _ = model(s2, a2, r)
    torch.testing.assert_close(mu[:, :3], mu2[:, :3])
    assert not torch.allclose(mu[:, 3], mu2[:, 3])


def test_left_padding_gives_the_same_prediction_as_the_short_window():
    model = tiny()
    s, a, r = torch.randn(1, 3, 5), torch.randn(1, 3, 3), torch.randn(1, 3, 1)
    mu_short, ls_short = model(s, a, r)
    pad = lambda x: torch.cat([torch.full((1, 2, x.shape[-1]), 7.0), x], 1)  # noqa: E731
    mask = torch.tensor([[False, False, True, True, True]])
    mu_pad, ls_pad = model(pad(s), pad(a), pad(r), mask=mask)
    torch.testing.assert_close(mu_pad[:, 2:], mu_short, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ls_pad[:, 2:], ls_short, rtol=1e-5, atol=1e-5)


def test_no_positional_embedding_by_default_and_timestep_option():
    model = tiny()
    assert model.embed_timestep is None
    tmodel = tiny(timestep_embedding=True, max_ep_len=50)
    s, a, r = torch.randn(1, 2, 5), torch.zeros(1, 2, 3), torch.zeros(1, 2, 1)
    out1 = tmodel(s, a, r, timesteps=torch.tensor([[0, 1]]))[0]
    out2 = tmodel(s, a, r, timesteps=torch.tensor([[10, 11]]))[0]
    assert not torch.allclose(out1, out2)


def test_deterministic_head():
    model = tiny(stochastic=False)
    out = model(torch.randn(2, 4, 5), torch.zeros(2, 4, 3), torch.zeros(2, 4, 1))
    assert out.shape == (2, 4, 3) and out.abs().max() < 1


def test_temperature_is_a_parameter_outside_the_optimizer_groups():
    model = tiny(init_temperature=0.2)
    names = dict(model.named_parameters())
    assert "log_temperature" in names
    assert model.temperature.item() == pytest.approx(0.2)
    grouped = {id(p) for g in model.optim_groups(1e-4) for p in g["params"]}
    assert id(model.log_temperature) not in grouped
    assert grouped == {id(p) for n, p in names.items() if n != "log_temperature"}
    decay = model.optim_groups(1e-4)[0]["params"]
    assert all(p.dim() == 2 for p in decay)  # only Linear weights decay


def test_context_window_matches_a_full_forward():
    """Rolling the window step by step gives what one forward over the last c steps gives."""
    model = tiny()
    c, T = 3, 5
    s, a, r = torch.randn(2, T, 5), torch.tanh(torch.randn(2, T, 3)), torch.randn(2, T, 1)
    win = ContextWindow(2, c, 5, 3)
    win.start([0, 1], s[:, 0], r[:, 0, 0])
    for t in range(T):
        _, _, mu, _ = win.act(model, deterministic=True)
        lo = max(0, t + 1 - c)
        ref_mu, _ = model(s[:, lo : t + 1], a[:, lo : t + 1], r[:, lo : t + 1])
        torch.testing.assert_close(mu, ref_mu[:, -1], rtol=1e-5, atol=1e-5)
        win.push_action([0, 1], a[:, t])
        if t + 1 < T:
            win.push_step([0, 1], s[:, t + 1], r[:, t + 1, 0])
    # forwarding a subset of rows gives those rows' predictions of the full forward
    torch.testing.assert_close(win.act(model, True, rows=[1])[2], win.act(model, True)[2][1:])
    rows = win.get_rows([1])
    win2 = ContextWindow(1, c, 5, 3)
    win2.set_rows([0], rows)
    torch.testing.assert_close(win2.act(model, True)[2], win.act(model, True)[2][1:])


def test_mean_action_is_tanh_mu():
    mu = torch.tensor([[0.0, 2.0, -30.0]])
    torch.testing.assert_close(tanh_gaussian_mean_action(mu), torch.tanh(mu))


def test_checkpoint_round_trip(tmp_path):
    model = tiny(init_temperature=0.3)
    path = str(tmp_path / "ckpt.pt")
    save_checkpoint(path, model, state_mean=[0.0], note="x")
    loaded, ckpt = load_checkpoint(path)
    assert ckpt["note"] == "x"
    s, a, r = torch.randn(1, 2, 5), torch.zeros(1, 2, 3), torch.zeros(1, 2, 1)
    torch.testing.assert_close(loaded.eval()(s, a, r)[0], model(s, a, r)[0])
    assert loaded.temperature.item() == pytest.approx(0.3)


def test_activation_is_a_config_field_relu_for_the_baselines():
    """ODT / ODT+TD3 use GPT-2's ReLU; the paper's methods SiLU. Same weights, different outputs."""
    torch.manual_seed(0)
    silu = DecisionTransformer(DTConfig(state_dim=3, act_dim=2, hidden_size=16, n_layer=1, n_head=1, dropout=0.0))
    relu = DecisionTransformer(DTConfig(**{**silu.cfg.__dict__, "activation": "relu"}))
    relu.load_state_dict(silu.state_dict())
    assert isinstance(relu.blocks[0].mlp[1], torch.nn.ReLU) and isinstance(silu.blocks[0].mlp[1], torch.nn.SiLU)
    s, a, r = torch.randn(2, 4, 3) * 3, torch.randn(2, 4, 2), torch.rand(2, 4, 1)
    assert not torch.allclose(silu(s, a, r)[0], relu(s, a, r)[0])
    with pytest.raises(ValueError, match="activation"):
        DecisionTransformer(DTConfig(state_dim=3, act_dim=2, activation="gelu"))


# ---------------------------------------------------------------------------------------------
# The DT must see the magnitude of its RTG and state, and every parameter must learn.
# ---------------------------------------------------------------------------------------------
def random_updates(model, n_updates, lr, seed=0):
    """n_updates of the scripts' optimiser on a regression of random windows (a loss every parameter feeds)."""
    g = torch.Generator().manual_seed(seed)
    optimizer = build_optimizer(model, lr, 1e-4)
    model.train()
    for _ in range(n_updates):
        s, a = torch.randn(16, 4, 5, generator=g), torch.tanh(torch.randn(16, 4, 3, generator=g))
        r = torch.rand(16, 4, 1, generator=g) * 8.0
        mu, log_std = model(s, a, r)
        target = 0.5 * torch.tanh(r - 4.0) + 0.3 * torch.tanh(s[..., :3])  # depends on the RTG and the state's scale
        loss = ((torch.tanh(mu) - target) ** 2).mean() + (log_std**2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return model.eval()


def rtg_and_scale_sensitivity(model):
    """Mean |change| of mu when the RTG token goes 1.0 -> 7.2 (same states), and when the states are doubled."""
    g = torch.Generator().manual_seed(1)
    s, a = torch.randn(64, 1, 5, generator=g), torch.zeros(64, 1, 3)
    with torch.no_grad():
        mu_low = model(s, a, torch.full((64, 1, 1), 1.0))[0]
        mu_high = model(s, a, torch.full((64, 1, 1), 7.2))[0]
        mu_double = model(2.0 * s, a, torch.full((64, 1, 1), 1.0))[0]
    return (mu_high - mu_low).abs().mean().item(), (mu_double - mu_low).abs().mean().item()


def test_the_embedded_rtg_and_state_tokens_keep_their_magnitude():
    """LayerNorm(W x) is the same vector for x and 2x: only a non-zero embedding bias (ODT keeps PyTorch's default
    init on its embeddings) lets the normalised tokens tell RTG 1.0 from 7.2 and a state from twice that state."""
    model = tiny()
    with torch.no_grad():
        tok = lambda embed, x: model.embed_ln(embed(x))  # noqa: E731
        r_low, r_high = tok(model.embed_return, torch.tensor([[1.0]])), tok(model.embed_return, torch.tensor([[7.2]]))
        s = torch.randn(8, 5, generator=torch.Generator().manual_seed(0))
        s_one, s_two = tok(model.embed_state, s), tok(model.embed_state, 2.0 * s)
    # each token has unit RMS after the LayerNorm: a change of 0.1 is 10% of it
    assert (r_high - r_low).pow(2).mean().sqrt() > 0.1
    assert (s_two - s_one).pow(2).mean().sqrt() > 0.1


@pytest.mark.parametrize("n_updates", [0, 5])
def test_policy_output_changes_with_the_rtg_and_the_state_scale(n_updates):
    """At init and after a few updates of the scripts' optimiser (lr 1e-4), the mean action depends on the RTG token
    and on the state's scale. The RTG reaches the action only through attention, which GPT-2's N(0, 0.02) init
    keeps small at first (mu is ~0.1 in size): measured 2e-4 (RTG) and 1.6e-2 (state scale) here, against 1e-7 and
    6e-6 at init and 8e-6 and 4e-4 after the updates with zero-initialised embedding biases under plain LAMB."""
    model = random_updates(tiny(), n_updates, lr=1e-4)
    d_rtg, d_scale = rtg_and_scale_sensitivity(model)
    assert d_rtg > 1e-4, d_rtg
    assert d_scale > 5e-3, d_scale


def test_every_bias_and_layernorm_parameter_moves_under_the_scripts_optimizer():
    """Under LAMB's trust ratio a zero-initialised parameter stays near zero (its step scales with its own norm);
    the scripts' optimiser takes Adam steps on biases and LayerNorm, so each moves about lr per coordinate per step."""
    model = tiny()
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    lr, n_updates = 1e-4, 20
    random_updates(model, n_updates, lr)
    checked = 0
    for name, module in model.named_modules():
        for pname, p in module.named_parameters(recurse=False):
            if pname == "bias" or isinstance(module, torch.nn.LayerNorm):
                full = f"{name}.{pname}"
                rms_move = (p.detach() - before[full]).pow(2).mean().sqrt().item()
                # Adam: up to lr per step; LAMB on a zero bias: ~3 lr once, then ~lr * 1e-4 per step
                assert rms_move > 0.25 * lr * n_updates, (full, rms_move)
                checked += 1
    # 3 embedding biases, embed_ln (2); per block: ln1 and ln2 (2 each), qkv, proj and 2 MLP biases; ln_f (2); head
    assert checked == 3 + 2 + 2 * (4 + 4) + 2 + 1


def test_lamb_steps_weights_as_torch_optimizer_lamb_and_biases_as_adam():
    """The weights keep LAMB (paper Table "common") exactly as torch_optimizer.Lamb (ODT's optimiser) steps them;
    biases and LayerNorm parameters take torch.optim.Adam's steps; the temperature is in no group."""
    import torch_optimizer

    model = tiny()
    groups = model.optim_groups(1e-2)
    assert [g["trust_ratio"] for g in groups] == [True, True, False]
    names = {id(p): n for n, p in model.named_parameters()}
    plain = {names[id(p)] for p in groups[2]["params"]}
    assert plain == {n for n in names.values() if n.endswith("bias") or "ln" in n}
    ours = build_optimizer(model, 1e-3, 1e-2)
    copies = {n: p.detach().clone().requires_grad_() for n, p in model.named_parameters()}
    lamb_groups = [dict(params=[copies[names[id(p)]] for p in g["params"]], weight_decay=g["weight_decay"])
                   for g in groups[:2]]  # fmt: skip
    lamb = torch_optimizer.Lamb(lamb_groups, lr=1e-3, eps=1e-8)
    adam = torch.optim.Adam([copies[n] for n in sorted(plain)], lr=1e-3, eps=1e-8)
    g = torch.Generator().manual_seed(3)
    for _ in range(4):  # the same gradients for both
        for n, p in model.named_parameters():
            p.grad = torch.randn(p.shape, generator=g)
            copies[n].grad = p.grad.clone()
        ours.step()
        lamb.step()
        adam.step()
    for n, p in model.named_parameters():
        if n != "log_temperature":
            torch.testing.assert_close(p.detach(), copies[n].detach(), rtol=1e-6, atol=1e-7, msg=n)
    assert model.log_temperature.item() == pytest.approx(math.log(0.1))


@pytest.mark.parametrize("script", ["pretrain_dt.py", "grpo_dt.py", "ppo_dt.py", "q_grpo_dt.py", "odt_td3.py"])
def test_every_script_builds_the_dt_optimizer_with_the_shared_builder(script):
    import os

    src = open(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), script)).read()
    assert "build_optimizer(model," in src and "torch_optimizer.Lamb(" not in src
