"""Tests of the safety-layer corrections in ``safe_marl.safety.projection``."""

from __future__ import annotations


import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.optimize import linprog, minimize

from solver_helpers import quiet_stdout
from safe_marl.safety.projection import ExactProjection, _closed_form, closed_form_correction, exact_correction

FAST = settings(deadline=None, max_examples=150, suppress_health_check=[HealthCheck.too_slow])
ORACLE = settings(deadline=None, max_examples=40, suppress_health_check=[HealthCheck.too_slow])

shapes = st.lists(st.integers(1, 3), max_size=2).map(tuple)


def floats(bound: float) -> st.SearchStrategy[float]:
    return st.floats(-bound, bound, allow_nan=False, allow_infinity=False)


@st.composite
def raw_problems(draw, k_min: int = 1, k_max: int = 8):
    """Hypothesis-chosen entries: zeros, duplicates and extreme floats included."""
    shape, k = draw(shapes), draw(st.integers(k_min, k_max))
    g = draw(arrays(np.float64, shape + (k, 2), elements=floats(2.0)))
    c = draw(arrays(np.float64, shape + (k,), elements=floats(1.0)))
    mu = draw(arrays(np.float64, shape + (2,), elements=floats(1.5)))
    return torch.from_numpy(mu), torch.from_numpy(g), torch.from_numpy(c)


@st.composite
def generic_problems(draw, k_min: int = 1, k_max: int = 8, c_low: float = -1.0, c_high: float = 1.0):
    """Seeded uniform entries, plus exact degeneracies: zero rows, (scaled) duplicate rows and
    axis-aligned rows that may coincide with the box; near-degenerate cases have probability 0."""
    shape, k = draw(shapes), draw(st.integers(k_min, k_max))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    g = rng.uniform(-2.0, 2.0, shape + (k, 2))
    c = rng.uniform(c_low, c_high, shape + (k,))
    mu = rng.uniform(-1.5, 1.5, shape + (2,))
    if draw(st.booleans()):
        for row in range(k):
            kind = rng.integers(0, 6)
            if kind == 0:
                g[..., row, :] = 0.0
            elif kind == 1 and row > 0:
                scale = rng.choice([0.5, 1.0, 2.0])
                g[..., row, :] = scale * g[..., row - 1, :]
                c[..., row] = scale * c[..., row - 1] + rng.choice([0.0, 0.25])
            elif kind == 2:
                g[..., row, :] = np.roll([rng.choice([-1.0, 1.0]), 0.0], rng.integers(0, 2))
                c[..., row] = rng.choice([-1.0, -0.5, 0.0])
    return torch.from_numpy(mu), torch.from_numpy(g), torch.from_numpy(c)


def residual(a: torch.Tensor, g: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    return c + (g * a.unsqueeze(-2)).sum(-1)


def well_conditioned(g: np.ndarray) -> bool:
    """Rows are zero or not tiny, and two rows (box rows included) are parallel or clearly not."""
    rows = [r for r in np.concatenate([g, np.eye(2)]) if np.linalg.norm(r) > 0]
    if any(np.linalg.norm(r) < 1e-3 for r in rows):
        return False
    for i, p in enumerate(rows):
        for q in rows[i + 1 :]:
            cross = abs(p[0] * q[1] - p[1] * q[0])
            if 0.0 < cross < 1e-3 * np.linalg.norm(p) * np.linalg.norm(q):
                return False
    return True


def qp_oracle(mu: np.ndarray, g: np.ndarray, c: np.ndarray, lo=(-1.0, -1.0), hi=(1.0, 1.0)):
    """SLSQP on one row; returns the point and whether it converged to a feasible point."""
    cons = [{"type": "ineq", "fun": lambda a: -(c + g @ a), "jac": lambda a: -g}]
    res = minimize(
        lambda a: 0.5 * np.sum((a - mu) ** 2),
        np.clip(mu, lo, hi),
        jac=lambda a: a - mu,
        bounds=list(zip(lo, hi)),
        constraints=cons,
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    return res.x, bool(res.success and np.all(c + g @ res.x <= 1e-9))


def unit_rows(g: np.ndarray, c: np.ndarray, reach: float = np.sqrt(2.0)) -> tuple[np.ndarray, np.ndarray]:
    """The rows ``g (K, 2)``, ``c (K,)`` that can be acted on (``|g_k| max|a| > 1e-9 |c_k|``), divided by
    ``|g_k|``: their values are signed action distances."""
    norm = np.linalg.norm(g, axis=-1)
    live = norm * reach > 1e-9 * np.abs(c)
    return g[live] / norm[live, None], c[live] / norm[live]


def osqp_projection(mu: np.ndarray, g: np.ndarray, c: np.ndarray, lo=(-1.0, -1.0), hi=(1.0, 1.0)):
    """The projection solved by OSQP (float64, polished), an independent QP solver; ``None`` where infeasible."""
    osqp = pytest.importorskip("osqp")
    sparse = pytest.importorskip("scipy.sparse")
    gu, cu = unit_rows(g, c)  # the same planes, well scaled for OSQP
    solver = osqp.OSQP()
    with quiet_stdout():
        solver.setup(sparse.csc_matrix(np.eye(2)), -mu, sparse.csc_matrix(np.vstack([gu, np.eye(2)])),
                     np.r_[np.full(len(cu), -np.inf), lo], np.r_[-cu, hi], verbose=False, eps_abs=1e-11,
                     eps_rel=1e-11, eps_prim_inf=1e-9, max_iter=400_000, polishing=True)
        res = solver.solve()
    assert res.info.status in ("solved", "solved inaccurate", "primal infeasible"), res.info.status
    return None if res.info.status == "primal infeasible" else res.x


def arena_like_duplicates(batch: int, seed: int) -> tuple[torch.Tensor, ...]:
    """Float32 problems like the arena's rows (box rows +-dt e_d, perturbed, and two dense rows at dt scale), where
    about a third of the rows are exact copies of another row of the same problem (as the per-agent layer sees)."""
    gen = torch.Generator().manual_seed(seed)
    k, dt = 6, 0.01
    eye = torch.eye(2, dtype=torch.float64)
    g = torch.empty(batch, k, 2, dtype=torch.float64)
    g[:, :4] = torch.cat((-dt * eye, dt * eye)) + 0.003 * torch.randn(batch, 4, 2, generator=gen, dtype=torch.float64)
    g[:, 4:] = dt * torch.randn(batch, 2, 2, generator=gen, dtype=torch.float64)
    c = torch.rand(batch, k, generator=gen, dtype=torch.float64) * 0.03 - 0.025
    copy = torch.where(torch.rand(batch, k, generator=gen) < 0.3, torch.randint(0, k, (batch, k), generator=gen),
                       torch.arange(k))
    g, c = g.gather(1, copy.unsqueeze(-1).expand(batch, k, 2)), c.gather(1, copy)
    mu = torch.rand(batch, 2, generator=gen, dtype=torch.float64) * 2.4 - 1.2
    return mu.float(), g.float(), c.float()


def least_violation(g: np.ndarray, c: np.ndarray, lo=(-1.0, -1.0), hi=(1.0, 1.0)) -> float:
    """``min_{lo <= a <= hi} max_k c_k + g_k^T a`` as an LP in ``(a, t)``; ``-inf`` without rows."""
    if len(c) == 0:  # nothing can be violated (every row was a zero row that unit_rows dropped)
        return -np.inf
    a_ub = np.hstack([g, -np.ones((len(c), 1))])
    bounds = [(lo[0], hi[0]), (lo[1], hi[1]), (None, None)]
    res = linprog([0, 0, 1], A_ub=a_ub, b_ub=-c, bounds=bounds, method="highs")
    assert res.status == 0
    return float(res.fun)


# ----------------------------------------------------------------------------- closed form


@FAST
@given(raw_problems(), st.data())
def test_safe_proposal_is_unchanged(problem, data):
    mu, g, c = problem
    margin = torch.from_numpy(data.draw(arrays(np.float64, c.shape, elements=st.floats(1e-9, 1.0))))
    c = -(g * mu.unsqueeze(-2)).sum(-1) - margin
    assume(bool((residual(mu, g, c) <= 0).all()))  # rounding can push a zero margin over
    action, multiplier = closed_form_correction(mu, g, c)
    assert torch.equal(action, mu) and not multiplier.any()
    inside = mu.clamp(-1.0, 1.0)
    c = -(g * inside.unsqueeze(-2)).sum(-1) - margin
    assume(bool((residual(inside, g, c) <= 0).all()))
    out = exact_correction(inside, g, c)
    assert torch.equal(out.action, inside) and not out.multiplier.any() and out.feasible.all()


@FAST
@given(generic_problems(), st.data())
def test_closed_form_single_violation_lands_on_plane(problem, data):
    mu, g, c = problem
    k0 = data.draw(st.integers(0, c.shape[-1] - 1))
    gg = (g * g).sum(-1)
    assume(bool((gg[..., k0] > 1e-2).all()))
    delta = torch.from_numpy(data.draw(arrays(np.float64, c.shape, elements=st.floats(1e-3, 1.0))))
    c = -(g * mu.unsqueeze(-2)).sum(-1) - delta
    c[..., k0] += 2 * delta[..., k0]  # only k0 violated, by delta
    action, multiplier = closed_form_correction(mu, g, c)
    gk = g[..., k0, :]
    assert (((gk * action).sum(-1) + c[..., k0]).abs() <= 1e-5).all()
    step = action - mu
    cross = step[..., 0] * gk[..., 1] - step[..., 1] * gk[..., 0]
    assert (cross.abs() <= 1e-9).all()
    assert ((step * gk).sum(-1) < 0).all()  # moves against g, i.e. back into the safe side
    expected = torch.zeros_like(c)
    expected[..., k0] = delta[..., k0] / gg[..., k0]
    assert torch.allclose(multiplier, expected, rtol=1e-9, atol=1e-12)


@FAST
@given(raw_problems(), st.data())
def test_closed_form_finite_with_zero_rows(problem, data):
    mu, g, c = problem
    zero = torch.from_numpy(data.draw(arrays(np.bool_, c.shape)))
    g = g.masked_fill(zero.unsqueeze(-1), 0.0)
    action, multiplier = closed_form_correction(mu, g, c)
    assert torch.isfinite(action).all() and torch.isfinite(multiplier).all()
    assert (multiplier >= 0).all() and not multiplier[zero].any()
    assert ((multiplier > 0).sum(-1) <= 1).all()
    assert torch.allclose(action, mu - (multiplier.unsqueeze(-1) * g).sum(-2), rtol=1e-12, atol=1e-12)
    assert torch.equal(closed_form_correction(mu, torch.zeros_like(g), c)[0], mu)


def _closed_form_by_the_formula(mu, g, c, eps=1e-8):
    """Eq. 2.8-2.9 op by op, as the layer computed it before its ops were cut (the reference of the test below)."""
    v = torch.addcmul(torch.addcmul(c, g[..., 0], mu[..., :1]), g[..., 1], mu[..., 1:])
    gg = torch.addcmul(g[..., 0] * g[..., 0], g[..., 1], g[..., 1])
    lam = v.clamp_min(0.0) * torch.sign((gg - eps).clamp_min(0.0)) / gg.clamp_min(eps)
    lam_max, k = lam.max(-1, keepdim=True)
    g_k = g.gather(-2, k.unsqueeze(-1).expand(*k.shape, 2)).squeeze(-2)
    return torch.addcmul(mu, lam_max, g_k, value=-1.0), torch.zeros_like(lam).scatter(-1, k, lam_max)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_closed_form_is_the_formula_bit_for_bit(dtype):
    """Same floats as the formula op by op, degenerate rows and norms at eps included (long runs must repeat)."""
    gen = torch.Generator().manual_seed(0)
    mu = torch.randn(500, 3, 2, generator=gen, dtype=dtype)
    scale = 10.0 ** torch.randint(-5, 1, (500, 1, 1, 1), generator=gen)
    g = torch.randn(500, 3, 6, 2, generator=gen, dtype=dtype) * scale
    g[:, :, 0] = 0.0  # cannot be acted on
    g[:, 0, 1] = torch.tensor([1e-8, 0.0], dtype=dtype).sqrt()  # g^T g at eps
    c = 0.1 * torch.randn(500, 3, 6, generator=gen, dtype=dtype)
    bits = torch.int64 if dtype == torch.float64 else torch.int32  # compares the sign of zero too
    for got, want in zip(closed_form_correction(mu, g, c), _closed_form_by_the_formula(mu, g, c)):
        assert got.dtype == want.dtype and torch.equal(got.view(-1).view(bits), want.view(-1).view(bits))
    # without multipliers (the lean step path drops them) the action is the same bits, and no multiplier is made
    action, multiplier = _closed_form(mu, g, c, multipliers=False)
    want = _closed_form_by_the_formula(mu, g, c)[0]
    assert multiplier is None and torch.equal(action.view(-1).view(bits), want.view(-1).view(bits))


# ----------------------------------------------------------------------------- exact solver


@ORACLE
@given(generic_problems(c_low=-1.0, c_high=0.6))
def test_exact_matches_oracle(problem):
    mu, g, c = problem
    out = exact_correction(mu, g, c)
    for m, gk, ck, a, ok in zip(mu.reshape(-1, 2), g.reshape(-1, *g.shape[-2:]), c.reshape(-1, c.shape[-1]),
                                out.action.reshape(-1, 2), out.feasible.reshape(-1)):
        m, gk, ck, a = m.numpy(), gk.numpy(), ck.numpy(), a.numpy()
        t_star = least_violation(gk, ck)
        if abs(t_star) < 1e-6:  # borderline feasibility is decided by the tolerance
            continue
        assert bool(ok) == (t_star < 0)
        if t_star < 0:
            assert np.all(ck + gk @ a <= 1e-5) and np.all(np.abs(a) <= 1.0)
            x, good = qp_oracle(m, gk, ck)
            if good:  # SLSQP converged to a feasible point
                assert np.sum((a - m) ** 2) <= np.sum((x - m) ** 2) + 1e-9
                np.testing.assert_allclose(a, x, atol=1e-4)


@FAST
@given(generic_problems())
def test_exact_kkt(problem):
    mu, g, c = problem
    assume(all(well_conditioned(row) for row in g.reshape(-1, *g.shape[-2:]).numpy()))
    out = exact_correction(mu, g, c)
    assert isinstance(out, ExactProjection)
    a, lam, ok = out.action, out.multiplier, out.feasible
    assert a.shape == mu.shape and lam.shape == c.shape and ok.shape == mu.shape[:-1]
    assert torch.isfinite(a).all() and (a.abs() <= 1.0).all() and (lam >= 0).all()
    res = residual(a, g, c)
    assert (res[ok] <= 1e-5).all()
    scale = 1.0 + lam.abs().sum(-1, keepdim=True)
    assert ((lam * res).abs() <= 1e-6 * scale).all()  # complementary slackness
    assert not lam[~ok].any()
    stat = a - mu + (lam.unsqueeze(-1) * g).sum(-2)  # = nu_low - nu_high (box multipliers)
    tol = 1e-6 * scale
    box_ok = (stat.abs() <= tol) | ((stat > 0) & (a <= -1.0 + 1e-9)) | ((stat < 0) & (a >= 1.0 - 1e-9))
    assert box_ok[ok].all()


@st.composite
def infeasible_problems(draw):
    """A pair of opposite constraints ``u^T a <= -c1``, ``u^T a >= c2`` with ``c1 + c2 > 0``."""
    mu, g, c = draw(generic_problems(k_min=0, k_max=5))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    u = rng.uniform(-2.0, 2.0, mu.shape)
    c1 = rng.uniform(-1.0, 1.0, mu.shape[:-1])
    c2 = -c1 + rng.uniform(0.05, 1.0, mu.shape[:-1])
    g = torch.cat([g, torch.from_numpy(np.stack([u, -u], -2))], -2)
    c = torch.cat([c, torch.from_numpy(np.stack([c1, c2], -1))], -1)
    perm = torch.from_numpy(rng.permutation(c.shape[-1]))
    return mu, g[..., perm, :], c[..., perm]


@ORACLE
@given(infeasible_problems())
def test_infeasible_rows_fall_back_to_least_violation(problem):
    mu, g, c = problem
    out = exact_correction(mu, g, c)
    assert not out.feasible.any() and not out.multiplier.any()
    assert (out.action.abs() <= 1.0).all()
    rng = np.random.default_rng(0)
    points = rng.uniform(-1.0, 1.0, (200, 2))
    axis = np.linspace(-1.0, 1.0, 101)
    grid = np.stack(np.meshgrid(axis, axis), -1).reshape(-1, 2)
    for a, gk, ck in zip(out.action.reshape(-1, 2), g.reshape(-1, *g.shape[-2:]), c.reshape(-1, c.shape[-1])):
        gk, ck = unit_rows(gk.numpy(), ck.numpy())  # the least violation is measured in action distance
        w = np.max(ck + gk @ a.numpy())
        assert w <= (ck + points @ gk.T).max(-1).min() + 1e-9
        grid_best = (ck + grid @ gk.T).max(-1).min()
        lipschitz = np.abs(gk).sum(-1).max()
        assert grid_best - lipschitz * 0.01 - 1e-9 <= w <= grid_best + 1e-9
        assert abs(w - least_violation(gk, ck)) <= 1e-7


@ORACLE
@given(generic_problems(k_max=5, c_low=-1.0, c_high=0.6), st.integers(0, 2**32 - 1))
def test_exact_per_row_bounds(problem, seed):
    mu, g, c = problem
    rng = np.random.default_rng(seed)
    lo = torch.from_numpy(rng.uniform(-1.5, 0.0, mu.shape))
    hi = lo + torch.from_numpy(rng.uniform(0.05, 2.0, mu.shape))
    out = exact_correction(mu, g, c, low=lo, high=hi)
    assert ((out.action >= lo) & (out.action <= hi)).all()
    rows = zip(*(t.reshape(-1, *t.shape[mu.dim() - 1 :]).numpy() for t in (mu, g, c, lo, hi, out.action)))
    for (m, gk, ck, lk, hk, a), ok in zip(rows, out.feasible.reshape(-1)):
        t_star = least_violation(gk, ck, lk, hk)
        if abs(t_star) < 1e-6:
            continue
        assert bool(ok) == (t_star < 0)
        gu, cu = unit_rows(gk, ck)
        if not len(cu):  # only zero rows, violated: nothing to act on, the action is mu in its bounds
            np.testing.assert_allclose(a, np.clip(m, lk, hk), atol=1e-6)
        elif t_star < 0 or least_violation(gu, cu, lk, hk) < -1e-6:  # feasible, or only a zero row is violated
            x, good = qp_oracle(m, gu, cu, lk, hk)
            if good:
                np.testing.assert_allclose(a, x, atol=1e-4)
        else:  # the least violation in action distance
            assert abs(float(np.max(cu + gu @ a)) - least_violation(gu, cu, lk, hk)) <= 1e-7


def test_rows_that_cannot_be_acted_on_alone_leave_mu_in_its_bounds():
    """Only zero rows, violated (hypothesis found it): no row to act on, so the action is mu clipped to the bounds
    and the row is reported infeasible."""
    mu = torch.tensor([[-1.4173, 0.7605], [0.1144, -0.5108], [0.8653, -0.5904]], dtype=torch.float64)
    g, c = torch.zeros(3, 1, 2, dtype=torch.float64), torch.tensor([[0.3243], [-0.3453], [-0.1207]], dtype=torch.float64)
    lo = torch.tensor([[-0.5446, -1.0953]] * 3, dtype=torch.float64)
    hi = torch.tensor([[0.6884, 0.3772]] * 3, dtype=torch.float64)
    out = exact_correction(mu, g, c, low=lo, high=hi)
    torch.testing.assert_close(out.action, torch.maximum(torch.minimum(mu, hi), lo))
    assert out.feasible.tolist() == [False, True, True]


def test_empty_batch():
    for shape in [(0,), (0, 3)]:
        mu, g, c = torch.zeros(*shape, 2), torch.ones(*shape, 4, 2), torch.ones(*shape, 4)
        out = exact_correction(mu, g, c)
        assert out.action.shape == mu.shape and out.multiplier.shape == c.shape and out.feasible.shape == shape
        action, multiplier = closed_form_correction(mu, g, c)
        assert action.shape == mu.shape and multiplier.shape == c.shape


@FAST
@given(raw_problems())
def test_exact_never_returns_nan(problem):
    mu, g, c = problem
    out = exact_correction(mu, g, c)
    assert torch.isfinite(out.action).all() and torch.isfinite(out.multiplier).all()
    assert (out.action.abs() <= 1.0).all() and (out.multiplier >= 0).all()
    assert (residual(out.action, g, c)[out.feasible] <= 1e-5).all()


@FAST
@given(generic_problems(c_low=-1.0, c_high=0.5))
def test_float32_close_to_float64(problem):
    mu, g, c = problem
    assume(all(well_conditioned(row) for row in g.reshape(-1, *g.shape[-2:]).numpy()))
    out = exact_correction(mu.float(), g.float(), c.float())
    assert out.action.dtype == torch.float32 and torch.isfinite(out.action).all()
    assert (residual(out.action.double(), g, c)[out.feasible] <= 1e-4).all()


def check_with_osqp(out: ExactProjection, mu, g, c, problems, atol: float) -> int:
    """``out`` agrees with OSQP on ``problems`` (borderline feasibility skipped); returns how many were feasible."""
    feasible = 0
    for p in problems.tolist():
        m, gk, ck, a = (t[p].double().numpy() for t in (mu, g, c, out.action))
        if abs(least_violation(*unit_rows(gk, ck))) < 1e-6:  # decided by the tolerance
            continue
        x = osqp_projection(m, gk, ck)
        assert bool(out.feasible[p]) == (x is not None), p
        if x is not None:
            np.testing.assert_allclose(a, x, atol=atol, rtol=0, err_msg=str(p))
            feasible += 1
    return feasible


def test_float32_duplicate_rows_against_osqp():
    """Float32 with exact duplicate rows: the pair search once took rounding for independence and returned points
    up to 0.9 from the optimum as feasible (12 of 18,000 feasible problems here, none any more)."""
    mu, g, c = arena_like_duplicates(20_000, seed=0)
    out, wide = exact_correction(mu, g, c), exact_correction(mu.double(), g.double(), c.double())
    assert out.action.dtype == torch.float32
    apart = (out.action.double() - wide.action).norm(dim=-1) > 1e-5
    differ = (apart & wide.feasible) | (out.feasible != wide.feasible)
    # OSQP on 150 problems and on every one where the two precisions disagree
    problems = torch.cat((torch.arange(150), differ.nonzero().squeeze(1)))
    assert check_with_osqp(out, mu, g, c, problems, atol=1e-5) > 100
    assert not differ.any()
    # where infeasible, both reach the least violation (in action distance; its points can tie)
    norm = g.double().norm(dim=-1)
    worst = [((c.double() + (g.double() * a.double().unsqueeze(-2)).sum(-1)) / norm).amax(-1)
             for a in (out.action, wide.action)]
    assert (~wide.feasible).sum() > 1000 and (worst[0] - worst[1])[~wide.feasible].abs().max() < 1e-5


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_row_scale_does_not_matter(dtype):
    """Rows scaled by 1e-8, 1 or 1e8 are the same planes: the same actions and feasibility, the multipliers scaled
    by 1 / s (checked against OSQP unscaled). Rows at 1e-8 were once accepted while violated in action distance."""
    rng = np.random.default_rng(5)
    p, k = 400, 5
    g = torch.from_numpy(rng.uniform(-1.0, 1.0, (p, k, 2))).to(dtype)
    c = torch.from_numpy(rng.uniform(-1.0, 0.6, (p, k))).to(dtype)
    mu = torch.from_numpy(rng.uniform(-1.5, 1.5, (p, 2))).to(dtype)
    scale = torch.from_numpy(10.0 ** (8 * rng.integers(-1, 2, (p, k)))).to(dtype)
    out, scaled = exact_correction(mu, g, c), exact_correction(mu, g * scale.unsqueeze(-1), c * scale)
    assert check_with_osqp(out, mu, g, c, torch.arange(80), atol=1e-5) > 10
    assert 0 < out.feasible.sum() < p and torch.equal(scaled.feasible, out.feasible)
    torch.testing.assert_close(scaled.action, out.action, rtol=0, atol=1e-5 if dtype == torch.float32 else 1e-9)
    torch.testing.assert_close(scaled.multiplier * scale, out.multiplier, rtol=1e-4, atol=1e-6)
    for s in (1e-8, 1.0, 1e8):  # a_1 <= 0 at mu = (2, 0.5): the clip (1, 0.5) violates it by 0.5
        one = exact_correction(torch.tensor([2.0, 0.5], dtype=dtype), torch.tensor([[0.0, s]], dtype=dtype),
                               torch.zeros(1, dtype=dtype))
        assert one.feasible and torch.allclose(one.action, torch.tensor([1.0, 0.0], dtype=dtype), atol=1e-6), s


def test_violated_row_that_cannot_be_acted_on():
    """A violated row with g = 0 (or too small to move over the box) makes the problem infeasible whatever the
    action; the action is what the other rows give alone, as in the joint projection."""
    mu, g, c = (torch.from_numpy(t) for t in (np.random.default_rng(6).uniform(-1.5, 1.5, (300, 2)),
                                              np.random.default_rng(7).uniform(-1.0, 1.0, (300, 4, 2)),
                                              np.random.default_rng(8).uniform(-1.0, 0.3, (300, 4))))
    alone = exact_correction(mu, g, c)
    assert alone.feasible.any() and (~alone.feasible).any()
    for size in (0.0, 1e-12):
        out = exact_correction(mu, torch.cat((g, torch.full_like(g[:, :1], size)), 1),
                               torch.cat((c, torch.full_like(c[:, :1], 0.3)), 1))
        assert not out.feasible.any() and not out.multiplier.any()
        torch.testing.assert_close(out.action, alone.action, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- batching


def per_row(fn, mu, g, c):
    flat = zip(mu.reshape(-1, 2), g.reshape(-1, *g.shape[-2:]), c.reshape(-1, c.shape[-1]))
    rows = [fn(m, gk, ck) for m, gk, ck in flat]
    return [torch.stack(parts).reshape(mu.shape[:-1] + parts[0].shape) for parts in zip(*rows)]


@FAST
@given(raw_problems())
def test_batched_equals_row_by_row(problem):
    mu, g, c = problem
    for fn in (closed_form_correction, exact_correction):
        batched, looped = fn(mu, g, c), per_row(fn, mu, g, c)
        for b, l in zip(batched, looped):
            assert b.shape == l.shape
            assert torch.allclose(b.double(), l.double(), rtol=0.0, atol=1e-12)


@FAST
@given(raw_problems(), st.randoms(use_true_random=False))
def test_permutation_equivariance(problem, rnd):
    mu, g, c = problem
    n, k = mu.reshape(-1, 2).shape[0], c.shape[-1]
    rows = torch.tensor(rnd.sample(range(n), n))
    flat = (mu.reshape(n, 2), g.reshape(n, k, 2), c.reshape(n, k))
    for fn in (closed_form_correction, exact_correction):
        base, permuted = fn(*flat), fn(*(x[rows] for x in flat))
        for b, p in zip(base, permuted):
            assert torch.equal(b[rows], p)
    cols = torch.tensor(rnd.sample(range(k), k))
    base, permuted = exact_correction(*flat), exact_correction(flat[0], flat[1][:, cols], flat[2][:, cols])
    ok = base.feasible
    assert torch.equal(ok, permuted.feasible)
    assert torch.allclose(base.action[ok], permuted.action[ok], atol=1e-6)
    # An empty safe set can have several least-violating actions (the nearest to mu is
    # returned, but ties are decided by rounding): compare the violation they reach, in action distance.
    norm = flat[1].norm(dim=-1)
    unit = flat[1] / norm.clamp_min(1e-300).unsqueeze(-1), torch.where(norm > 0, flat[2] / norm.clamp_min(1e-300), -1.0)
    worst = [residual(out.action, *unit).amax(-1) for out in (base, permuted)]
    assert torch.allclose(worst[0][~ok], worst[1][~ok], atol=1e-9)


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize("fn", [closed_form_correction, exact_correction])
@pytest.mark.parametrize("name", ["mu", "g", "c"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_inputs_raise(fn, name, bad):
    args = {"mu": torch.zeros(3, 2), "g": torch.ones(3, 4, 2), "c": -torch.ones(3, 4)}
    args[name] = args[name].clone()
    args[name].view(-1)[1] = bad
    with pytest.raises(ValueError, match=f"non-finite.*{name}"):
        fn(args["mu"], args["g"], args["c"])


@pytest.mark.parametrize("fn", [closed_form_correction, exact_correction])
@pytest.mark.parametrize(
    "shapes", [((3, 2), (3, 4, 2), (3, 5)), ((3, 2), (4, 4, 2), (4, 4)), ((3, 2), (3, 4, 3), (3, 4)), ((2,), (2,), ())]
)
def test_shape_mismatch_raises(fn, shapes):
    mu, g, c = (torch.zeros(s) for s in shapes)
    with pytest.raises(ValueError, match="shape"):
        fn(mu, g, c)


def test_exact_rejects_other_dimensions_and_bad_bounds():
    with pytest.raises(ValueError, match="2-D"):
        exact_correction(torch.zeros(3), torch.zeros(1, 3), torch.zeros(1))
    with pytest.raises(ValueError, match="low"):
        exact_correction(torch.zeros(2), torch.zeros(1, 2), torch.zeros(1), low=1.0, high=-1.0)
    with pytest.raises(ValueError, match="non-finite"):
        exact_correction(torch.zeros(2), torch.zeros(1, 2), torch.zeros(1), high=float("inf"))


def test_no_constraints_and_custom_bounds():
    mu = torch.tensor([[2.0, -0.3], [0.1, 0.2]])
    action, multiplier = closed_form_correction(mu, torch.zeros(2, 0, 2), torch.zeros(2, 0))
    assert torch.equal(action, mu) and multiplier.shape == (2, 0)
    out = exact_correction(mu, torch.zeros(2, 0, 2), torch.zeros(2, 0), low=-0.5, high=0.5)
    assert torch.equal(out.action, mu.clamp(-0.5, 0.5)) and out.feasible.all()
    # a_0 + a_1 <= 0 within [0, 2] x [-2, 0]: (1.5, 1) projects onto the line at (0.25, -0.25)
    box = {"low": torch.tensor([0.0, -2.0]), "high": torch.tensor([2.0, 0.0])}
    out = exact_correction(torch.tensor([1.5, 1.0]), torch.ones(1, 2), torch.zeros(1), **box)
    assert torch.allclose(out.action, torch.tensor([0.25, -0.25])) and out.feasible
    assert torch.allclose(out.multiplier, torch.tensor([1.25]))
