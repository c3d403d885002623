"""The joint projection against a reference QP solver (OSQP), and the joint safety layer."""


import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import RandomPolicy

from solver_helpers import quiet_stdout
from safe_marl.envs import ReachEnv
from safe_marl.envs.geometry import ArenaGeometry
from safe_marl.envs.params import ArenaParams
from safe_marl.safety import AnalyticSignalModel, ConstraintModel, JointSafetyLayer, joint_projection
from safe_marl.safety._joint_active_set import _REG, _held_multipliers
from safe_marl.safety._joint_dual import _dual_active_set
from safe_marl.safety.joint import HARD_WEIGHT, SOFT_WEIGHT, joint_projection_batch_last

osqp = pytest.importorskip("osqp")
sparse = pytest.importorskip("scipy.sparse")


def _osqp(p, q, a, lo, hi, eps):
    solver = osqp.OSQP()
    solver.setup(sparse.csc_matrix(p), q, sparse.csc_matrix(a), lo, hi, verbose=False, eps_abs=eps, eps_rel=eps,
                 eps_prim_inf=1e-9, max_iter=400_000, polishing=True)
    return solver.solve()


def reference(mu, g, c, priority, low=-1.0, high=1.0):
    """The problem joint_projection defines, solved by OSQP (float64, one problem at a time).

    Rows whose value changes over the box by at most 1e-9 of ``|c_k|`` cannot be acted on and are left out. If the
    other rows and the bounds admit an action, the answer is the hard projection ``argmin |a - mu|^2 / 2 s.t.
    c + G a <= 0, low <= a <= high`` (feasible unless a left-out row has ``c > 0``). Otherwise it is the soft
    problem in slack form: ``min |a - mu|^2 / 2 + sum_k w_k s_k^2 / 2  s.t. (c_k + G_k a) / |G_k| <= s_k,
    low <= a <= high``, with ``w_k = HARD_WEIGHT`` on priority rows and ``SOFT_WEIGHT`` on the others; infeasible.

    Returns ``(x, feasible, unsolved)``: ``unsolved`` holds the soft problem's normalised rows and weights where
    OSQP stopped short of its tolerance (a few ill-conditioned soft problems); ``x`` is then only a good point.
    """
    n = mu.shape[0]
    norm = np.linalg.norm(g, axis=1)
    low, high = np.broadcast_to(low, (n,)).astype(float), np.broadcast_to(high, (n,)).astype(float)
    live = norm * np.linalg.norm(np.maximum(np.abs(low), np.abs(high))) > 1e-9 * np.abs(c)
    dead_violated = bool(((~live) & (c > 0)).any())
    gl, cl, k = g[live], c[live], int(live.sum())
    with quiet_stdout():
        res = _osqp(np.eye(n), -mu, np.vstack([gl, np.eye(n)]), np.r_[np.full(k, -np.inf), low], np.r_[-cl, high],
                    1e-11)
        if res.info.status_val in (1, 2):  # solved (to the tolerance)
            return res.x, not dead_violated, None
        gn, cn = gl / norm[live, None], cl / norm[live]
        w = np.where(priority[live], HARD_WEIGHT, SOFT_WEIGHT)
        # slack t = sqrt(w) s keeps OSQP's problem well scaled (with s itself it stalls at w = 1e8)
        a = np.block([[gn, -np.diag(1.0 / np.sqrt(w))], [np.eye(n), np.zeros((n, k))]])
        res = _osqp(np.eye(n + k), np.r_[-mu, np.zeros(k)], a, np.r_[np.full(k, -np.inf), low], np.r_[-cn, high],
                    1e-10)
    x = _soft_piece(res.x[:n], mu, gn, cn, w, low, high)
    return x, False, (gn, cn, w) if res.info.status_val not in (1, 2) else None


def _soft_piece(x, mu, g, c, w, low, high):
    """Finish OSQP's soft solution exactly: the objective is quadratic on the piece (rows violated, bounds held)
    that ``x`` lies on; solve that piece's stationarity, keep it while the objective falls, until it settles."""
    def objective(z):
        return 0.5 * np.sum((z - mu) ** 2) + 0.5 * np.sum(w * np.maximum(c + g @ z, 0.0) ** 2)

    x = np.clip(x, low, high)  # OSQP's bounds hold only to its tolerance
    for _ in range(20):
        act = (c + g @ x > 0).astype(float)
        grad = x - mu + g.T @ (w * act * (c + g @ x))
        held = ((x <= low) & (grad > 0)) | ((x >= high) & (grad < 0))
        f = ~held
        h = np.eye(len(x)) + (g.T * (w * act)) @ g
        rhs = mu - g.T @ (w * act * c)
        new = x.copy()
        new[f] = np.linalg.solve(h[np.ix_(f, f)], rhs[f] - h[np.ix_(f, held)] @ x[held])
        new = np.clip(new, low, high)
        if objective(new) > objective(x) or np.abs(new - x).max() < 1e-14:
            break
        x = new
    return x


def joint_rows(n_agents, batch, gen):
    """Arena problems: the analytic model's rows at random (also overlapping) positions, uniform proposals."""
    layer = JointSafetyLayer(AnalyticSignalModel("rgsm", n_agents, 0.01))
    pos = torch.rand(batch, n_agents, 2, generator=gen, dtype=torch.float64) * 0.9 + 0.05
    state = torch.cat((pos, torch.zeros_like(pos)), -1)
    signals = ArenaGeometry(ArenaParams(n_agents=n_agents)).signals(pos.float()).double()
    g, c = layer.rows(*layer.model(state), signals)
    mu = torch.rand(batch, 2 * n_agents, generator=gen, dtype=torch.float64) * 2.4 - 1.2
    return mu, g, c, layer.priority


def random_rows(n_agents, batch, gen):
    """Learned-like problems: dense, sparse or zero rows coupling all coordinates, signals near the boundary."""
    n, m = 2 * n_agents, 4 * n_agents + 2 * n_agents * (n_agents - 1)
    mask = torch.rand(batch, m, n, generator=gen, dtype=torch.float64) < 0.6
    g = torch.randn(batch, m, n, generator=gen, dtype=torch.float64) * 0.01 * mask
    c = torch.rand(batch, m, generator=gen, dtype=torch.float64) * 0.025 - 0.02
    mu = (torch.rand(batch, n, generator=gen, dtype=torch.float64) * 2 - 1) * 1.5
    priority = torch.zeros(m, dtype=torch.bool)
    priority[: 4 * n_agents] = True
    return mu, g, c, priority


def matches_reference(out, mu, g, c, priority, low=-1.0, high=1.0, name="") -> dict:
    """Assert that each problem of ``out = joint_projection(mu, g, c, priority, low, high)`` (inputs of either
    precision) agrees with :func:`reference`; returns how many were feasible, infeasible and unsolved."""
    counts = {True: 0, False: 0, "unsolved": 0}
    low, high = (np.array(np.broadcast_to(np.asarray(b, dtype=float), mu.shape)) for b in (low, high))
    assert ((out.action >= torch.from_numpy(low)) & (out.action <= torch.from_numpy(high))).all()
    for p in range(mu.shape[0]):
        mu_p, ours = mu[p].double().numpy(), out.action[p].double().numpy()
        x, feasible, unsolved = reference(mu_p, g[p].double().numpy(), c[p].double().numpy(), priority.numpy(),
                                          low[p], high[p])
        assert bool(out.feasible[p]) == feasible, (name, p)
        counts[feasible] += 1
        if unsolved is None:
            np.testing.assert_allclose(ours, x, atol=1e-5, rtol=0, err_msg=f"{name} {p}")
        else:  # the reference stalled: ours must be at least as good on the soft objective
            gn, cn, w = unsolved

            def obj(z, mu_p=mu_p, gn=gn, cn=cn, w=w):
                return 0.5 * np.sum((z - mu_p) ** 2) + 0.5 * np.sum(w * np.maximum(cn + gn @ z, 0) ** 2)

            assert obj(ours) <= obj(x) * (1 + 1e-9) + 1e-12, (name, p)
            counts["unsolved"] += 1
    return counts


def check_against_reference(cases, seed):
    gen = torch.Generator().manual_seed(seed)
    counts = {True: 0, False: 0, "unsolved": 0}
    for make, n_agents, batch in cases:
        mu, g, c, priority = make(n_agents, batch, gen)
        out = joint_projection(mu, g, c, priority)
        for key, value in matches_reference(out, mu, g, c, priority, -1.0, 1.0, f"{make.__name__} {n_agents}").items():
            counts[key] += value
    total = counts[True] + counts[False]
    assert min(counts[True], counts[False]) > 0.1 * total, counts  # both kinds are really tested
    assert counts["unsolved"] < 0.02 * total, counts
    return counts


def test_matches_reference_solver_on_feasible_and_infeasible_problems():
    cases = [(make, n, 50) for make in (joint_rows, random_rows) for n in (1, 2, 3, 4)]
    check_against_reference(cases, seed=0)


@pytest.mark.slow
def test_matches_reference_solver_on_ten_thousand_problems():
    cases = [(make, n, 750) for make in (joint_rows, random_rows) for n in (1, 2, 3, 4, 5, 6, 8)]  # 10,500
    check_against_reference(cases, seed=1)


@pytest.mark.parametrize(("n", "m"), [(4, 2), (4, 3), (6, 2), (6, 5), (8, 3)])
def test_fewer_rows_than_actions_against_reference(n, m):
    """m < n rows, feasible and not, with per-problem bounds that bind: the last resort (the dual active set) once
    took its bounds' blocking steps from an m-row tensor and failed the whole batch."""
    gen = torch.Generator().manual_seed(10 * n + m)
    batch = 40
    g = torch.randn(batch, m, n, generator=gen, dtype=torch.float64)
    c = torch.rand(batch, m, generator=gen, dtype=torch.float64) * 2 - 1.5
    gap = torch.rand(batch // 2, generator=gen, dtype=torch.float64) * 0.9 + 0.1
    g[::2, 1], c[::2, 1] = -g[::2, 0], -c[::2, 0] + gap * g[::2, 0].norm(dim=-1)  # rows 0 and 1 contradict
    mu = torch.rand(batch, n, generator=gen, dtype=torch.float64) * 3 - 1.5
    low = -torch.rand(batch, n, generator=gen, dtype=torch.float64) * 0.7 - 0.3
    high = torch.rand(batch, n, generator=gen, dtype=torch.float64) * 0.7 + 0.3
    priority = torch.zeros(m, dtype=torch.bool)  # (a priority row 0 can make Newton crawl: see the report of #22)
    out = joint_projection(mu, g, c, priority, low=low, high=high)
    counts = matches_reference(out, mu, g, c, priority, low.numpy(), high.numpy(), f"n={n} m={m}")
    assert counts[False] >= batch // 2 and counts[True] >= batch // 4, counts
    bound = (out.action - low).abs().lt(1e-12) | (out.action - high).abs().lt(1e-12)
    assert bound[out.feasible].any(-1).float().mean() > 0.5  # the bounds bind


def test_contradictory_pair_with_more_actions_than_rows():
    """The issue's case: a0 >= 0.5 and a0 <= -0.5 with 4 actions is infeasible; the soft solution splits them."""
    mu = torch.zeros(1, 4, dtype=torch.float64)
    g = torch.tensor([[[-1.0, 0, 0, 0], [1.0, 0, 0, 0]]], dtype=torch.float64)
    out = joint_projection(mu, g, torch.tensor([[0.5, 0.5]], dtype=torch.float64))
    assert not out.feasible.item() and out.action.abs().max() < 1e-9
    torch.testing.assert_close(out.multiplier, torch.full((1, 2), 0.5 * SOFT_WEIGHT, dtype=torch.float64))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_row_scale_does_not_matter(dtype):
    """Each row scaled by 1e-8, 1 or 1e8 defines the same planes, hence the same answer (the multipliers scale by
    1 / s, so G^T lambda stays); the unscaled problems are checked against OSQP. Rows at 1e-8 once passed the
    screen violated, and rows 1e-16 below the largest were taken as zero."""
    gen = torch.Generator().manual_seed(11)
    for make, n_agents in ((joint_rows, 2), (random_rows, 3)):
        mu, g, c, priority = (t.to(dtype) if t.is_floating_point() else t for t in make(n_agents, 30, gen))
        scale = (10.0 ** (8 * torch.randint(-1, 2, c.shape, generator=gen))).to(dtype)
        out = joint_projection(mu, g, c, priority)
        scaled = joint_projection(mu, g * scale.unsqueeze(-1), c * scale, priority)
        counts = matches_reference(out, mu, g, c, priority, -1.0, 1.0, make.__name__)
        assert min(counts[True], counts[False]) >= 3, counts
        assert torch.equal(scaled.feasible, out.feasible)
        torch.testing.assert_close(scaled.action, out.action, atol=1e-5 if dtype == torch.float32 else 1e-9, rtol=0)
        # G^T lambda (duplicate rows share their multiplier in any split): the pull on the action is the same, to
        # the rounding of its terms (soft multipliers reach 1e6 and cancel)
        terms = [lam.unsqueeze(-1) * rows for lam, rows in ((out.multiplier, g),
                                                              (scaled.multiplier, g * scale.unsqueeze(-1)))]
        size = terms[0].abs().sum(-2) + terms[1].abs().sum(-2) + 1.0
        rel = 1e-5 if dtype == torch.float32 else 1e-7  # a soft multiplier is w r, w up to 1e8: rounding grows
        assert ((terms[1].sum(-2) - terms[0].sum(-2)).abs() <= rel * size).all()
    # the case: a0 + a1 <= 0 at 1e-8 scale, violated by 0.71 in action distance at mu = (0.5, 0.5)
    for s in (1e-8, 1.0, 1e8):
        out = joint_projection(torch.tensor([[0.5, 0.5]], dtype=dtype), torch.full((1, 1, 2), s, dtype=dtype),
                               torch.zeros(1, 1, dtype=dtype))
        assert out.feasible.item() and out.action.abs().max() < 1e-6, s


def test_violated_row_that_cannot_be_acted_on_leaves_the_others_projection():
    """As the module docstring says: a violated row with G_k = 0 makes the problem infeasible, and the action is
    what the other rows give alone (their hard projection where they admit one, else their soft solution)."""
    gen = torch.Generator().manual_seed(12)
    mu, g, c, priority = random_rows(2, 80, gen)
    alone = joint_projection(mu, g, c, priority)
    assert alone.feasible.any() and (~alone.feasible).any()
    for scale in (0.0, 1e-12):  # exactly zero, or too small to move the row over the box
        g_dead = torch.cat((g, torch.full_like(g[:, :1], scale)), 1)
        out = joint_projection(mu, g_dead, torch.cat((c, torch.full_like(c[:, :1], 0.3)), 1),
                               torch.cat((priority, torch.tensor([True]))))
        assert not out.feasible.any()
        torch.testing.assert_close(out.action, alone.action, rtol=0, atol=1e-12)


def test_float32_arena_rows_with_duplicates_against_reference():
    """Float32 arena rows, each pair's separation row twice (no dedupe): the same answers as OSQP's."""
    gen = torch.Generator().manual_seed(13)
    for n_agents in (2, 3):
        mu, g, c, priority = (t.float() if t.is_floating_point() else t for t in joint_rows(n_agents, 30, gen))
        out = joint_projection(mu, g, c, priority)
        assert out.action.dtype == torch.float32
        counts = matches_reference(out, mu, g, c, priority, -1.0, 1.0, f"float32 {n_agents}")
        assert min(counts[True], counts[False]) >= 3, counts


@pytest.mark.parametrize("most", [0, 1, 3])
def test_held_multipliers_equal_the_full_gram_solve(most):
    """The closed forms (one and two held rows) and the LU block equal one LU solve of the whole padded system."""
    gen = torch.Generator().manual_seed(most)
    m, n, p = 10, 4, 300
    g = torch.randn(m, n, p, generator=gen, dtype=torch.float64)
    g[1] = g[0]  # a duplicate row (each agent's copy of a pair's row): the ridge alone keeps the Gram regular
    c, mu = torch.randn(m, p, generator=gen, dtype=torch.float64), torch.randn(n, p, generator=gen, dtype=torch.float64)
    c[1] = c[0]
    act = torch.zeros(m, p, dtype=torch.float64)
    for j in range(p):  # up to `most` generic rows (independent: most < n), and the duplicate pair now and then
        rows = 2 + torch.randperm(m - 2, generator=gen)[: int(torch.randint(0, most + 1, (1,), generator=gen))]
        act[rows, j] = 1.0
        act[:2, j] = float(j % 3 == 0)
    lam = _held_multipliers(g, c, mu, act)
    gf, cf = g.permute(2, 0, 1), c.T  # the reference on the full m x m system, as the solver once did
    on = act.T
    gram = (gf @ gf.transpose(1, 2)) * on.unsqueeze(-1) * on.unsqueeze(-2) + torch.diag_embed(1.0 - on + _REG)
    rhs = on * (cf + (gf @ mu.T.unsqueeze(-1)).squeeze(-1))
    ref = torch.linalg.solve(gram, rhs.unsqueeze(-1)).squeeze(-1) * on
    # the ridge makes a duplicate pair's split ill-conditioned; what moves the action is G^T lam
    torch.testing.assert_close((g * lam.unsqueeze(1)).sum(0), (g * ref.T.unsqueeze(1)).sum(0), rtol=0, atol=1e-6)
    single = act[1] + act[0] < 2  # problems without both copies of the duplicate: the multipliers themselves
    torch.testing.assert_close(lam[:, single], ref.T[:, single], rtol=1e-9, atol=1e-9)
    assert (lam[act == 0] == 0).all()


def test_dual_active_set_finds_every_feasible_projection():
    """The solver's last resort, run on whole batches: where the projection is feasible it finds the same a*."""
    gen = torch.Generator().manual_seed(4)
    for make, n_agents in ((joint_rows, 2), (joint_rows, 3), (random_rows, 2), (random_rows, 3)):
        mu, g, c, priority = make(n_agents, 150, gen)
        out = joint_projection(mu, g, c, priority)
        norm = g.norm(dim=-1)
        gn, cn = g / norm.clamp_min(1e-300).unsqueeze(-1), torch.where(norm > 0, c / norm.clamp_min(1e-300), -1.0)
        last = lambda t: t.movedim(0, -1).contiguous()  # noqa: E731  (batch-last)
        bound = torch.ones(mu.shape[-1], 1, dtype=torch.float64)
        x, _, ok = _dual_active_set(last(mu), last(gn), last(cn), -bound, bound, 1e-7, 4 * (c.shape[-1] + mu.shape[-1]))
        assert out.feasible.sum() > 20 and ok[out.feasible].all(), make.__name__
        torch.testing.assert_close(x.T[out.feasible], out.action[out.feasible], rtol=0, atol=1e-9)


def test_hard_solution_is_feasible_optimal_and_keeps_safe_proposals():
    gen = torch.Generator().manual_seed(3)
    mu, g, c, priority = joint_rows(3, 200, gen)
    out = joint_projection(mu, g, c, priority)
    ok = out.feasible
    assert ok.any() and (~ok).any()
    r = c + (g @ out.action.unsqueeze(-1)).squeeze(-1)
    assert (r[ok] <= 1e-9).all()
    # KKT stationarity with the reported multipliers on the free coordinates
    grad = out.action - mu + (g.transpose(1, 2) @ out.multiplier.unsqueeze(-1)).squeeze(-1)
    free = (out.action.abs() < 1 - 1e-9) & ok.unsqueeze(-1)
    assert grad[free].abs().max() < 1e-7 and (out.multiplier >= 0).all()
    safe = torch.full_like(c, -1.0)
    again = joint_projection(mu.clamp(-1, 1), g, safe, priority)
    assert torch.equal(again.action, mu.clamp(-1, 1)) and again.feasible.all() and (again.multiplier == 0).all()


def test_box_rows_win_over_separation_when_infeasible():
    # one axis, two agents: agent 0 must go right (box: x0 >= 0.5) and left (separation: x0 <= -0.5 + x1, x1 fixed)
    mu = torch.zeros(1, 2, dtype=torch.float64)
    g = torch.tensor([[[-1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]], dtype=torch.float64)
    c = torch.tensor([[0.5, 0.5, 0.0, 0.0]], dtype=torch.float64)  # x0 >= 0.5; x0 <= -0.5; x1 = 0
    priority = torch.tensor([True, False, False, False])
    out = joint_projection(mu, g, c, priority)
    assert not out.feasible.item()
    assert abs(out.action[0, 0].item() - 0.5) < 1e-3  # the box row holds (within soft/hard weight = 1e-4)
    swapped = joint_projection(mu, g, c, ~priority)
    assert abs(swapped.action[0, 0].item() + 0.5) < 1e-3


def test_bad_inputs_raise():
    mu, g, c = torch.zeros(2, 4), torch.zeros(2, 6, 4), torch.zeros(2, 6)
    with pytest.raises(ValueError, match="shape mismatch"):
        joint_projection(mu, g, c[:, :5])
    with pytest.raises(ValueError, match="non-finite values in g"):
        joint_projection(mu, g.fill_(float("nan")), c)
    with pytest.raises(ValueError, match="priority must have shape"):
        joint_projection(mu, torch.ones(2, 6, 4), torch.ones(2, 6), torch.zeros(5, dtype=torch.bool))
    with pytest.raises(ValueError, match="soft_weight"):
        joint_projection(mu, torch.zeros(2, 6, 4), c, soft_weight=0.0)


def test_batch_last_entry_is_the_same_solver():
    """The layer's batch-last entry gives exactly what the batch-first one does, bounds per problem included."""
    gen = torch.Generator().manual_seed(7)
    mu, g, c, priority = random_rows(3, 200, gen)
    low = -torch.rand(200, 6, generator=gen, dtype=torch.float64) * 0.5 - 0.5
    first = joint_projection(mu, g, c, priority, low=low, high=0.8)
    last = joint_projection_batch_last(mu.T.contiguous(), g.permute(1, 2, 0).contiguous(), c.T.contiguous(),
                                       priority, low=low.T.contiguous(), high=0.8)
    assert torch.equal(last.action.T, first.action) and torch.equal(last.multiplier.T, first.multiplier)
    assert torch.equal(last.feasible, first.feasible) and (~first.feasible).any() and first.feasible.any()
    with pytest.raises(ValueError, match=r"low of shape \(200, 6\): expected \(6, 1\) or \(6, 200\)"):
        joint_projection_batch_last(mu.T, g.permute(1, 2, 0), c.T, priority, low=low)
    with pytest.raises(ValueError, match="expected \\(n, P\\), \\(m, n, P\\), \\(m, P\\)"):
        joint_projection_batch_last(mu, g, c)


@pytest.mark.parametrize("n_agents", [1, 2, 3, 5, 8])
def test_analytic_rows_equal_the_generic_assembly(n_agents):
    state = torch.rand(6, n_agents, 4)
    state[0, :, 0] = 0.5  # ties: sign(0) conventions must agree
    constraint = torch.rand(6, n_agents, 4 + 2 * (n_agents - 1))
    for dedupe in (False, True):
        layer = JointSafetyLayer(AnalyticSignalModel("rgsm", n_agents, 0.01), dedupe=dedupe)
        (g, c), generic = layer.analytic_rows(state, constraint), layer.rows(*layer.model(state), constraint)
        assert g.shape == (layer.keep.numel(), 2 * n_agents, 6) and c.shape == (layer.keep.numel(), 6)  # batch-last
        torch.testing.assert_close((g.permute(2, 0, 1), c.T), generic, rtol=0, atol=0)
    # each agent's copy of a pair's separation row is the same joint row
    full = JointSafetyLayer(AnalyticSignalModel("rgsm", n_agents, 0.01))
    g_all, _ = full.rows(*full.model(state), constraint)
    dedup = JointSafetyLayer(AnalyticSignalModel("rgsm", n_agents, 0.01), dedupe=True)
    torch.testing.assert_close(g_all, g_all[:, dedup.keep][:, dedup.row_of])


def test_layer_keys_learned_model_and_validation():
    n, k = 3, 8
    layer = JointSafetyLayer(ConstraintModel("rgsm", n, k))
    td = TensorDict({"agents": {"action": torch.rand(5, 7, n, 2) * 2 - 1, "state": torch.rand(5, 7, n, 4),
                                "constraint": torch.rand(5, 7, n, k) * 0.02 - 0.015}}, batch_size=(5, 7))
    mu = td["agents", "action"].clone()
    out = layer(td)
    assert out["agents", "action"].shape == mu.shape and torch.equal(out["agents", "action_proposed"], mu)
    assert out["agents", "safety", "multiplier"].shape == (5, 7, n, k)
    assert out["agents", "safety", "infeasible"].shape == (5, 7, n, 1)
    inf = out["agents", "safety", "infeasible"]
    assert (inf == inf[..., :1, :]).all()  # the env's flag on every agent
    torch.testing.assert_close(out["agents", "safety", "correction"], (out["agents", "action"] - mu).norm(dim=-1,
                                                                                                          keepdim=True))
    with pytest.raises(ValueError, match="rival-gnostic model"):
        JointSafetyLayer(ConstraintModel("rsgsm", n, k))
    td["agents", "state"][0, 0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="non-finite"):
        layer(td)


def test_agent_permutation_equivariance():
    n = 3
    layer = JointSafetyLayer(AnalyticSignalModel("rgsm", n, 0.01), dedupe=True)
    pos = torch.rand(50, n, 2) * 0.8 + 0.1
    state = torch.cat((pos, torch.zeros_like(pos)), -1)
    signals = ArenaGeometry(ArenaParams(n_agents=n)).signals(pos)
    mu = torch.rand(50, n, 2) * 2 - 1
    a, _, inf = layer.correct(mu, state, signals)
    perm = torch.tensor([2, 0, 1])
    signals_p = ArenaGeometry(ArenaParams(n_agents=n)).signals(pos[:, perm])
    pa, _, pinf = layer.correct(mu[:, perm], state[:, perm], signals_p)
    torch.testing.assert_close(pa, a[:, perm], atol=1e-5, rtol=0)
    assert torch.equal(pinf, inf[:, perm])


@pytest.mark.parametrize("n_agents", [2, 4])
def test_analytic_joint_layer_keeps_a_random_actor_safe(n_agents):
    env = ReachEnv(n_agents=n_agents, num_envs=32, seed=0)
    layer = JointSafetyLayer(AnalyticSignalModel("rgsm", n_agents, env.params.dt), dedupe=True)
    data = env.rollout(60, TensorDictSequential(RandomPolicy(env.full_action_spec), layer), break_when_any_done=False)
    assert int(data["next", "terminated"].sum()) == 0
    assert data["next", "agents", "constraint"].max() < 1e-3


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_same_result_on_gpu():
    gen = torch.Generator().manual_seed(5)
    mu, g, c, priority = joint_rows(4, 300, gen)
    cpu = joint_projection(mu, g, c, priority)
    gpu = joint_projection(mu.cuda(), g.cuda(), c.cuda(), priority.cuda())
    torch.testing.assert_close(gpu.action.cpu(), cpu.action, atol=1e-7, rtol=0)
    assert torch.equal(gpu.feasible.cpu(), cpu.feasible)
