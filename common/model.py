"""The Decision Transformer used by every PureDT script, and its tanh-squashed Gaussian policy.

Architecture (paper Table "common hyperparameters"; ODT, Zheng et al. 2022, facebookresearch/online-dt):

- A trajectory window of the last K steps becomes 3K tokens, interleaved (R_1, s_1, a_1, ..., R_K, s_K, a_K).
  Each kind of token has its own Linear embedding; one LayerNorm follows. No positional embedding
  (paper appendix: "Following ODT and ODT+TD3, we do not use positional embeddings"); a learned
  timestep embedding is available as an option, off by default.
- A GPT-style stack of pre-LN causal blocks: 4 layers, 4 heads, width 512, MLP 4x wide, SiLU,
  attention through ``F.scaled_dot_product_attention``. Dropout is an argument (0.1 when
  pretraining, 0 when finetuning: the scripts switch it with ``set_dropout``).
- The action at step t is read from the *state* token s_t, which the causal mask lets see
  R_1..R_t, s_1..s_t and a_1..a_{t-1} but not a_t.

Two heads:

- stochastic (ODT, GRPO-DT, PPO-DT): a Gaussian over pre-tanh actions whose log-std is squashed
  into [-5, 2], followed by tanh. Log-probs of given actions, entropy, per-dimension variance and
  the KL between two such policies are below as plain functions of (mu, log_std).
- deterministic (ODT+TD3): tanh(Linear(h)), trained with MSE.

The entropy temperature of ODT's primal-dual entropy constraint (kappa in the paper) is a
registered parameter ``log_temperature``, so checkpoints save it and ``.to(device)`` moves it; it
is *not* among ``optim_groups`` (it has its own optimizer in every script).

``build_optimizer`` is the one optimiser every script trains the DT with: LAMB (paper Table "common") with its
trust ratio on the weights, and plain Adam steps on biases and LayerNorm parameters (LAMB paper), so that those
learn from their zero init.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

# ODT bounds log_std to [-5, 2] and clamps actions to +-(1 - 1e-6) before atanh.
LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
ACTION_CLAMP = 1.0 - 1e-6
INIT_STD = 0.02  # GPT-2 weight init
# LAMB as ODT builds it (torch_optimizer.Lamb(..., eps=1e-8)); torch_optimizer clamps ||w|| in the trust ratio to 10.
LAMB_EPS = 1e-8
LAMB_BETAS = (0.9, 0.999)
LAMB_WEIGHT_NORM_CLAMP = 10.0
ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU}


@dataclass
class DTConfig:
    """Shape of a Decision Transformer. Saved in every checkpoint so a file rebuilds its model alone."""

    state_dim: int
    act_dim: int
    hidden_size: int = 512
    """Embedding width (paper: 512)."""
    n_layer: int = 4
    """Transformer blocks (paper: 4)."""
    n_head: int = 4
    """Attention heads (paper: 4)."""
    mlp_ratio: int = 4
    """MLP width = mlp_ratio * hidden_size (GPT-2's 2048 for width 512)."""
    dropout: float = 0.1
    """Dropout on embeddings, attention and residuals (paper: 0.1 pretraining, 0 finetuning)."""
    max_length: int = 20
    """Longest context (in steps) the model is used with; only the timestep embedding depends on it."""
    stochastic: bool = True
    """True: tanh-Gaussian policy (ODT). False: deterministic tanh(Linear) head (ODT+TD3)."""
    timestep_embedding: bool = False
    """Add a learned embedding of the episode timestep to every token (off: paper, ODT)."""
    max_ep_len: int = 1000
    """Size of the timestep embedding table."""
    init_temperature: float = 0.1
    """Initial entropy temperature (ODT: 0.1; finetuning scripts reset it to the preset's kappa_init)."""
    activation: str = "silu"
    """MLP activation: "silu" (the paper's methods) or "relu" (ODT and ODT+TD3 use GPT-2 with ReLU)."""
    backbone: str = "dt"
    """"dt": the Decision Transformer (R, s, a); "reinformer": Reinformer's (s, R, a) with a return head."""


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: DTConfig):
        super().__init__()
        assert cfg.hidden_size % cfg.n_head == 0, "hidden_size must be divisible by n_head"
        self.n_head = cfg.n_head
        self.qkv = nn.Linear(cfg.hidden_size, 3 * cfg.hidden_size)
        self.proj = nn.Linear(cfg.hidden_size, cfg.hidden_size)
        self.dropout = cfg.dropout
        self.resid_drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, attn_mask: Optional[torch.Tensor]) -> torch.Tensor:
        B, L, D = x.shape
        q, k, v = self.qkv(x).split(D, dim=2)
        # [B, L, D] -> [B, n_head, L, D / n_head]
        q, k, v = (t.view(B, L, self.n_head, D // self.n_head).transpose(1, 2) for t in (q, k, v))
        y = F.scaled_dot_product_attention(
            q,
            k,
            v,
            attn_mask=attn_mask,
            dropout_p=self.dropout if self.training else 0.0,
            is_causal=attn_mask is None,
        )
        y = y.transpose(1, 2).contiguous().view(B, L, D)
        return self.resid_drop(self.proj(y))


class Block(nn.Module):
    """Pre-LN transformer block: x + attn(LN(x)), then x + MLP(LN(x)) with SiLU."""

    def __init__(self, cfg: DTConfig):
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.hidden_size)
        self.attn = CausalSelfAttention(cfg)
        self.ln2 = nn.LayerNorm(cfg.hidden_size)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.hidden_size, cfg.mlp_ratio * cfg.hidden_size),
            ACTIVATIONS[cfg.activation](),  # paper: SiLU for its methods; the baselines' GPT-2 uses ReLU
            nn.Linear(cfg.mlp_ratio * cfg.hidden_size, cfg.hidden_size),
            nn.Dropout(cfg.dropout),
        )

    def forward(self, x: torch.Tensor, attn_mask: Optional[torch.Tensor]) -> torch.Tensor:
        x = x + self.attn(self.ln1(x), attn_mask)
        return x + self.mlp(self.ln2(x))


def _padding_attention_mask(mask: Optional[torch.Tensor], n_steps: int, tokens_per_step: int, device):
    """Causal mask that also hides left padding: [B, 1, L, L] bool, or None when nothing is padded.

    A padded query would attend to nothing (NaN in softmax), so every token also sees itself.
    """
    if mask is None or bool(mask.all()):
        return None
    L = tokens_per_step * n_steps
    key_ok = mask.repeat_interleave(tokens_per_step, dim=1)  # [B, L]: each step's mask for its tokens
    causal = torch.ones(L, L, dtype=torch.bool, device=device).tril()
    eye = torch.eye(L, dtype=torch.bool, device=device)
    return ((causal & key_ok[:, None, :]) | eye)[:, None]  # [B, 1, L, L], broadcast over heads


class DecisionTransformer(nn.Module):
    def __init__(self, cfg: DTConfig):
        super().__init__()
        if cfg.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {cfg.activation!r}")
        self.cfg = cfg
        d = cfg.hidden_size
        self.embed_return = nn.Linear(1, d)
        self.embed_state = nn.Linear(cfg.state_dim, d)
        self.embed_action = nn.Linear(cfg.act_dim, d)
        self.embed_timestep = nn.Embedding(cfg.max_ep_len, d) if cfg.timestep_embedding else None
        self.embed_ln = nn.LayerNorm(d)
        self.embed_drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList([Block(cfg) for _ in range(cfg.n_layer)])
        self.ln_f = nn.LayerNorm(d)
        # stochastic: mean and log-std of the pre-tanh Gaussian; deterministic: the action itself
        self.action_head = nn.Linear(d, 2 * cfg.act_dim if cfg.stochastic else cfg.act_dim)
        self.log_temperature = nn.Parameter(torch.tensor(math.log(cfg.init_temperature)))
        self.apply(self._init_weights)
        # ODT (online-dt decision_transformer.py): embed_return / embed_state / embed_action are torch Linear layers
        # outside the HF GPT-2 model, so they keep PyTorch's default init (weight and bias uniform in
        # +-1/sqrt(fan_in)); only the transformer gets GPT-2's N(0, 0.02) and zero biases. The non-zero bias is what
        # lets LayerNorm(W x + b) see the magnitude of x: LayerNorm(W r) is the same vector for every r > 0, and
        # LayerNorm(W s) the same for s and 2s (docs/pretrain_dt.md, implementation details: initialisation).
        for embedding in (self.embed_return, self.embed_state, self.embed_action):
            embedding.reset_parameters()

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, (nn.Linear, nn.Embedding)):
            nn.init.normal_(module.weight, mean=0.0, std=INIT_STD)
            if getattr(module, "bias", None) is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)

    @property
    def temperature(self) -> torch.Tensor:
        return self.log_temperature.exp()

    def set_dropout(self, p: float) -> None:
        """Change dropout everywhere (paper: 0.1 in pretraining, disabled in finetuning)."""
        self.cfg.dropout = p
        for m in self.modules():
            if isinstance(m, nn.Dropout):
                m.p = p
            elif isinstance(m, CausalSelfAttention):
                m.dropout = p

    def optim_groups(self, weight_decay: float) -> list[dict]:
        """Three parameter groups for ``Lamb``; the temperature is in none (it has its own Adam in every script).

        0. Linear weights: weight decay and LAMB's layer-wise trust ratio.
        1. Embedding tables (the optional timestep embedding): trust ratio, no decay.
        2. Biases and LayerNorm parameters: no decay and no trust ratio (plain Adam steps). The LAMB paper
           (You et al. 2020, the BERT setup) excludes them from the layer adaptation; with it, a parameter that
           starts at zero stays near zero, since each step is scaled by the parameter's own norm (measured: every
           zero-initialised bias had norm ~1e-5 after 3000 updates at lr 1e-4).
        """
        decay, embedding, plain = [], [], []
        for module in self.modules():
            for pname, p in module.named_parameters(recurse=False):
                if pname == "log_temperature":
                    continue
                if isinstance(module, nn.Linear) and pname == "weight":
                    decay.append(p)
                elif isinstance(module, nn.Embedding):
                    embedding.append(p)
                else:  # Linear biases, LayerNorm weights and biases
                    plain.append(p)
        return [
            {"params": decay, "weight_decay": weight_decay, "trust_ratio": True},
            {"params": embedding, "weight_decay": 0.0, "trust_ratio": True},
            {"params": plain, "weight_decay": 0.0, "trust_ratio": False},
        ]

    def forward(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        returns_to_go: torch.Tensor,
        timesteps: Optional[torch.Tensor] = None,
        mask: Optional[torch.Tensor] = None,
    ):
        """Run the transformer over a window of K steps.

        states [B, K, state_dim] (normalised), actions [B, K, act_dim], returns_to_go [B, K, 1]
        (scaled), timesteps [B, K] long (used only with the timestep embedding), mask [B, K] bool
        (True = real step; left padding is False). Returns (mu, log_std), each [B, K, act_dim],
        for the stochastic head, or the action [B, K, act_dim] for the deterministic head. Row t
        is the prediction for a_t from the state token s_t.
        """
        B, K, _ = states.shape
        tok_r, tok_s, tok_a = self.embed_tokens(states, actions, returns_to_go, timesteps)
        # [B, K, 3, d] -> [B, 3K, d] interleaved (R_1, s_1, a_1, R_2, ...)
        x = torch.stack([tok_r, tok_s, tok_a], dim=2).reshape(B, 3 * K, -1)
        x = self.embed_drop(self.embed_ln(x))
        attn_mask = _padding_attention_mask(mask, K, 3, x.device)
        for block in self.blocks:
            x = block(x, attn_mask)
        h = self.ln_f(x).reshape(B, K, 3, -1)[:, :, 1]  # [B, K, d]: the state tokens
        return self.policy_output(self.action_head(h))

    def embed_tokens(self, states, actions, returns_to_go, timesteps=None):
        """The (R, s, a) token embeddings, each [B, K, d], with the timestep embedding added when enabled."""
        tok_r = self.embed_return(returns_to_go)
        tok_s = self.embed_state(states)
        tok_a = self.embed_action(actions)
        if self.embed_timestep is not None:
            if timesteps is None:
                raise ValueError("timestep_embedding=True needs timesteps")
            t = self.embed_timestep(timesteps.clamp(0, self.cfg.max_ep_len - 1))
            tok_r, tok_s, tok_a = tok_r + t, tok_s + t, tok_a + t
        return tok_r, tok_s, tok_a

    def policy_output(self, out: torch.Tensor):
        """The action head's output as the policy: (mu, log_std) (stochastic) or tanh(out) (deterministic)."""
        if not self.cfg.stochastic:
            return torch.tanh(out)
        mu, log_std = out.chunk(2, dim=-1)
        # ODT's squash of log_std into [LOG_STD_MIN, LOG_STD_MAX]
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1.0)
        return mu, log_std


# ---------------------------------------------------------------------------------------------
# The optimiser every script trains the DT with (paper Table "common": LAMB).
# ---------------------------------------------------------------------------------------------


class Lamb(torch.optim.Optimizer):
    """LAMB (You et al. 2020) whose parameter groups say whether the layer-wise trust ratio applies.

    A group with ``trust_ratio=True`` takes exactly ``torch_optimizer.Lamb``'s step (the optimiser ODT uses: Adam
    moments without bias correction, the weight decay added to the Adam direction r, then
    ``w -= lr * min(||w||, 10) / ||r|| * r``, a ratio of 1 where either norm is 0). A group with ``trust_ratio=False``
    takes a plain Adam step, ``w -= lr * m_hat / (sqrt(v_hat) + eps)`` with bias correction (Kingma & Ba), so its
    step does not shrink with the parameter's norm. Written here because ``torch_optimizer.Lamb`` has no per-group
    switch: its ``adam=True`` turns the trust ratio off for every parameter at once. Same state keys as
    ``torch_optimizer.Lamb`` (step, exp_avg, exp_avg_sq).
    """

    def __init__(self, params, lr: float, betas=LAMB_BETAS, eps: float = LAMB_EPS, weight_decay: float = 0.0):
        if lr <= 0.0:
            raise ValueError(f"learning rate must be positive, got {lr}")
        defaults = dict(lr=lr, betas=betas, eps=eps, weight_decay=weight_decay, trust_ratio=True)
        super().__init__(params, defaults)

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state[p]
                if len(state) == 0:
                    state["step"] = 0
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                exp_avg, exp_avg_sq = state["exp_avg"], state["exp_avg_sq"]
                state["step"] += 1
                exp_avg.mul_(beta1).add_(p.grad, alpha=1 - beta1)
                exp_avg_sq.mul_(beta2).addcmul_(p.grad, p.grad, value=1 - beta2)
                if group["trust_ratio"]:
                    update = exp_avg / exp_avg_sq.sqrt().add(group["eps"])
                    if group["weight_decay"] != 0:
                        update.add_(p, alpha=group["weight_decay"])
                    weight_norm = p.norm().clamp(0, LAMB_WEIGHT_NORM_CLAMP)
                    update_norm = update.norm()
                    ratio = 1.0 if weight_norm == 0 or update_norm == 0 else float(weight_norm / update_norm)
                    p.add_(update, alpha=-group["lr"] * ratio)
                else:
                    m_hat = exp_avg / (1 - beta1 ** state["step"])
                    v_hat = exp_avg_sq / (1 - beta2 ** state["step"])
                    update = m_hat / v_hat.sqrt().add(group["eps"])
                    if group["weight_decay"] != 0:
                        update.add_(p, alpha=group["weight_decay"])
                    p.add_(update, alpha=-group["lr"])
        return loss


def build_optimizer(model: DecisionTransformer, learning_rate: float, weight_decay: float) -> Lamb:
    """The DT's optimiser in every script: LAMB on the weights, Adam steps on biases and LayerNorm (``optim_groups``).

    The entropy temperature is not in it: each script gives ``log_temperature`` its own Adam (ODT).
    """
    return Lamb(model.optim_groups(weight_decay), lr=learning_rate, eps=LAMB_EPS)


# ---------------------------------------------------------------------------------------------
# The tanh-squashed Gaussian policy, as functions of the head's (mu, log_std) [..., act_dim].
# Sums run over the action dimension, so each returns one number per step [...].
# ---------------------------------------------------------------------------------------------


def _log_one_minus_tanh_sq(x: torch.Tensor) -> torch.Tensor:
    """log(1 - tanh(x)^2) = 2 (log 2 - x - softplus(-2x)), stable for large |x| (as TanhTransform)."""
    return 2.0 * (math.log(2.0) - x - F.softplus(-2.0 * x))


def tanh_gaussian_log_prob(mu: torch.Tensor, log_std: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """log pi(a) of a given action in (-1, 1): Normal log-prob at atanh(a) minus the tanh Jacobian.

    The action is clamped to +-(1 - 1e-6) first (ODT), so a saved action of exactly +-1 stays finite.
    """
    x = torch.atanh(action.clamp(-ACTION_CLAMP, ACTION_CLAMP))
    var = torch.exp(2.0 * log_std)
    normal_lp = -((x - mu) ** 2) / (2.0 * var) - log_std - 0.5 * math.log(2.0 * math.pi)
    return (normal_lp - _log_one_minus_tanh_sq(x)).sum(-1)


def tanh_gaussian_sample(mu: torch.Tensor, log_std: torch.Tensor, generator=None):
    """A reparameterised sample a = tanh(mu + std * eps) and its log-prob (from the pre-tanh x)."""
    eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
    x = mu + log_std.exp() * eps
    normal_lp = -0.5 * eps**2 - log_std - 0.5 * math.log(2.0 * math.pi)
    log_prob = (normal_lp - _log_one_minus_tanh_sq(x)).sum(-1)
    return torch.tanh(x), log_prob


def tanh_gaussian_mean_action(mu: torch.Tensor) -> torch.Tensor:
    """The deterministic action used in evaluation: tanh(mu) (ODT's SquashedNormal.mean)."""
    return torch.tanh(mu)


def tanh_gaussian_entropy(mu: torch.Tensor, log_std: torch.Tensor, n_samples: int = 1) -> torch.Tensor:
    """Monte-Carlo entropy estimate -E[log pi(a)] with reparameterised samples (ODT: 1 sample).

    A tanh-Gaussian has no closed-form entropy. The estimate is differentiable in (mu, log_std).
    """
    lps = [tanh_gaussian_sample(mu, log_std)[1] for _ in range(n_samples)]
    return -torch.stack(lps).mean(0)


def action_variance(log_std: torch.Tensor) -> torch.Tensor:
    """Per-dimension variance sigma^2 of the policy's Gaussian (paper, active sampling)."""
    return torch.exp(2.0 * log_std)


def tanh_gaussian_kl(mu_p, log_std_p, mu_q, log_std_q) -> torch.Tensor:
    """KL(p || q) between two tanh-Gaussians, exact.

    Both apply the same bijection (tanh) to a diagonal Gaussian, and KL is invariant under a shared
    invertible map, so it equals the KL of the pre-tanh Gaussians:
    sum_i log(s_q/s_p) + (s_p^2 + (mu_p - mu_q)^2) / (2 s_q^2) - 1/2.
    """
    var_p, var_q = torch.exp(2.0 * log_std_p), torch.exp(2.0 * log_std_q)
    kl = log_std_q - log_std_p + (var_p + (mu_p - mu_q) ** 2) / (2.0 * var_q) - 0.5
    return kl.sum(-1)


def entropy_dual_step(temperature: torch.Tensor, optimizer: torch.optim.Optimizer, entropy: torch.Tensor,
                      target_entropy: float) -> None:  # fmt: skip
    """ODT's dual step on the entropy temperature (Zheng et al. 2022; the paper's kappa, section 3.2): one step of
    ``optimizer`` (over the log temperature) on temperature * (H - target).detach(), so the temperature rises while
    H < target and falls while H > it. Its gradient is cleared afterwards: no stale value reaches a later clip or
    step. Every script that trains a stochastic DT takes this step after its policy step."""
    loss = temperature * (entropy - target_entropy).detach()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x [B, L] over the positions where mask [B, L] (bool or float) is set; 0 for an all-empty mask.

    sum(x * m) / max(sum(m), 1): the clamp only acts on an empty mask (a float 0/1 mask with any set
    position sums to >= 1), so every batch with a real step gets the plain masked mean.
    """
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp(min=1.0)


FORWARD_CHUNK = 4096  # rows per forward when scoring stored windows (bounds memory)


def policy_on_windows(model: DecisionTransformer, windows: dict, chunk: int = FORWARD_CHUNK):
    """(mu, log_std) [N, act_dim] at the newest step of N stored context windows.

    windows: states [N, c, obs], actions [N, c, act], rtg [N, c, 1], timesteps [N, c], mask [N, c]
    (``ContextWindow.get_rows`` stacked); scored ``chunk`` rows per forward, without a mask where
    every position of the chunk is real.
    """
    mus, log_stds = [], []
    for i in range(0, len(windows["states"]), chunk):
        w = {k: v[i : i + chunk] for k, v in windows.items()}
        mask = None if bool(w["mask"].all()) else w["mask"]
        mu, log_std = model(w["states"], w["actions"], w["rtg"], w["timesteps"], mask)
        mus.append(mu[:, -1])
        log_stds.append(log_std[:, -1])
    return torch.cat(mus), torch.cat(log_stds)


# ---------------------------------------------------------------------------------------------
# Batched inference for rollouts: one forward per environment step for all N environments.
# ---------------------------------------------------------------------------------------------


class ContextWindow:
    """The last c steps of (state, action, RTG, timestep) for N environments, as device tensors.

    A rollout calls ``start`` when an environment begins (or is restored), ``act`` once per step
    for all environments, and ``push_action``/``push_step`` to roll the window. Rows shorter than c
    steps are left-padded and masked, exactly as training batches are. The window rows can be read
    and written as numpy (``get_rows``/``set_rows``) so a snapshot of an environment can carry the
    context the policy saw there (GRPO-DT restores both).
    """

    def __init__(self, n: int, context: int, state_dim: int, act_dim: int, device="cpu"):
        self.n, self.c, self.device = n, context, torch.device(device)
        self.states = torch.zeros(n, context, state_dim, device=self.device)
        self.actions = torch.zeros(n, context, act_dim, device=self.device)
        self.rtg = torch.zeros(n, context, 1, device=self.device)
        self.timesteps = torch.zeros(n, context, dtype=torch.long, device=self.device)
        self.mask = torch.zeros(n, context, dtype=torch.bool, device=self.device)

    def start(self, idx, states, rtg, timesteps=0) -> None:
        """Begin fresh windows for rows idx with their first (normalised) state and scaled RTG."""
        idx = torch.as_tensor(idx, device=self.device, dtype=torch.long)
        for buf in (self.states, self.actions, self.rtg, self.timesteps, self.mask):
            buf[idx] = 0
        self.states[idx, -1] = torch.as_tensor(states, dtype=torch.float32, device=self.device)
        self.rtg[idx, -1, 0] = torch.as_tensor(rtg, dtype=torch.float32, device=self.device)
        self.timesteps[idx, -1] = torch.as_tensor(timesteps, dtype=torch.long, device=self.device)
        self.mask[idx, -1] = True

    def push_action(self, idx, actions) -> None:
        """Write the action taken at the newest step of rows idx."""
        idx = torch.as_tensor(idx, device=self.device, dtype=torch.long)
        self.actions[idx, -1] = torch.as_tensor(actions, dtype=torch.float32, device=self.device)

    def push_step(self, idx, states, rtg) -> None:
        """Shift rows idx one step left and append the next (normalised) state and scaled RTG."""
        idx = torch.as_tensor(idx, device=self.device, dtype=torch.long)
        next_t = self.timesteps[idx, -1] + 1
        if self.c > 1:  # shift left; the newest slot of every buffer is written below (a context of 1 only writes)
            for buf in (self.states, self.actions, self.rtg, self.timesteps, self.mask):
                buf[idx, :-1] = buf[idx, 1:]
        self.states[idx, -1] = torch.as_tensor(states, dtype=torch.float32, device=self.device)
        self.actions[idx, -1] = 0.0
        self.rtg[idx, -1, 0] = torch.as_tensor(rtg, dtype=torch.float32, device=self.device)
        self.timesteps[idx, -1] = next_t
        self.mask[idx, -1] = True

    def get_rows(self, idx) -> dict:
        """Numpy copies of rows idx (to store with a snapshot)."""
        idx = torch.as_tensor(idx, device=self.device, dtype=torch.long)
        return {k: getattr(self, k)[idx].cpu().numpy() for k in ("states", "actions", "rtg", "timesteps", "mask")}

    def set_rows(self, idx, rows: dict) -> None:
        """Overwrite rows idx with contexts previously read by ``get_rows``."""
        idx = torch.as_tensor(idx, device=self.device, dtype=torch.long)
        for k, v in rows.items():
            getattr(self, k)[idx] = torch.as_tensor(v, device=self.device)

    @torch.no_grad()
    def act(self, model: DecisionTransformer, deterministic: bool, amp: bool = False, generator=None, rows=None):
        """One forward for all N rows (or only ``rows``, e.g. the environments still alive).

        Returns (action [R, act_dim], log_prob [R] or None, mu, log_std) for the R rows asked for;
        log_prob is ``tanh_gaussian_log_prob`` of the returned action. A finetuning script stores the
        log-prob its update recomputes on the stored window instead (this forward's rows may round differently).
        Only the newest step's prediction is used. With ``amp`` the forward runs under bf16 autocast
        and the outputs are cast back to float32 before sampling.
        A Reinformer first predicts R_hat_t and writes it into the newest RTG slot of those rows, so
        the window (and a snapshot of it) holds the R_hat the policy was conditioned on.
        """
        bufs = (self.states, self.actions, self.rtg, self.timesteps, self.mask)
        if rows is not None:
            idx = torch.as_tensor(rows, device=self.device, dtype=torch.long)
            if len(idx) == self.n and torch.equal(idx, torch.arange(self.n, device=self.device)):
                rows = None  # every row in order: the buffers themselves, no gathered copy
            else:
                bufs = tuple(b[idx] for b in bufs)
        states, actions, rtg, timesteps, mask = bufs
        mask = mask if not bool(mask.all()) else None
        if model.cfg.backbone == "reinformer":  # first pass: R_hat_t into the newest RTG slot (Reinformer eval.py)
            rtg = fill_predicted_return(model, states, actions, rtg, timesteps, mask, amp)
            self.rtg[idx if rows is not None else slice(None), -1] = rtg[:, -1]  # the stored context carries it
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=amp):
            out = model(states, actions, rtg, timesteps, mask)
        if not model.cfg.stochastic:
            return out[:, -1].float(), None, None, None
        mu, log_std = out[0][:, -1].float(), out[1][:, -1].float()
        if deterministic:
            return tanh_gaussian_mean_action(mu), None, mu, log_std
        action, _ = tanh_gaussian_sample(mu, log_std, generator=generator)
        # The log-prob of the action as it is stored (float32, clamped before atanh), by the same function
        # an update uses: the sample's own pre-tanh log-prob differs from it once |mu| > ~6 (docs/grpo_dt.md).
        return action, tanh_gaussian_log_prob(mu, log_std, action), mu, log_std


# ---------------------------------------------------------------------------------------------
# Reinformer (Zhuang et al. 2024, "Reinformer: Max-Return Sequence Modeling for Offline RL";
# public code Dragon-Zhuang/Reinformer, model/reinformer.py and eval.py), the second backbone of the
# paper's section "Online finetuning beyond DTs" (Fig. additional (a)). It reuses the DT's
# embeddings, blocks, action head and temperature, so everything but the token order, the return
# head and the inference order is shared with the DT above.
# ---------------------------------------------------------------------------------------------


class Reinformer(DecisionTransformer):
    """Reinformer's sequence model on the DT's parts: tokens (s_t, R_t, a_t) and a return head.

    - Per step the tokens are (s_t, R_t, a_t) (Reinformer's order), not the DT's (R_t, s_t, a_t).
    - R_hat_t = return_head(h[s_t]): the causal mask lets the state token see s_1..s_t, R_1..R_{t-1}
      and a_1..a_{t-1}, never R_t; it is trained by expectile regression toward the RTG
      (pretrain_dt.py), so it predicts a high in-distribution return.
    - The action at t is read from the RTG token R_t: it sees s_1..s_t, R_1..R_t, a_1..a_{t-1},
      never a_t.
    - The head is ours (the tanh-Gaussian of the DT; Reinformer's own actor is a Gaussian).

    ``forward`` has the DT's signature and output (the policy given the RTG tokens it is passed);
    ``forward_with_return`` also returns R_hat [B, K]. At inference the RTG slot of the newest step
    holds R_hat_t, written by ``fill_predicted_return`` before the action is taken.
    """

    def __init__(self, cfg: DTConfig):
        super().__init__(cfg)
        self.return_head = nn.Linear(cfg.hidden_size, 1)  # Reinformer's predict_rtg
        self._init_weights(self.return_head)

    def forward_with_return(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        returns_to_go: torch.Tensor,
        timesteps: Optional[torch.Tensor] = None,
        mask: Optional[torch.Tensor] = None,
    ):
        """Inputs as DecisionTransformer.forward. Returns (policy output as the DT's, R_hat [B, K])."""
        B, K, _ = states.shape
        tok_r, tok_s, tok_a = self.embed_tokens(states, actions, returns_to_go, timesteps)
        # [B, K, 3, d] -> [B, 3K, d] interleaved (s_1, R_1, a_1, s_2, ...): Reinformer's order
        x = torch.stack([tok_s, tok_r, tok_a], dim=2).reshape(B, 3 * K, -1)
        x = self.embed_drop(self.embed_ln(x))
        attn_mask = _padding_attention_mask(mask, K, 3, x.device)
        for block in self.blocks:
            x = block(x, attn_mask)
        h = self.ln_f(x).reshape(B, K, 3, -1)  # [B, K, (s, R, a), d]
        r_hat = self.return_head(h[:, :, 0]).squeeze(-1)  # [B, K] from the state tokens: R_hat_t | s_<=t
        out = self.action_head(h[:, :, 1])  # from the RTG tokens: a_t | s_<=t, R_<=t
        return self.policy_output(out), r_hat

    def forward(self, states, actions, returns_to_go, timesteps=None, mask=None):
        """The policy given the RTG tokens passed in (teacher forcing, or stored R_hat values)."""
        return self.forward_with_return(states, actions, returns_to_go, timesteps, mask)[0]

    def predict_return(self, states, actions, returns_to_go, timesteps=None, mask=None) -> torch.Tensor:
        """R_hat [B, K] (scaled like the RTG). Row t does not depend on returns_to_go[:, t:]."""
        return self.forward_with_return(states, actions, returns_to_go, timesteps, mask)[1]


def fill_predicted_return(model: Reinformer, states, actions, rtg, timesteps=None, mask=None, amp=False):
    """Reinformer's inference, first pass: a copy of rtg [B, K, 1] whose newest slot holds R_hat_t.

    R_hat_t does not see R_t, so whatever the newest slot held before does not matter. Outside
    ``torch.no_grad`` the result stays in the graph (the return head then gets gradients).
    """
    with torch.autocast(states.device.type, dtype=torch.bfloat16, enabled=amp):
        r_hat = model.predict_return(states, actions, rtg, timesteps, mask)[:, -1]  # [B]
    rtg = rtg.clone()
    rtg[:, -1, 0] = r_hat.to(rtg.dtype)
    return rtg


BACKBONES = {"dt": DecisionTransformer, "reinformer": Reinformer}


def build_model(cfg: DTConfig) -> DecisionTransformer:
    """The model a config describes: the DT, or Reinformer (``cfg.backbone``)."""
    if cfg.backbone not in BACKBONES:
        raise ValueError(f"backbone must be one of {sorted(BACKBONES)}, got {cfg.backbone!r}")
    return BACKBONES[cfg.backbone](cfg)
