"""The constrained trust-region step (CPO form), as small pure functions.

Linearised problem (../shared/reference/trust_region_update.md):
    min_x g^T x   s.t.   c + b^T x <= 0,   1/2 x^T H x <= delta
g: objective gradient (a loss), b: constraint gradient, c: constraint value
(<= 0 feasible), H: Fisher matrix of the policy (via Fisher-vector products).
Sign convention: parameters move as theta <- theta - x.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.optimize
import torch

EPS = 1e-8


def flat_grad(y: torch.Tensor, params: list[torch.Tensor], retain_graph: bool | None = None, create_graph: bool = False) -> torch.Tensor:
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


def fisher_vector_product(kl_fn: Callable[[], torch.Tensor], params: list[torch.Tensor], damping: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """v -> (H + damping I) v, H the Hessian of the mean KL at the current parameters (double backprop)."""
    kl = kl_fn()
    grad_kl = flat_grad(kl, params, create_graph=True)

    def fvp(v: torch.Tensor) -> torch.Tensor:
        return flat_grad((grad_kl * v).sum(), params, retain_graph=True) + damping * v

    return fvp


def conjugate_gradient(avp: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iters: int = 10, tol: float = 1e-10) -> torch.Tensor:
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


def multi_constraint_dual(g: np.ndarray, B: np.ndarray, c: np.ndarray, H: np.ndarray, delta: float) -> tuple[np.ndarray, float, np.ndarray]:
    """Dual of min g^T x s.t. c + B^T x <= 0 (M constraints), 1/2 x^T H x <= delta, solved with scipy.

    With explicit H (small problems, or the projection of the problem onto the
    span of H^-1 g and H^-1 b_i): the dual is
        max_{lam > 0, nu >= 0}  -1/(2 lam) (g + B nu)^T H^-1 (g + B nu) + nu^T c - lam delta,
    and x = H^-1 (g + B nu) / lam. Returns (x, lam, nu); assumes a feasible problem.
    """
    Hinv = np.linalg.inv(H)
    m = B.shape[1]

    def negdual(z: np.ndarray) -> float:
        lam, nu = z[0], z[1:]
        gb = g + B @ nu
        return 0.5 / lam * gb @ Hinv @ gb - nu @ c + lam * delta

    res = scipy.optimize.minimize(negdual, np.concatenate([[1.0], np.zeros(m)]), method="L-BFGS-B",
                                  bounds=[(1e-8, None)] + [(0.0, None)] * m, options={"ftol": 1e-14, "gtol": 1e-10, "maxiter": 1000})
    lam, nu = float(res.x[0]), res.x[1:]
    x = Hinv @ (g + B @ nu) / lam
    return x, lam, nu


@dataclass(frozen=True)
class SearchResult:
    accepted: bool
    fraction: float
    kl: float
    loss: float
    constraint: float
    iterations: int


def line_search(apply: Callable[[float], tuple[float, float, float]], loss_old: float, surr_c_old: float, c: float, delta: float,
                case: int, backtrack: float = 0.8, iters: int = 10) -> SearchResult:
    """Backtracking on step fractions backtrack^k (k < iters).

    `apply(frac)` sets theta = theta_old - frac * x and returns (loss, constraint surrogate, KL).
    Accept when KL <= delta, the loss did not get worse (only when the start was feasible,
    cases 2-4), and the constraint rose by at most max(-c, 0). Otherwise restore (frac 0).
    """
    for k in range(iters):
        frac = backtrack**k
        loss, surr_c, kl = apply(frac)
        ok_kl = math.isfinite(kl) and kl <= delta
        ok_loss = loss <= loss_old if case > 1 else True
        ok_c = surr_c - surr_c_old <= max(-c, 0.0) + 1e-12
        if ok_kl and ok_loss and ok_c:
            return SearchResult(True, frac, kl, loss, surr_c, k + 1)
    apply(0.0)
    return SearchResult(False, 0.0, 0.0, loss_old, surr_c_old, iters)
