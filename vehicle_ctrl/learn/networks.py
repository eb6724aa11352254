"""Policy and critics: the paper's MLP (2 x 256, ELU hidden, tanh output for the policy mean)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..core.observation import OBS_DIM

HIDDEN = (256, 256)


def mlp(n_in: int, n_out: int, hidden: tuple[int, ...] = HIDDEN) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(n_in, h), nn.ELU()]
        n_in = h
    layers.append(nn.Linear(n_in, n_out))
    return nn.Sequential(*layers)


class GaussianPolicy(nn.Module):
    """a ~ N(tanh(mlp(obs)), exp(log_std)^2); the mean alone is the deployed (deterministic) policy."""

    def __init__(
        self, obs_dim: int = OBS_DIM, act_dim: int = 2, hidden: tuple[int, ...] = HIDDEN, log_std: float = -1.0
    ) -> None:
        super().__init__()
        self.net = mlp(obs_dim, act_dim, hidden)
        self.log_std = nn.Parameter(torch.full((act_dim,), log_std))

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.mean(obs), self.log_std.exp().expand(obs.shape[0], -1))

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.distribution(obs).log_prob(act).sum(-1)


def gaussian_kl(
    mu_old: torch.Tensor, log_std_old: torch.Tensor, mu: torch.Tensor, log_std: torch.Tensor
) -> torch.Tensor:
    """Mean KL(old || new) of diagonal Gaussians."""
    var_old, var = (2 * log_std_old).exp(), (2 * log_std).exp()
    kl = log_std - log_std_old + (var_old + (mu_old - mu) ** 2) / (2 * var) - 0.5
    return kl.sum(-1).mean()


class DeployedPolicy(nn.Module):
    """What goes into models/: obs -> mean action in [-1, 1]^2 (TorchScript-able)."""

    def __init__(self, policy: GaussianPolicy) -> None:
        super().__init__()
        self.net = policy.net

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


class NumpyMean:
    """The policy mean for one observation in numpy, for the rollout workers' per-step loop.

    At batch size 1 torch's per-call overhead is most of the network's cost,
    and more so between SUMO steps, which evict its caches: in the worker's
    loop the torch mean took 120 us a step, this one 40 us, 7 % of a whole
    env step (bench/env_steps.py). The same weights in float32;
    tests/test_learn.py checks it against `GaussianPolicy.mean`.
    """

    def __init__(self, policy: GaussianPolicy) -> None:
        layers = list(policy.net)
        if not (
            all(isinstance(m, nn.Linear) for m in layers[::2]) and all(isinstance(m, nn.ELU) for m in layers[1::2])
        ):
            raise TypeError("NumpyMean expects the mlp() layout: Linear, ELU, ..., Linear")
        self.layers = [(m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy()) for m in layers[::2]]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = obs
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if i < len(self.layers) - 1:
                x = np.where(x > 0.0, x, np.expm1(np.minimum(x, 0.0)))  # ELU(alpha = 1)
        return np.tanh(x)
