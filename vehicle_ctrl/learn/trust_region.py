"""The constrained trust-region step (CPO form), as small pure functions.

Linearised problem (../shared/reference/trust_region_update.md):
    min_x g^T x   s.t.   c + b^T x <= 0,   1/2 x^T H x <= delta
g: objective gradient (a loss), b: constraint gradient, c: constraint value
(<= 0 feasible), H: Fisher matrix of the policy (via Fisher-vector products).
Sign convention: parameters move as theta <- theta - x.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.optimize
import torch

EPS = 1e-8


def flat_grad(
    y: torch.Tensor, params: list[torch.Tensor], retain_graph: bool | None = None, create_graph: bool = False
) -> torch.Tensor:
    grads = torch.autograd.grad(y, params, retain_graph=retain_graph, create_graph=create_graph, allow_unused=True)
    return torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(-1) for g, p in zip(grads, params)])


def get_flat(params: list[torch.Tensor]) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in params])


def set_flat(params: list[torch.Tensor], flat: torch.Tensor) -> None:
    i = 0
    with torch.no_grad():
        for p in params:
            n = p.numel()
            p.copy_(flat[i : i + n].view_as(p))
            i += n


def fisher_vector_product(
    kl_fn: Callable[[], torch.Tensor], params: list[torch.Tensor], damping: float
) -> Callable[[torch.Tensor], torch.Tensor]:
    """v -> (H + damping I) v, H the Hessian of the mean KL at the current parameters (double backprop)."""
    kl = kl_fn()
    grad_kl = flat_grad(kl, params, create_graph=True)

    def fvp(v: torch.Tensor) -> torch.Tensor:
        return flat_grad((grad_kl * v).sum(), params, retain_graph=True) + damping * v

    return fvp


def conjugate_gradient(
    avp: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iters: int = 10, tol: float = 1e-10
) -> torch.Tensor:
    """Solve A x = b for symmetric positive definite A given only products A v."""
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = r @ r
    for _ in range(iters):
        if rr < tol:
            break
        ap = avp(p)
        alpha = rr / (p @ ap + EPS)
        x += alpha * p
        r -= alpha * ap
        rr_new = r @ r
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


@dataclass(frozen=True)
class CpoStep:
    case: int
    lam: float
    nu: float
    q: float
    r: float
    s: float
    A: float
    B: float


def cpo_case(q: float, r: float, s: float, c: float, delta: float, b_norm_sq: float) -> int:
    """The reference CPO case number (4: no constraint gradient ... 0: infeasible, recover)."""
    if b_norm_sq <= 1e-8 and c < 0:
        return 4
    B = 2 * delta - c * c / (s + EPS)
    if c < 0 and B < 0:
        return 3
    if c < 0 and B >= 0:
        return 2
    if c >= 0 and B >= 0:
        return 1
    return 0


def _proj(x: float, lo: float, hi: float) -> float:
    return max(lo, min(hi, x))


def cpo_dual(q: float, r: float, s: float, c: float, delta: float, b_norm_sq: float) -> CpoStep:
    """Case analysis and the closed-form dual solution (lambda, nu) of the single-constraint problem."""
    if c == 0.0:  # exactly on the boundary (integer episode costs make this common): count it as feasible
        c = -EPS
    case = cpo_case(q, r, s, c, delta, b_norm_sq)
    A = q - r * r / (s + EPS)
    B = 2 * delta - c * c / (s + EPS)
    if case in (3, 4):
        return CpoStep(case, math.sqrt(q / (2 * delta)), 0.0, q, r, s, A, B)
    if case in (1, 2):
        la, lb = (0.0, r / c), (r / c, math.inf)
        if c >= 0:
            la, lb = lb, la
        lam_a = _proj(math.sqrt(max(A, 0.0) / (B + EPS)), *la)
        lam_b = _proj(math.sqrt(q / (2 * delta)), *lb)
        f_a = -0.5 * (A / (lam_a + EPS) + B * lam_a) - r * c / (s + EPS)
        f_b = -0.5 * (q / (lam_b + EPS) + 2 * delta * lam_b)
        lam = lam_a if f_a >= f_b else lam_b
        nu = max(0.0, lam * c - r) / (s + EPS)
        return CpoStep(case, lam, nu, q, r, s, A, B)
    return CpoStep(0, 0.0, math.sqrt(2 * delta / (s + EPS)), q, r, s, A, B)


def cpo_direction(v: torch.Tensor, w: torch.Tensor, step: CpoStep) -> torch.Tensor:
    """x with theta <- theta - x: (v + nu w) / lambda, or the recovery step nu w in case 0."""
    if step.case == 0:
        return step.nu * w
    return (v + step.nu * w) / (step.lam + EPS)


@dataclass(frozen=True)
class MultiStep:
    """The several-constraint step: case (as `cpo_case`), lambda and nu [K]; x = (v + W nu) / lambda, or W nu in case
    0."""

    case: int
    lam: float
    nu: np.ndarray
    A: float  # q - r^T S^-1 r: the return gradient outside the constraints' span (CPO's A for one)
    B: float  # 2 delta - 2 x the least-norm constraint step's size: < 0 when infeasible (CPO's B for one violated)


def psd(S: np.ndarray, floor: float = 1e-6) -> np.ndarray:
    """S made symmetric positive definite: eigenvalues kept above `floor` x the largest.

    S = B^T H^-1 B is, but its conjugate-gradient estimate need not be; an
    indefinite or singular S makes the dual unbounded (multipliers of 1e160).
    """
    S = 0.5 * (S + S.T)
    values, vectors = np.linalg.eigh(S)
    values = np.maximum(values, floor * max(float(values.max()), EPS))
    return (vectors * values) @ vectors.T


def _min_norm_multipliers(c: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, float]:
    """mu >= 0 of the smallest step that meets every linearised constraint, and its 1/2 d^T H d.

    min 1/2 d^T H d s.t. c + B^T d <= 0 has d = -W mu with mu the maximiser
    of mu^T c - 1/2 mu^T S mu (S = B^T H^-1 B), whose value is that norm.
    """

    def neg(mu: np.ndarray) -> tuple[float, np.ndarray]:
        return -(mu @ c - 0.5 * mu @ S @ mu), -(c - S @ mu)

    res = scipy.optimize.minimize(
        neg,
        np.zeros_like(c),
        jac=True,
        method="L-BFGS-B",
        bounds=[(0.0, None)] * len(c),
        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 500},
    )
    return res.x, float(-res.fun)


def multi_constraint_step(q: float, r: np.ndarray, S: np.ndarray, c: np.ndarray, delta: float) -> MultiStep:
    """The paper's dual over several constraints, in the span of v = H^-1 g and W = H^-1 B.

    q = g^T v, r = B^T v [K], S = B^T W [K, K], c [K] (<= 0 feasible). With
    Q(nu) = q + 2 r^T nu + nu^T S nu the dual is max_{nu >= 0} nu^T c -
    sqrt(2 delta Q(nu)), lambda = sqrt(Q / (2 delta)). Cases as `cpo_case`:
    3 the trust-region step meets every constraint, 2 / 1 the dual trades
    return for the constraints (1: some violated now), 0 no step in the region
    meets them all: recovery along the least-norm constraint step.
    """
    c = np.asarray(c, dtype=float)
    S = psd(S)
    lam_trpo = math.sqrt(max(q, EPS) / (2 * delta))
    feasible_now = bool(np.all(c < 0))
    mu, norm = _min_norm_multipliers(c, S)
    A, B = float(q - r @ np.linalg.lstsq(S, r, rcond=None)[0]), 2 * delta - 2 * norm
    if np.all(c - r / lam_trpo <= 0):
        return MultiStep(3 if feasible_now else 1, lam_trpo, np.zeros_like(c), A, B)
    if norm > delta:
        return MultiStep(0, 0.0, mu * math.sqrt(2 * delta / max(mu @ S @ mu, EPS)), A, B)

    def neg_dual(nu: np.ndarray) -> tuple[float, np.ndarray]:
        Q = max(q + 2 * r @ nu + nu @ S @ nu, EPS)
        root = math.sqrt(2 * delta * Q)
        return root - nu @ c, (2 * delta) * (r + S @ nu) / root - c

    res = scipy.optimize.minimize(
        neg_dual,
        mu,
        jac=True,
        method="L-BFGS-B",
        bounds=[(0.0, None)] * len(c),
        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 1000},
    )
    nu = res.x
    lam = math.sqrt(max(q + 2 * r @ nu + nu @ S @ nu, EPS) / (2 * delta))
    return MultiStep(2 if feasible_now else 1, lam, nu, A, B)


def multi_direction(v: torch.Tensor, W: torch.Tensor, step: MultiStep) -> torch.Tensor:
    """x with theta <- theta - x for W = [w_1 .. w_K] as columns: (v + W nu) / lambda, or W nu in case 0."""
    wnu = W @ torch.as_tensor(step.nu, dtype=W.dtype)
    if step.case == 0:
        return wnu
    return (v + wnu) / (step.lam + EPS)


@dataclass(frozen=True)
class SearchResult:
    accepted: bool
    fraction: float
    kl: float
    loss: float
    constraint: np.ndarray | float
    iterations: int


def line_search(
    apply: Callable[[float], tuple[float, np.ndarray | float, float]],
    loss_old: float,
    surr_c_old: np.ndarray | float,
    c: np.ndarray | float,
    delta: float,
    case: int,
    backtrack: float = 0.8,
    iters: int = 10,
) -> SearchResult:
    """Backtracking on step fractions backtrack^k (k < iters).

    `apply(frac)` sets theta = theta_old - frac * x and returns (loss, constraint surrogates [K], KL).
    Accept when KL <= delta, the loss did not get worse (only when the start was feasible,
    cases 2-4), and each constraint rose by at most max(-c_k, 0). Otherwise restore (frac 0).
    """
    c_old, allowed = np.atleast_1d(surr_c_old), np.maximum(-np.atleast_1d(c), 0.0) + 1e-12
    for k in range(iters):
        frac = backtrack**k
        loss, surr_c, kl = apply(frac)
        ok_kl = math.isfinite(kl) and kl <= delta
        ok_loss = loss <= loss_old if case > 1 else True
        ok_c = bool(np.all(np.atleast_1d(surr_c) - c_old <= allowed))
        if ok_kl and ok_loss and ok_c:
            return SearchResult(True, frac, kl, loss, surr_c, k + 1)
    apply(0.0)
    return SearchResult(False, 0.0, 0.0, loss_old, surr_c_old, iters)
