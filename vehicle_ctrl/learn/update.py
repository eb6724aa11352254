"""One constrained trust-region policy update, shared by CPO and the model-based algorithms.

Given a loss (to minimise) and K constraint values (<= 0 feasible), both as
functions of the current policy parameters, this computes g and each b_k by
backprop, H^-1 g and H^-1 b_k by conjugate gradient on Fisher-vector
products, the step (one constraint: CPO's closed-form case analysis; several:
the paper's dual, `trust_region.multi_constraint_step`) or the recovery step,
and the backtracking line search. It returns the per-update diagnostics the
field logs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from . import trust_region as tr
from .networks import GaussianPolicy, gaussian_kl

NO_GRADIENT = 1e-12  # |b_k|^2 below this: the constraint does not depend on the policy and is left out of the step


@dataclass(frozen=True)
class TrustRegionConfig:
    target_kl: float = 0.01  # delta
    damping: float = 0.1  # paper
    cg_iters: int = 10
    backtrack: float = 0.8  # paper
    backtrack_iters: int = 10  # paper
    fvp_subsample: int = 5  # every k-th state in the Fisher-vector products (ours, as OpenAI baselines' TRPO)

    def __post_init__(self) -> None:
        if not 0.0 < self.target_kl <= 0.1:
            raise ValueError(f"target_kl must be in (0, 0.1], got {self.target_kl}")
        if self.fvp_subsample < 1:
            raise ValueError(f"fvp_subsample must be >= 1, got {self.fvp_subsample}")


def _single_step(
    g: torch.Tensor, v: torch.Tensor, b: torch.Tensor, w: torch.Tensor, c: float, delta: float
) -> tuple[torch.Tensor, int, dict]:
    step = tr.cpo_dual(float(g @ v), float(g @ w), float(b @ w), c, delta, float(b @ b))
    return (
        tr.cpo_direction(v, w, step),
        step.case,
        {"lam": step.lam, "nu": step.nu, "q": step.q, "r": step.r, "s": step.s, "A": step.A, "B": step.B},
    )


def _several_step(
    g: torch.Tensor, v: torch.Tensor, bs: list[torch.Tensor], ws: list[torch.Tensor], c: np.ndarray, delta: float
) -> tuple[torch.Tensor, int, dict]:
    """Each constraint scaled by 1 / |b_k| (c_k and b_k alike: the paper's normalisation, the feasible set
    unchanged)."""
    active = [k for k, (b, w) in enumerate(zip(bs, ws)) if float(b @ b) > NO_GRADIENT and float(b @ w) > NO_GRADIENT]
    if not active:
        step = tr.cpo_dual(float(g @ v), 0.0, 0.0, -1.0, delta, 0.0)  # no constraint can move: a plain TRPO step
        return (
            tr.cpo_direction(v, torch.zeros_like(v), step),
            step.case,
            {
                "lam": step.lam,
                "nu": [0.0] * len(bs),
                "q": step.q,
                "r": [0.0] * len(bs),
                "s": [0.0] * len(bs),
                "A": step.A,
                "B": step.B,
            },
        )
    norms = np.array([float(bs[k].norm()) for k in active])
    B = torch.stack([bs[k] for k in active], dim=1) / torch.as_tensor(norms, dtype=g.dtype)
    W = torch.stack([ws[k] for k in active], dim=1) / torch.as_tensor(norms, dtype=g.dtype)
    q, r, S = float(g @ v), (B.T @ v).numpy(), (B.T @ W).numpy()
    step = tr.multi_constraint_step(q, r, S, c[active] / norms, delta)
    nu = np.zeros(len(bs))
    nu[active] = step.nu / norms  # in the units of the unscaled constraints
    r_all, s_all = np.zeros(len(bs)), np.zeros(len(bs))
    r_all[active], s_all[active] = r * norms, np.diag(S) * norms**2  # g^T w_k and b_k^T w_k, unscaled
    return (
        tr.multi_direction(v, W, step),
        step.case,
        {
            "lam": step.lam,
            "nu": nu.tolist(),
            "q": q,
            "r": r_all.tolist(),
            "s": s_all.tolist(),
            "A": step.A,
            "B": step.B,
        },
    )


def step_targets(c: np.ndarray, s: np.ndarray, delta: float, share: float) -> np.ndarray:
    """The constraint values the step is asked to meet: a violated c_k at most `share` of sqrt(2 delta s_k).

    sqrt(2 delta s_k) is what a recovery step along b_k alone takes off c_k
    (to first order), so each violated constraint is asked to fall by that
    share of it and the rest of the trust region is left to the return. With
    share 1 the values are kept (CPO and the paper: c_k must reach 0); where
    most of a violation is out of the policy's reach, that asks for more than
    any step gives and every update is a recovery step.
    """
    if share >= 1.0:
        return c
    return np.where(c > 0, np.minimum(c, share * np.sqrt(2 * delta * np.maximum(s, 0.0))), c)


def usable(policy: GaussianPolicy) -> bool:
    """Finite weights and a noise scale that is neither 0 nor infinite: a step the quadratic KL model misjudged can
    leave log_std where exp() under- or overflows, and the policy's distribution cannot be built there."""
    scale = policy.log_std.detach().exp()
    finite = all(bool(torch.isfinite(p).all()) for p in policy.parameters())
    return finite and bool(((scale > 0) & torch.isfinite(scale)).all())


def constrained_update(
    policy: GaussianPolicy,
    kl_obs: torch.Tensor,
    evaluate: Callable[[], tuple[torch.Tensor, torch.Tensor]],
    cfg: TrustRegionConfig,
    violation_share: float = 1.0,
) -> dict:
    """`evaluate()` returns (loss, constraint values [K] or a scalar) at the current parameters, from one shared forward
    pass.

    `violation_share` < 1 asks a violated constraint for part of a recovery step's decrease (`step_targets`).
    """
    params = [p for p in policy.parameters() if p.requires_grad]
    with torch.no_grad():
        mu_old, ls_old = policy.mean(kl_obs), policy.log_std.detach().clone()

    def kl(rows: slice = slice(None)) -> torch.Tensor:
        return gaussian_kl(mu_old[rows], ls_old, policy.mean(kl_obs[rows]), policy.log_std)

    loss, cval = evaluate()
    cval = cval.reshape(-1)
    K = cval.numel()
    g = tr.flat_grad(loss, params, retain_graph=True)
    bs = [
        tr.flat_grad(cval[k], params, retain_graph=k < K - 1) if cval.requires_grad else torch.zeros_like(g)
        for k in range(K)
    ]
    # The Fisher matrix from a subsample (most of the step's cost); the line search checks the KL on every state
    fvp = tr.fisher_vector_product(lambda: kl(slice(None, None, cfg.fvp_subsample)), params, cfg.damping)
    v = tr.conjugate_gradient(fvp, g, cfg.cg_iters)
    ws = [
        tr.conjugate_gradient(fvp, b, cfg.cg_iters) if float(b @ b) > NO_GRADIENT else torch.zeros_like(b) for b in bs
    ]
    c_now = cval.detach().numpy().astype(float)
    c = step_targets(c_now, np.array([float(b @ w) for b, w in zip(bs, ws)]), cfg.target_kl, violation_share)
    if K == 1:
        x, case, dual = _single_step(g, v, bs[0], ws[0], float(c[0]), cfg.target_kl)
    else:
        x, case, dual = _several_step(g, v, bs, ws, c, cfg.target_kl)
    flat0 = tr.get_flat(params)
    loss_old = float(loss.detach())
    if not bool(torch.isfinite(x).all()):  # a degenerate dual: no step rather than a broken policy
        x = torch.zeros_like(x)

    def apply(frac: float) -> tuple[float, np.ndarray, float]:
        tr.set_flat(params, flat0 - frac * x if frac else flat0)
        if not usable(policy):  # the line search rejects it as it rejects a KL too large
            return math.inf, np.full(K, math.inf), math.inf
        with torch.no_grad():
            loss_new, c_new = evaluate()
            return float(loss_new), c_new.reshape(-1).numpy().astype(float), float(kl())

    search = tr.line_search(apply, loss_old, c_now, c, cfg.target_kl, case, cfg.backtrack, cfg.backtrack_iters)
    c_after = np.atleast_1d(search.constraint).astype(float)
    return {
        "case": case,
        **dual,
        "c": float(c_now[0]) if K == 1 else c_now.tolist(),
        "c_target": c.tolist(),
        "c_after": float(c_after[0]) if K == 1 else c_after.tolist(),
        "kl": search.kl,
        "step_fraction": search.fraction,
        "accepted": search.accepted,
        "loss": loss_old,
        "loss_after": search.loss,
    }
