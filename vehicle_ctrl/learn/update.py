"""One constrained trust-region policy update, shared by CPO and the model-based algorithms.

Given a loss (to minimise) and one constraint value (<= 0 feasible), both as
functions of the current policy parameters, this computes g, b by backprop,
H^-1 g and H^-1 b by conjugate gradient on Fisher-vector products, the CPO
case and dual, the step or the recovery step, and the backtracking line
search. It returns the per-update diagnostics the field logs.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable

import torch

from . import trust_region as tr
from .networks import GaussianPolicy, gaussian_kl


@dataclass(frozen=True)
class TrustRegionConfig:
    target_kl: float = 0.01  # delta
    damping: float = 0.1  # paper
    cg_iters: int = 10
    backtrack: float = 0.8  # paper
    backtrack_iters: int = 10  # paper


def constrained_update(policy: GaussianPolicy, kl_obs: torch.Tensor, evaluate: Callable[[], tuple[torch.Tensor, torch.Tensor]],
                       cfg: TrustRegionConfig) -> dict:
    """`evaluate()` returns (loss, constraint value) at the current parameters, from one shared forward pass."""
    params = [p for p in policy.parameters() if p.requires_grad]
    with torch.no_grad():
        mu_old, ls_old = policy.mean(kl_obs), policy.log_std.detach().clone()

    def kl() -> torch.Tensor:
        return gaussian_kl(mu_old, ls_old, policy.mean(kl_obs), policy.log_std)

    loss, cval = evaluate()
    g = tr.flat_grad(loss, params, retain_graph=True)
    b = tr.flat_grad(cval, params) if cval.requires_grad else torch.zeros_like(g)
    fvp = tr.fisher_vector_product(kl, params, cfg.damping)
    v = tr.conjugate_gradient(fvp, g, cfg.cg_iters)
    w = tr.conjugate_gradient(fvp, b, cfg.cg_iters) if float(b @ b) > 1e-12 else torch.zeros_like(b)
    c = float(cval.detach())
    step = tr.cpo_dual(float(g @ v), float(g @ w), float(b @ w), c, cfg.target_kl, float(b @ b))
    x = tr.cpo_direction(v, w, step)
    flat0 = tr.get_flat(params)
    loss_old = float(loss.detach())

    def apply(frac: float) -> tuple[float, float, float]:
        tr.set_flat(params, flat0 - frac * x)
        with torch.no_grad():
            loss_new, c_new = evaluate()
            return float(loss_new), float(c_new), float(kl())

    search = tr.line_search(apply, loss_old, c, c, cfg.target_kl, step.case, cfg.backtrack, cfg.backtrack_iters)
    return {**{k: v for k, v in asdict(step).items()}, "c": c, "kl": search.kl, "step_fraction": search.fraction,
            "accepted": search.accepted, "loss": loss_old, "loss_after": search.loss}
