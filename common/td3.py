"""TD3's pieces the critic-based scripts share (odt_td3.py, q_grpo_dt.py; iql.py its network): the twin critic,
the target, Polyak.

Fujimoto et al. 2018, "Addressing Function Approximation Error in Actor-Critic Methods", Algorithm 1: the clipped
double-Q target with target policy smoothing, and the soft target update. Both scripts compute them the same way
here, so a fix to one is a fix to both.
"""

from __future__ import annotations

from typing import Callable, Optional

import torch
import torch.nn as nn


def critic_mlp(in_dim: int, hidden: int = 256, layer_norm: bool = False) -> nn.Sequential:
    """Yan et al.'s critic network: 2 hidden layers of ``hidden`` with ReLU, a parameter-free LayerNorm after each
    hidden Linear (before the ReLU) where ``layer_norm`` (their critics: every environment but MuJoCo), one output.
    Also iql.py's Q and V networks."""
    layers, width = [], in_dim
    for _ in range(2):
        layers.append(nn.Linear(width, hidden))
        if layer_norm:
            layers.append(nn.LayerNorm(hidden, elementwise_affine=False))  # no scale, no shift
        layers.append(nn.ReLU())
        width = hidden
    return nn.Sequential(*layers, nn.Linear(hidden, 1))


class TwinCritic(nn.Module):
    """TD3's two Q(s, a) networks (``critic_mlp``), Yan et al.'s ODT+TD3 critic."""

    def __init__(self, state_dim: int, act_dim: int, hidden: int = 256, layer_norm: bool = False):
        super().__init__()
        self.q1 = critic_mlp(state_dim + act_dim, hidden, layer_norm)
        self.q2 = critic_mlp(state_dim + act_dim, hidden, layer_norm)

    def forward(self, states: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """states [..., state_dim], actions [..., act_dim] -> (Q1, Q2), each [...]."""
        x = torch.cat([states, actions], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


@torch.no_grad()
def td3_target(critic_target: Callable, next_states, next_actions, rewards, terminals, gamma: float,
               policy_noise: float, noise_clip: float, noise: Optional[torch.Tensor] = None):  # fmt: skip
    """TD3's target y = r + gamma * (1 - done) * min(Q1', Q2')(s', clip(a' + clip(sigma * eps, -c, c), -1, 1)).

    next_states [..., obs], next_actions [..., act] (the target policy's action at s'), rewards [...],
    terminals [...] (bool or 0/1 float: true terminals only, so a time-limit truncation bootstraps).
    ``noise`` is eps, standard normal shaped like ``next_actions``, drawn here when not given; sigma is
    ``policy_noise`` and c ``noise_clip`` (TD3's target policy smoothing, Algorithm 1). Returns y [...].
    """
    if noise is None:
        noise = torch.randn_like(next_actions)
    smoothing = (policy_noise * noise).clamp(-noise_clip, noise_clip)
    smoothed = (next_actions + smoothing).clamp(-1.0, 1.0)
    q1, q2 = critic_target(next_states, smoothed)
    return rewards + gamma * (1.0 - terminals.float()) * torch.minimum(q1, q2)


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float, lerp: bool = True) -> None:
    """theta_target <- (1 - tau) theta_target + tau theta_source for every parameter (TD3's soft update).

    Two roundings of the same update, equal in exact arithmetic: ``lerp`` (ODT+TD3, IQL) computes
    ``theta_target.lerp_(theta_source, tau)``; lerp=False (Q-guided GRPO-DT) the weighted sum as written,
    ``theta_target * (1 - tau) + tau * theta_source``. They differ in the last bit of some parameters, so each
    script keeps the one its seeded reference runs were recorded with.
    """
    for t, s in zip(target.parameters(), source.parameters()):
        if lerp:
            t.lerp_(s, tau)
        else:
            t.mul_(1.0 - tau).add_(s, alpha=tau)
