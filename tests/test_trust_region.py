"""Trust-region functions on problems with known answers."""

import math

import numpy as np
import pytest
import scipy.optimize
import torch

from vehicle_ctrl.learn import trust_region as tr
from vehicle_ctrl.learn.networks import GaussianPolicy, gaussian_kl


def test_conjugate_gradient_solves_spd_system():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(12, 12))
    a = torch.tensor(m @ m.T + 12 * np.eye(12))
    b = torch.tensor(rng.normal(size=12))
    x = tr.conjugate_gradient(lambda v: a @ v, b, iters=30, tol=1e-24)
    assert torch.allclose(x, torch.linalg.solve(a, b), atol=1e-8)


def test_fisher_vector_product_matches_explicit_kl_hessian():
    torch.manual_seed(0)
    pol = GaussianPolicy(obs_dim=3, act_dim=2, hidden=(4,)).double()
    obs = torch.randn(16, 3, dtype=torch.float64)
    params = list(pol.parameters())
    with torch.no_grad():
        mu_old, ls_old = pol.mean(obs), pol.log_std.clone()
    fvp = tr.fisher_vector_product(lambda: gaussian_kl(mu_old, ls_old, pol.mean(obs), pol.log_std), params, damping=0.1)
    flat0 = tr.get_flat(params)

    names = [n for n, _ in pol.named_parameters()]
    shapes = [p.shape for p in params]

    def kl_of(flat):
        """The same KL as an explicit function of the flat parameter vector."""
        chunks = dict(zip(names, (c.view(sh) for c, sh in zip(flat.split([math.prod(sh) for sh in shapes]), shapes))))
        net = {k.removeprefix("net."): v for k, v in chunks.items() if k.startswith("net.")}
        mu = torch.tanh(torch.func.functional_call(pol.net, net, (obs,)))
        return gaussian_kl(mu_old, ls_old, mu, chunks["log_std"])

    hess = torch.autograd.functional.hessian(kl_of, flat0)
    v = torch.randn_like(flat0)
    assert torch.allclose(fvp(v), hess @ v + 0.1 * v, atol=1e-8)


def _solve_direct(g, b, c, delta):
    """The linearised problem over the step d = -x with H = I, by SLSQP."""
    cons = [{"type": "ineq", "fun": lambda d: -(c + b @ d)}, {"type": "ineq", "fun": lambda d: delta - 0.5 * d @ d}]
    res = scipy.optimize.minimize(
        lambda d: g @ d, np.zeros_like(g), constraints=cons, method="SLSQP", options={"ftol": 1e-12, "maxiter": 500}
    )
    return res.x


@pytest.mark.parametrize(
    "g,b,c,case",
    [
        ([1.0, 0.0], [0.0, 0.0], -1.0, 4),  # no constraint gradient: plain TRPO
        ([1.0, 0.0], [0.0, 1.0], -5.0, 3),  # the whole trust region is feasible
        ([1.0, 0.0], [-1.0, 0.2], -0.05, 2),  # the constraint cuts the trust region
        ([1.0, 0.5], [0.3, 1.0], 0.05, 1),  # infeasible now, recovery possible
        ([1.0, 0.0], [0.0, 1.0], 3.0, 0),  # infeasible everywhere in the region
    ],
)
def test_cpo_cases_and_steps_match_a_direct_solution(g, b, c, case):
    g, b, delta = np.array(g), np.array(b), 0.1
    q, r, s = g @ g, g @ b, b @ b
    step = tr.cpo_dual(q, r, s, c, delta, s)
    assert step.case == case
    x = tr.cpo_direction(torch.tensor(g), torch.tensor(b), step).numpy()
    d = -x
    if case == 0:
        # Recovery: the largest constraint decrease inside the trust region.
        assert np.allclose(d, -math.sqrt(2 * delta / s) * b)
        assert 0.5 * d @ d == pytest.approx(delta)
        return
    assert np.allclose(d, _solve_direct(g, b, c, delta), atol=2e-4)
    assert 0.5 * d @ d <= delta + 1e-6 and c + b @ d <= 1e-6


def test_constraint_exactly_on_the_boundary_is_feasible():
    g, b, delta = np.array([1.0, 0.0]), np.array([-1.0, 0.2]), 0.1
    step = tr.cpo_dual(g @ g, g @ b, b @ b, 0.0, delta, b @ b)
    assert step.case in (2, 3) and math.isfinite(step.lam) and math.isfinite(step.nu)


def _solve_direct_several(g, B, c, H, delta):
    """min g^T d s.t. c + B^T d <= 0, 1/2 d^T H d <= delta, by SLSQP."""
    cons = [{"type": "ineq", "fun": lambda d, i=i: -(c[i] + B[:, i] @ d)} for i in range(B.shape[1])]
    cons.append({"type": "ineq", "fun": lambda d: delta - 0.5 * d @ H @ d})
    return scipy.optimize.minimize(
        lambda d: g @ d, np.zeros(len(g)), constraints=cons, method="SLSQP", options={"ftol": 1e-14, "maxiter": 1000}
    ).x


def _several(g, B, c, H, delta):
    Hinv = np.linalg.inv(H)
    v, W = Hinv @ g, Hinv @ B
    step = tr.multi_constraint_step(g @ v, B.T @ v, B.T @ W, np.asarray(c), delta)
    return step, tr.multi_direction(torch.tensor(v), torch.tensor(W), step).numpy()


@pytest.mark.parametrize(
    "g,b,c",
    [
        ([1.0, 0.0], [-1.0, 0.2], -0.05),
        ([1.0, 0.5], [0.3, 1.0], 0.05),
        ([1.0, 0.0], [0.0, 1.0], 3.0),
        ([1.0, 0.0], [0.0, 1.0], -5.0),
    ],
)
def test_several_constraint_step_with_one_constraint_is_cpos_closed_form(g, b, c):
    g, b, delta = np.array(g), np.array(b), 0.1
    closed = tr.cpo_dual(g @ g, g @ b, b @ b, c, delta, b @ b)
    step, x = _several(g, b[:, None], [c], np.eye(2), delta)
    assert step.case == closed.case
    assert step.A == pytest.approx(closed.A, abs=1e-6)
    if c >= 0:  # B is CPO's where the constraint is violated; where it holds, the margin 2 delta (nothing to remove)
        assert step.B == pytest.approx(closed.B, abs=1e-6)
    assert np.allclose(x, tr.cpo_direction(torch.tensor(g), torch.tensor(b), closed).numpy(), atol=1e-4)


def test_several_constraint_step_trades_return_for_each_constraint_as_a_direct_solution():
    rng = np.random.default_rng(1)
    H, delta = np.diag([1.0, 2.0, 0.5, 1.5]), 0.1
    seen = set()
    for trial in range(40):
        g, B = rng.normal(size=4), rng.normal(size=(4, 3))
        c = rng.normal(scale=0.3, size=3)
        step, x = _several(g, B, c, H, delta)
        seen.add(step.case)
        d = -x
        if (
            step.case == 0
        ):  # no step in the region meets all three: the least-norm constraint step, at the region's edge
            assert 0.5 * d @ H @ d == pytest.approx(delta, rel=1e-4)
            assert np.all(B.T @ d <= 1e-9) or np.max(c + B.T @ d) < np.max(c)
            continue
        assert np.allclose(d, _solve_direct_several(g, B, c, H, delta), atol=3e-3), trial
        assert np.all(c + B.T @ d <= 1e-5) and 0.5 * d @ H @ d <= delta + 1e-6
    assert {0, 1, 2} <= seen  # the mixed cases occur, not only recovery and the plain step


def test_line_search_accepts_first_good_fraction_or_restores():
    calls = []

    def apply(frac):
        calls.append(frac)
        # Objective improves only for small steps; KL grows with the step.
        return (1.0 - frac + 2 * frac**2, 0.0, 0.02 * frac**2)

    res = tr.line_search(apply, loss_old=1.0, surr_c_old=0.0, c=-1.0, delta=0.01, case=3)
    assert res.accepted and res.fraction == pytest.approx(0.8**4) and res.iterations == 5
    calls.clear()
    res = tr.line_search(lambda f: (2.0, 0.0, 0.0) if f else (1.0, 0.0, 0.0), 1.0, 0.0, -1.0, 0.01, case=3)
    assert not res.accepted and res.fraction == 0.0
    # In recovery (case 1) the objective test is dropped; the constraint must not rise.
    res = tr.line_search(lambda f: (5.0, -f, 0.001), 1.0, 0.0, 0.5, 0.01, case=1)
    assert res.accepted and res.fraction == 1.0


def test_several_constraint_step_stays_finite_when_the_estimated_s_is_singular_or_indefinite():
    # Conjugate gradient's S need not be positive definite; a violated constraint in its null space made the dual
    # unbounded (multipliers of 1e160) and the step infinite.
    q, r, c, delta = 2.6e-4, np.array([7.5e-6, -9.7e-6, 2.4e-10]), np.array([0.067, 0.0015, 1e-5]), 0.01
    for S in (np.diag([9.7e-6, 3.2e-6, 0.0]), np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, -1e-3]])):
        step = tr.multi_constraint_step(q, r, S, c, delta)
        assert np.abs(step.nu).max() < 1e6 and math.isfinite(step.lam) and abs(step.B) < 1e6
        x = tr.multi_direction(torch.ones(5, dtype=torch.float64), torch.ones(5, 3, dtype=torch.float64), step)
        assert torch.isfinite(x).all()


def test_the_fisher_matrix_comes_from_every_kth_state_and_the_step_keeps_the_kl_on_all(monkeypatch):
    from vehicle_ctrl.learn import update

    policy = GaussianPolicy()
    obs = torch.randn(1000, 41, generator=torch.Generator().manual_seed(0))
    rows_seen = []
    real_fvp = tr.fisher_vector_product

    def spy(kl_fn, params, damping):
        real_mean = policy.mean
        policy.mean = lambda o: rows_seen.append(o.shape[0]) or real_mean(o)
        try:
            return real_fvp(kl_fn, params, damping)
        finally:
            del policy.mean

    monkeypatch.setattr(update.tr, "fisher_vector_product", spy)

    def evaluate():
        a = policy.mean(obs)
        return -a[:, 1].mean(), (a[:, 0] ** 2).mean().reshape(1) - 1.0  # a feasible constraint

    cfg = update.TrustRegionConfig(target_kl=0.01, fvp_subsample=5)
    with torch.no_grad():
        before = policy.mean(obs).clone()
    log = update.constrained_update(policy, obs, evaluate, cfg)
    assert rows_seen == [200] and log["accepted"]
    with torch.no_grad():
        kl = gaussian_kl(before, policy.log_std.detach(), policy.mean(obs), policy.log_std.detach())
    assert 0.0 < float(kl) <= 0.01 * 1.0001
    with pytest.raises(ValueError, match="fvp_subsample"):
        update.TrustRegionConfig(fvp_subsample=0)


def test_a_step_that_leaves_no_noise_is_rejected_by_the_line_search_not_raised(monkeypatch):
    # CPO died at 1,383,000 interactions of the study: a step sent log_std where exp() is 0, and building the
    # policy's Normal raised. The solve is forced here to return such a direction.
    from vehicle_ctrl.learn import update

    policy = GaussianPolicy()
    obs = torch.randn(200, 41, generator=torch.Generator().manual_seed(0))
    act = torch.zeros(200, 2)

    def evaluate():
        logp = policy.log_prob(obs, act)
        return -logp.mean(), (logp.mean() * 0.0).reshape(1) - 1.0

    n = sum(p.numel() for p in policy.parameters())
    monkeypatch.setattr(update.tr, "conjugate_gradient", lambda fvp, b, iters: torch.full((n,), 1e4))
    before = [p.detach().clone() for p in policy.parameters()]
    log = update.constrained_update(policy, obs, evaluate, update.TrustRegionConfig())
    assert not log["accepted"] and all(torch.equal(a, b) for a, b in zip(before, policy.parameters()))
    with torch.no_grad():
        policy.log_std.fill_(-200.0)
    assert not update.usable(policy)
