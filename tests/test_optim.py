"""Tests of jaxmotion.optim: L-BFGS, gradient descent, particle optimizer, the parallel line search.

References: scipy.optimize L-BFGS-B (tight tolerances) on Rosenbrock, random convex quadratics,
mixed quadratic+Rosenbrock problems and box-constrained ones; analytic minima; a textbook numpy
two-loop recursion; a numpy transcription of the particle update equations.

Accuracy comparisons run in float64 (x64 switched on for this module only); a float32 batch checks
the production dtype. Jitted solvers are shared through module-scoped fixtures.
"""

from __future__ import annotations

import contextlib
import ctypes
import os

import numpy as np
import pytest
import scipy.optimize

import jax
import jax.numpy as jnp

from jaxmotion.optim import (CONVERGED, MAX_ITERATIONS, NONFINITE, GradientDescentConfig, LBFGSConfig,
                             ParticleConfig, Status, gradient_descent_minimize, lbfgs_direction,
                             lbfgs_init, lbfgs_minimize, lbfgs_step, line_search, particle_init,
                             particle_minimize, particle_shift, particle_update, select_step)


@pytest.fixture(scope="module", autouse=True)
def _float64_for_this_module():
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)


# ----------------------------------------------------------------------------------------------
# problems


def rosen(x):
    return jnp.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2)


def mixed(x, a, c, r):
    """0.5 (x - c)^T A (x - c) + r * rosenbrock(x): convex quadratics (r = 0) to Rosenbrock-like."""
    d = x - c
    return 0.5 * d @ (a @ d) + r * rosen(x)


N_DIM, N_BATCH = 6, 100


def make_batch(seed=0):
    rng = np.random.default_rng(seed)
    a, c, r, lo, hi, x0 = [], [], [], [], [], []
    for i in range(N_BATCH):
        q, _ = np.linalg.qr(rng.normal(size=(N_DIM, N_DIM)))
        eig = np.logspace(0, rng.uniform(0, 3), N_DIM)  # condition numbers 1 .. 1e3
        a.append(q @ np.diag(eig) @ q.T)
        c.append(rng.uniform(-2, 2, N_DIM))
        r.append([0.0, 0.0, 0.05, 1.0][i % 4])
        if i % 2:  # box constrained, several bounds active at the optimum
            lo.append(rng.uniform(-1.0, 0.0, N_DIM))
            hi.append(rng.uniform(0.3, 1.5, N_DIM))
        else:
            lo.append(np.full(N_DIM, -np.inf))
            hi.append(np.full(N_DIM, np.inf))
        x0.append(rng.uniform(-1.5, 1.5, N_DIM))
    return tuple(np.array(v) for v in (x0, a, c, r, lo, hi))


def mixed_numpy(x, a, c, r):
    """`mixed` and its gradient in numpy (fast callbacks for scipy; no BLAS calls, whose thread
    pool makes 6x6 products slow on a busy machine)."""
    d = x - c
    u = x[1:] - x[:-1] ** 2
    g = np.einsum("ij,j->i", a, d)
    f = 0.5 * np.dot(d, g) + r * np.sum(100 * u ** 2 + (1 - x[:-1]) ** 2)
    g[1:] += r * 200 * u
    g[:-1] += r * (-400 * u * x[:-1] - 2 * (1 - x[:-1]))
    return f, g


@contextlib.contextmanager
def single_thread_blas():
    """scipy's L-BFGS-B calls OpenBLAS on 6-vectors; on a busy 2-core machine its thread pool makes
    each call ~100x slower. Pin the loaded OpenBLAS builds to one thread meanwhile (best effort)."""
    restore = []
    try:
        paths = {line.split()[-1] for line in open(f"/proc/{os.getpid()}/maps") if "openblas" in line}
        for path in paths:
            lib = ctypes.CDLL(path)
            for suffix in ("64_", ""):
                get = getattr(lib, f"scipy_openblas_get_num_threads{suffix}", None)
                put = getattr(lib, f"scipy_openblas_set_num_threads{suffix}", None)
                if get is not None and put is not None:
                    restore.append((put, get()))
                    put(1)
    except OSError:
        pass
    try:
        yield
    finally:
        for put, n in restore:
            put(n)


def scipy_reference(x0, a, c, r, lo, hi):
    with single_thread_blas():
        return _scipy_reference(x0, a, c, r, lo, hi)


def _scipy_reference(x0, a, c, r, lo, hi):
    xs, fs = [], []
    for i in range(len(x0)):
        bounds = None if np.all(np.isinf(lo[i])) else list(zip(lo[i], hi[i]))
        res = scipy.optimize.minimize(mixed_numpy, x0[i], args=(a[i], c[i], r[i]), jac=True, method="L-BFGS-B",
                                      bounds=bounds, options=dict(ftol=1e-14, gtol=1e-9, maxiter=20000))
        xs.append(res.x)
        fs.append(res.fun)
    return np.array(xs), np.array(fs)


@pytest.fixture(scope="module")
def batch():
    return make_batch()


@pytest.fixture(scope="module")
def reference(batch):
    return scipy_reference(*batch)


TIGHT = dict(max_iterations=3000, gradient_tol=1e-9, cost_delta_tol=1e-15)


def batch_solver(config):
    return jax.jit(jax.vmap(lambda x0, a, c, r, lo, hi: lbfgs_minimize(mixed, x0, a, c, r, config=config,
                                                                       lower=lo, upper=hi)))


def batch_solver_with_state(config):
    return jax.jit(jax.vmap(lambda x0, a, c, r, lo, hi: lbfgs_minimize(
        mixed, x0, a, c, r, config=config, lower=lo, upper=hi, return_state=True)))


@pytest.fixture(scope="module")
def armijo_batch(batch):
    """(result, final state) of the default (Armijo) solver on the whole batch: one while_loop."""
    return batch_solver_with_state(LBFGSConfig(**TIGHT))(*batch)


def assert_matches_reference(result, reference, batch, *, vtol, xtol, gtol):
    """Every problem ends at a box-KKT point no worse than scipy's; where both found the same local
    minimum (all but a few r = 1 Rosenbrock mixtures, which have several) the points agree."""
    x_ref, f_ref = reference
    x, f = np.asarray(result.x, np.float64), np.asarray(result.value, np.float64)
    x0, a, c, r, lo, hi = batch
    lo, hi = (np.asarray(b, result.x.dtype).astype(np.float64) for b in (lo, hi))  # bounds as solved
    assert np.all(x >= lo) and np.all(x <= hi), "bounds violated"
    scale = 1.0 + np.abs(f_ref)
    assert np.all(f <= f_ref + vtol * scale), f"worse than scipy: {np.max((f - f_ref) / scale):.2e}"
    g = np.asarray(jax.vmap(jax.grad(mixed))(jnp.asarray(x), a, c, r))
    pg = np.where(((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0)), 0.0, g)
    assert np.abs(pg).max() < gtol, f"not a KKT point: |projected grad| {np.abs(pg).max():.2e}"
    same = np.abs(f - f_ref) <= vtol * scale
    assert np.all(same | (r == 1.0)) and same.sum() >= len(f) - 3, np.nonzero(~same)[0]
    err_x = np.abs(x - x_ref).max(axis=1)[same]
    assert err_x.max() < xtol, f"worst x error {err_x.max():.2e}"


# ----------------------------------------------------------------------------------------------
# L-BFGS against scipy


@pytest.mark.parametrize("n", [2, 20])
def test_rosenbrock_matches_scipy(n):
    x0 = np.tile([-1.2, 1.0], n // 2)
    r = jax.jit(lambda x0: lbfgs_minimize(rosen, x0, config=LBFGSConfig(**TIGHT)))(x0)
    f, g = jax.jit(rosen), jax.jit(jax.grad(rosen))
    ref = scipy.optimize.minimize(lambda x: float(f(x)), x0, jac=lambda x: np.asarray(g(x)),
                                  method="L-BFGS-B", options=dict(ftol=1e-15, gtol=1e-10, maxiter=20000))
    assert int(r.status) == CONVERGED, Status.name(r.status)
    np.testing.assert_allclose(np.asarray(r.x), ref.x, atol=1e-5)
    np.testing.assert_allclose(np.asarray(r.x), np.ones(n), atol=1e-5)
    assert float(r.value) < 1e-10


def test_batch_of_100_mixed_problems_matches_scipy(batch, reference, armijo_batch):
    """Convex quadratics, Rosenbrock mixtures, boxed and free, all in one vmapped call."""
    r = armijo_batch[0]
    assert r.x.shape == (N_BATCH, N_DIM)
    assert np.all(np.asarray(r.status) == CONVERGED)
    assert_matches_reference(r, reference, batch, vtol=1e-9, xtol=1e-4, gtol=1e-5)
    # unconstrained convex quadratics: the analytic minimum is c
    x0, a, c, rr, lo, hi = batch
    quad = (rr == 0) & np.all(np.isinf(lo), axis=1)
    assert quad.sum() >= 20
    np.testing.assert_allclose(np.asarray(r.x)[quad], c[quad], atol=1e-6)
    # some box-constrained optima sit on their bounds (the projection is exercised)
    on_bound = np.isclose(np.asarray(r.x), lo) | np.isclose(np.asarray(r.x), hi)
    assert on_bound.sum() > 50


@pytest.mark.parametrize("mode", ["wolfe", "strong_wolfe"])
def test_wolfe_modes_match_scipy(batch, reference, mode):
    r = batch_solver(LBFGSConfig(line_search=mode, **TIGHT))(*batch)
    assert np.all(np.asarray(r.status) == CONVERGED)
    assert_matches_reference(r, reference, batch, vtol=1e-9, xtol=1e-4, gtol=1e-5)


def test_trial_gradients_default_follows_the_backend(monkeypatch):
    """trial_gradients=None: values first for Armijo on the CPU (flop-bound), every trial's gradient
    on a GPU (launch-bound) and for the Wolfe modes anywhere; an explicit bool always wins."""
    from jaxmotion.optim import descent

    assert jax.default_backend() == "cpu"
    assert not descent.trial_gradients(LBFGSConfig()) and descent.trial_gradients(LBFGSConfig(line_search="wolfe"))
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert descent.trial_gradients(LBFGSConfig()) and descent.trial_gradients(GradientDescentConfig())
    assert not descent.trial_gradients(LBFGSConfig(trial_gradients=False))


def test_values_first_line_search_takes_the_same_steps(batch, reference, armijo_batch):
    """The Armijo default evaluates values at the trials and the gradient at the chosen one only
    (trial_gradients=None -> False); with every trial's gradient (True) the solver takes the same
    steps: the same statuses, points and (up to rounding) iteration counts on the mixed batch."""
    assert LBFGSConfig().line_search == "armijo" and LBFGSConfig().trial_gradients is None
    full, full_state = batch_solver_with_state(LBFGSConfig(trial_gradients=True, **TIGHT))(*batch)
    first = armijo_batch[0]
    np.testing.assert_array_equal(np.asarray(full.status), np.asarray(first.status))
    assert_matches_reference(full, reference, batch, vtol=1e-9, xtol=1e-4, gtol=1e-5)
    same_min = np.abs(np.asarray(full.value) - np.asarray(first.value)) <= 1e-9 * (1 + np.abs(np.asarray(full.value)))
    assert same_min.sum() >= N_BATCH - 3
    np.testing.assert_allclose(np.asarray(full.x)[same_min], np.asarray(first.x)[same_min], atol=1e-6)
    iters_full, iters_first = np.asarray(full.iterations), np.asarray(first.iterations)
    assert np.mean(iters_full == iters_first) > 0.5 and np.median(np.abs(iters_full - iters_first)) <= 1
    # the trials' values come from the objective itself, not from the value-and-grad function (a
    # custom_vjp's forward rule, e.g. a kernel that also writes gradients): counted at trace time
    traced = []

    def vg(x):
        traced.append(1)
        return jax.value_and_grad(rosen)(x)
    jax.make_jaxpr(lambda x0: lbfgs_minimize(rosen, x0, config=LBFGSConfig(max_iterations=3),
                                             value_and_grad_fn=vg))(jnp.zeros(4))
    assert len(traced) == 2  # the start and the chosen trial; the K trials called `rosen`
    # the Wolfe tests need every trial's gradient
    with pytest.raises(ValueError, match="trial_gradients=False needs line_search='armijo'"):
        LBFGSConfig(line_search="wolfe", trial_gradients=False)
    with pytest.raises(ValueError, match="trial_gradients must be None or a bool"):
        GradientDescentConfig(trial_gradients="yes")


def test_float32_batch(batch, reference):
    x0, a, c, rr, lo, hi = (np.asarray(v, np.float32) for v in batch)
    cfg = LBFGSConfig(max_iterations=500, gradient_tol=1e-4, cost_delta_tol=1e-7)
    r = batch_solver(cfg)(x0, a, c, rr, lo, hi)
    assert r.x.dtype == jnp.float32 and r.value.dtype == jnp.float32
    assert_matches_reference(r, reference, batch, vtol=2e-4, xtol=5e-2, gtol=0.5)  # f32: sqrt(eps |f| lambda_max)


def test_converged_problems_stop_changing(batch, armijo_batch):
    """Per-problem termination: in the vmapped while_loop each problem keeps the iteration count at
    which it converged (easy and hard problems share the batch), and a fixed-iteration scan of the
    step leaves a converged state bitwise unchanged while the other problems move on."""
    while_result, while_state = armijo_batch
    iters = np.asarray(while_result.iterations)
    assert iters.min() < iters.max() // 4
    np.testing.assert_array_equal(np.asarray(while_state.iteration), iters)
    tight = {k: v for k, v in TIGHT.items() if k != "max_iterations"}
    fixed = LBFGSConfig(max_iterations=int(iters.max()) + 3, fixed_iterations=True, **tight)

    @jax.jit
    def trace(x0, a, c, rr, lo, hi):
        def one(x0, a, c, rr, lo, hi):
            st = lbfgs_init(x0, mixed, a, c, rr, config=fixed, lower=lo, upper=hi)

            def body(s, _):
                s = lbfgs_step(s, mixed, a, c, rr, config=fixed, lower=lo, upper=hi)
                return s, (s.x, s.best_x, s.value, s.s, s.status, s.iteration)
            return jax.lax.scan(body, st, None, length=fixed.max_iterations)[1]
        return jax.vmap(one)(x0, a, c, rr, lo, hi)

    xs, best, values, sbuf, status, it = (np.asarray(v) for v in trace(*batch))
    for p in range(N_BATCH):
        k = np.nonzero(status[p] == CONVERGED)[0][0]
        assert it[p, k] == iters[p], f"problem {p}: while_loop and fixed-iteration scan disagree"
        for arr in (xs, best, values, sbuf, it):
            assert np.array_equal(arr[p, k:], np.broadcast_to(arr[p, k], arr[p, k:].shape))
        np.testing.assert_allclose(xs[p, k], np.asarray(while_state.x)[p], rtol=0, atol=1e-12)
    fast, slow = iters.argmin(), iters.argmax()
    assert np.any(xs[slow, iters[fast]:] != xs[slow, iters[fast] - 1])  # the others run on


def test_unfrozen_fixed_iterations_keep_the_best_point(batch, armijo_batch):
    """freeze_finished=False (fixed iterations): converged problems step on instead of being held, and
    the result, the best point seen, is the frozen run's or better, problem by problem (until a problem
    converges both runs take the same steps). It needs fixed iterations."""
    iters = int(np.asarray(armijo_batch[0].iterations).max()) + 3
    tight = {k: v for k, v in TIGHT.items() if k != "max_iterations"}
    frozen, free = (batch_solver(LBFGSConfig(max_iterations=iters, fixed_iterations=True, freeze_finished=f,
                                             **tight))(*batch) for f in (True, False))
    vf, vu = np.asarray(frozen.value), np.asarray(free.value)
    assert np.all(vu <= vf + 1e-12 * (1 + np.abs(vf)))
    assert np.all(np.isfinite(np.asarray(free.x)))
    with pytest.raises(ValueError, match="fixed_iterations"):
        LBFGSConfig(freeze_finished=False)


def test_unrolled_fixed_iterations_take_the_same_steps(batch, armijo_batch):
    """LBFGSConfig.unroll: k steps per loop trip, including a remainder trip (an iteration count not
    divisible by k), give the iterates of the plain loop; a bad unroll fails at construction."""
    iters = int(np.asarray(armijo_batch[0].iterations).max()) + 3
    tight = {k: v for k, v in TIGHT.items() if k != "max_iterations"}
    plain, unrolled = (batch_solver(LBFGSConfig(max_iterations=iters, fixed_iterations=True, unroll=u, **tight))(*batch)
                       for u in (1, next(k for k in (2, 3, 4, 5) if iters % k)))
    # float32: XLA fuses the unrolled body differently, so the iterates agree to rounding (and a
    # problem near the tolerance may converge a few steps apart)
    np.testing.assert_allclose(np.asarray(unrolled.x), np.asarray(plain.x), rtol=0, atol=1e-4)
    np.testing.assert_allclose(np.asarray(unrolled.value), np.asarray(plain.value), rtol=1e-5, atol=1e-7)
    it_u, it_p = np.asarray(unrolled.iterations), np.asarray(plain.iterations)
    assert np.mean(it_u == it_p) >= 0.9 and np.array_equal(np.asarray(unrolled.status), np.asarray(plain.status))
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="unroll"):
            LBFGSConfig(unroll=bad)


def test_two_loop_direction_matches_textbook():
    """Directions from the stored inner products equal Nocedal & Wright Alg. 7.4 on the buffers,
    before and after the history fills, with the inner products consistent with the buffers."""
    rng = np.random.default_rng(3)
    n, m = 9, 3
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    a = q @ np.diag(np.logspace(0, 2, n)) @ q.T
    c = rng.normal(size=n)
    f = lambda x: 0.5 * (x - c) @ a @ (x - c) + 0.05 * jnp.sum(x ** 4)  # noqa: E731
    cfg = LBFGSConfig(history=m, max_iterations=8, fixed_iterations=True, gradient_tol=0.0, cost_delta_tol=0.0)

    @jax.jit
    def run(x0):
        st = lbfgs_init(x0, f, config=cfg)
        body = lambda s, _: (lambda s2: (s2, (s2, lbfgs_direction(s2)[0])))(lbfgs_step(s, f, config=cfg))  # noqa
        return jax.lax.scan(body, st, None, length=8)[1]

    states, dirs = run(jnp.zeros(n))
    for k in range(8):
        st = jax.tree_util.tree_map(lambda v: np.asarray(v[k]), states)
        cnt = int(st.count)
        assert cnt == min(k + 1, m)  # every pair met the curvature condition here
        s, y, g = st.s[:cnt][::-1], st.y[:cnt][::-1], st.grad  # oldest -> newest
        qv, alphas = g.copy(), []
        for si, yi in zip(s[::-1], y[::-1]):
            alphas.append(si @ qv / (yi @ si))
            qv = qv - alphas[-1] * yi
        rv = (s[-1] @ y[-1]) / (y[-1] @ y[-1]) * qv
        for si, yi, al in zip(s, y, alphas[::-1]):
            rv = rv + si * (al - (yi @ rv) / (yi @ si))
        np.testing.assert_allclose(np.asarray(dirs[k]), -rv, rtol=1e-10, atol=1e-12)
        # the incrementally kept inner products equal the ones recomputed from the buffers
        np.testing.assert_allclose(st.sy[:cnt, :cnt], st.s[:cnt] @ st.y[:cnt].T, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(st.yy[:cnt, :cnt], st.y[:cnt] @ st.y[:cnt].T, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(st.sg[:cnt], st.s[:cnt] @ g, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(st.yg[:cnt], st.y[:cnt] @ g, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(st.gg, g @ g, rtol=1e-12)
    # the buffers hold the last m steps actually taken, newest first
    xs = np.concatenate([np.zeros((1, n)), np.asarray(states.x)])
    np.testing.assert_allclose(np.asarray(states.s[-1]), (xs[1:] - xs[:-1])[::-1][:m], atol=1e-14)


def test_step_clamp_and_value_and_grad_fn():
    """step_clamp bounds every move; a user value_and_grad_fn replaces autodiff (fun=None)."""
    rng = np.random.default_rng(5)
    n = 5
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    a = q @ np.diag(np.logspace(0, 1.5, n)) @ q.T
    c = rng.uniform(-3, 3, n)

    def vg(x, a, c):
        return 0.5 * (x - c) @ a @ (x - c), a @ (x - c)

    cfg = LBFGSConfig(max_iterations=300, fixed_iterations=True, step_clamp=0.05, gradient_tol=1e-10,
                      cost_delta_tol=0.0)

    @jax.jit
    def run(x0):
        st = lbfgs_init(x0, None, a, c, config=cfg, value_and_grad_fn=vg)

        def body(s, _):
            s2 = lbfgs_step(s, None, a, c, config=cfg, value_and_grad_fn=vg)
            return s2, s2.x - s.x
        st, moves = jax.lax.scan(body, st, None, length=cfg.max_iterations)
        return st, moves

    st, moves = run(jnp.zeros(n))
    assert np.abs(np.asarray(moves)).max() <= 0.05 * (1 + 1e-12)
    assert np.abs(np.asarray(moves)).max() > 0.049  # the clamp was active
    assert int(st.status) == CONVERGED
    np.testing.assert_allclose(np.asarray(st.best_x), c, atol=1e-8)


def test_tunable_floats_do_not_recompile():
    traces = []

    @jax.jit
    def solve(cfg, x0):
        traces.append(1)
        return lbfgs_minimize(lambda x: jnp.sum((x - 1.0) ** 2 + 0.1 * x ** 4), x0, config=cfg)

    x0 = jnp.zeros(3)
    r1 = solve(LBFGSConfig(c1=1e-4, gradient_tol=1e-6), x0)
    r2 = solve(LBFGSConfig(c1=1e-3, gradient_tol=1e-3), x0)
    assert len(traces) == 1
    assert int(r1.iterations) >= int(r2.iterations)
    with pytest.raises(ValueError):
        LBFGSConfig(line_search="backtracking")
    with pytest.raises(ValueError):
        LBFGSConfig(line_search_scales=(0.5, 0.1))
    with pytest.raises(ValueError):
        lbfgs_init(jnp.zeros(3), lambda x: jnp.sum(x), lower=jnp.zeros(4))


# ----------------------------------------------------------------------------------------------
# the line search


def test_select_step_rules():
    ks = dict(c1=1e-4, c2=0.9)
    # f(x) = x^2 from x = 1 along d = -2 at magnitudes a: points 1 - 2a
    a = np.array([0.01, 0.3, 0.97, 0.999])
    xt = 1 - 2 * a
    values, slopes, slopes0 = xt ** 2, 2 * xt * (-2 * a), 2.0 * (-2 * a)
    fin = np.ones(4, bool)
    pick = lambda mode, v=values, fi=fin: select_step(jnp.asarray(v), jnp.asarray(slopes), 1.0,  # noqa: E731
                                                      jnp.asarray(slopes0), jnp.asarray(fi), mode=mode, **ks)
    # Armijo and weak Wolfe take the largest step; strong Wolfe rejects the overshoots |1-2a| > 0.9
    assert [int(pick(m)[0]) for m in ("armijo", "wolfe", "strong_wolfe")] == [3, 3, 1]
    assert all(bool(pick(m)[1]) for m in ("armijo", "wolfe", "strong_wolfe"))
    # nothing decreases: the smallest ("noisy") step is taken, flagged as not accepted
    idx, accepted, any_finite = pick("armijo", v=np.full(4, 2.0))
    assert (int(idx), bool(accepted), bool(any_finite)) == (0, False, True)
    # a NaN at the smallest step: the noisy step is the smallest finite one
    idx, accepted, _ = pick("strong_wolfe", v=np.array([np.nan, 2.0, 2.0, np.inf]),
                            fi=np.array([False, True, True, False]))
    assert (int(idx), bool(accepted)) == (1, False)
    # Wolfe falls back to the largest Armijo step when no curvature test passes
    idx, accepted, _ = select_step(jnp.asarray([0.99, 0.98]), jnp.asarray([-10.0, -10.0]), 1.0,
                                   jnp.asarray([-1.0, -2.0]), jnp.ones(2, bool), mode="wolfe", **ks)
    assert (int(idx), bool(accepted)) == (1, True)
    # nothing finite: flagged
    assert not bool(pick("armijo", v=np.full(4, np.nan), fi=np.zeros(4, bool))[2])


def test_line_search_projects_and_never_takes_nonfinite():
    def f(x):
        return jnp.sum((x - 3.0) ** 2) + jnp.where(x[0] > 2.0, jnp.nan, 0.0)

    vg = jax.value_and_grad(f)
    x = jnp.array([0.0, 0.0])
    v, g = vg(x)
    d = -g  # (6, 6): magnitudes 0.7 and 1 land beyond x[0] = 2 (NaN) unless the bound clips
    search = jax.jit(lambda lo, hi: line_search(vg, x, v, g, d, (), scales=(0.01, 0.3, 0.7, 1.0), mode="armijo",
                                                c1=1e-4, c2=0.9, lower=lo, upper=hi))
    ls = search(jnp.array([-1.0, -1.0]), jnp.array([1.5, 10.0]))
    # x[0] clipped to 1.5 keeps all trials finite; the largest Armijo step is the full one
    np.testing.assert_allclose(np.asarray(ls.x), [1.5, 6.0])
    assert int(ls.index) == 3
    ls = search(jnp.full(2, -jnp.inf), jnp.full(2, jnp.inf))
    np.testing.assert_allclose(np.asarray(ls.x), [1.8, 1.8])  # the largest finite trial
    assert int(ls.index) == 1 and bool(ls.accepted)
    np.testing.assert_allclose(float(ls.min_value), 2 * 1.2 ** 2)


# ----------------------------------------------------------------------------------------------
# non-finite costs


def test_nonfinite_costs_never_poison_the_state():
    """NaN / inf regions near the path, a NaN-only gradient, a NaN start and an all-NaN cost, in one
    vmapped call: finite problems reach the valid minimum, bad ones report NONFINITE, and the NaN
    problems do not disturb their batch neighbours."""

    def vg(x, kind):
        value = jnp.sum((x - 1.9) ** 2)
        grad = 2 * (x - 1.9)
        wall = x[0] > 2.0
        value = jnp.where((kind == 1) & wall, jnp.nan, value)
        value = jnp.where((kind == 2) & wall, jnp.inf, value)
        grad = jnp.where((kind == 3) & wall, jnp.nan, grad)  # finite value, NaN gradient
        value = jnp.where(kind == 4, jnp.nan, value)  # NaN everywhere (start included)
        value = jnp.where((kind == 5) & jnp.any(x != 0.5), jnp.nan, value)  # finite only at the start
        return value, grad

    kinds = jnp.array([0, 1, 2, 3, 4, 5, 0])
    x0 = jnp.full((7, 3), 0.5).at[-1].set(-0.5)
    cfg = LBFGSConfig(max_iterations=200)
    r = jax.jit(jax.vmap(lambda x0, k: lbfgs_minimize(None, x0, k, config=cfg, value_and_grad_fn=vg)))(x0, kinds)
    status = np.asarray(r.status)
    assert list(status) == [CONVERGED] * 4 + [NONFINITE, NONFINITE, CONVERGED]
    np.testing.assert_allclose(np.asarray(r.x)[[0, 1, 2, 3, 6]], 1.9, atol=1e-4)
    assert np.all(np.isfinite(np.asarray(r.x)))
    assert int(r.iterations[4]) == 0 and np.isinf(float(r.value[4]))
    np.testing.assert_array_equal(np.asarray(r.x)[4], 0.5)
    assert float(r.value[5]) == pytest.approx(3 * 1.4 ** 2) and np.all(np.asarray(r.x)[5] == 0.5)
    # the NaN problems finished at once without holding up or disturbing the finite ones
    assert int(r.iterations[5]) == 1 and int(r.iterations[0]) > 1


# ----------------------------------------------------------------------------------------------
# gradient descent


def test_gradient_descent_ablation(batch):
    """GD with the shared line search reaches the analytic minimum of well-conditioned quadratics,
    in more iterations than L-BFGS; with a box it matches scipy."""
    rng = np.random.default_rng(11)
    n, b = 4, 8
    q = np.linalg.qr(rng.normal(size=(b, n, n)))[0]
    a = q @ (np.logspace(0, 1, n)[None, :, None] * np.swapaxes(q, 1, 2))
    c = rng.uniform(-2, 2, (b, n))
    lo, hi = np.full((b, n), -1.0), np.full((b, n), 1.0)
    lo[: b // 2], hi[: b // 2] = -np.inf, np.inf
    f = lambda x, a, c: 0.5 * (x - c) @ a @ (x - c)  # noqa: E731
    gd = jax.jit(jax.vmap(lambda x0, a, c, lo, hi: gradient_descent_minimize(
        f, x0, a, c, config=GradientDescentConfig(max_iterations=2000, learning_rate=0.1, gradient_tol=1e-8,
                                                   cost_delta_tol=0.0),
        lower=lo, upper=hi)))
    lb = jax.jit(jax.vmap(lambda x0, a, c, lo, hi: lbfgs_minimize(
        f, x0, a, c, config=LBFGSConfig(max_iterations=2000, gradient_tol=1e-8, cost_delta_tol=0.0), lower=lo, upper=hi)))
    x0 = np.zeros((b, n))
    rg, rl = gd(x0, a, c, lo, hi), lb(x0, a, c, lo, hi)
    assert np.all(np.asarray(rg.status) == CONVERGED) and np.all(np.asarray(rl.status) == CONVERGED)
    np.testing.assert_allclose(np.asarray(rg.x)[: b // 2], c[: b // 2], atol=1e-6)
    for i in range(b // 2, b):
        ref = scipy.optimize.minimize(mixed_numpy, x0[i], args=(a[i], c[i], 0.0), jac=True,
                                      method="L-BFGS-B", bounds=[(-1, 1)] * n, options=dict(gtol=1e-12))
        np.testing.assert_allclose(np.asarray(rg.x)[i], ref.x, atol=1e-6)
    np.testing.assert_allclose(np.asarray(rg.x), np.asarray(rl.x), atol=1e-6)
    assert np.mean(np.asarray(rl.iterations)) < np.mean(np.asarray(rg.iterations))


# ----------------------------------------------------------------------------------------------
# particle optimizer


def test_particle_update_matches_equations():
    rng = np.random.default_rng(2)
    cfg = ParticleConfig(num_particles=16, beta=0.7, k_mu=0.6, k_sigma=0.3, min_std=0.05)
    mean, std = rng.normal(size=(4, 3)), rng.uniform(0.1, 0.5, (4, 3))
    samples = mean + std * rng.normal(size=(16, 4, 3))
    costs = rng.uniform(0, 5, 16)
    costs[3], costs[7] = np.nan, np.inf  # zero weight
    st = particle_init(mean, jax.random.key(0), config=cfg, std0=std)
    update = jax.jit(lambda st, x, c: particle_update(st, x, c, cfg))
    new = update(st, jnp.asarray(samples), jnp.asarray(costs))
    ok = np.isfinite(costs)
    w = np.where(ok, np.exp(-np.where(ok, costs, 0) / 0.7), 0.0)
    w /= w.sum()
    mu = (1 - 0.6) * mean + 0.6 * np.einsum("p,pij->ij", w[ok], samples[ok])
    var = (1 - 0.3) * std ** 2 + 0.3 * np.einsum("p,pij->ij", w[ok], (samples[ok] - mean) ** 2)
    np.testing.assert_allclose(np.asarray(new.mean), mu, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(new.std), np.maximum(np.sqrt(var), 0.05), rtol=1e-12)
    best = np.nanargmin(np.where(ok, costs, np.inf))
    np.testing.assert_array_equal(np.asarray(new.best_x), samples[best])
    # all non-finite: the distribution is kept, nothing becomes best
    bad = update(st, jnp.asarray(samples), jnp.full(16, jnp.nan))
    np.testing.assert_array_equal(np.asarray(bad.mean), mean)
    np.testing.assert_array_equal(np.asarray(bad.std), std)
    assert np.isinf(float(bad.best_value))


def test_particle_minimize_bounds_determinism_and_warm_start():
    target = jnp.array([0.3, -0.2, 0.5, 0.9])  # the last coordinate's optimum is outside the box

    def f(x, t):
        return jnp.sum((x - t) ** 2) + jnp.where(x[1] > 0.4, jnp.nan, 0.0)

    cfg = ParticleConfig(num_particles=64, iterations=30, beta=0.05, init_std=0.3, min_std=1e-3)
    lo, hi = -jnp.ones(4), jnp.array([1.0, 1.0, 1.0, 0.6])
    run = jax.jit(jax.vmap(lambda k: particle_minimize(f, jnp.zeros(4), k, target, config=cfg, lower=lo, upper=hi)))
    keys = jax.random.split(jax.random.key(7), 4)
    r1, r2 = run(keys), run(keys)
    np.testing.assert_array_equal(np.asarray(r1.x), np.asarray(r2.x))  # fixed key: same run
    assert not np.array_equal(np.asarray(r1.x[0]), np.asarray(r1.x[1]))  # different keys differ
    assert np.all(np.asarray(r1.status) == MAX_ITERATIONS) and np.all(np.asarray(r1.iterations) == 30)
    x = np.asarray(r1.x)
    assert np.all(x >= -1) and np.all(x <= np.asarray(hi))
    np.testing.assert_allclose(x, np.broadcast_to([0.3, -0.2, 0.5, 0.6], x.shape), atol=0.03)
    ref = float(f(jnp.array([0.3, -0.2, 0.5, 0.6]), target))
    assert np.all(np.asarray(r1.value) <= ref + 2e-3)
    # warm start L-BFGS from the particle result: converges to the boxed optimum
    lb = jax.jit(lambda x0: lbfgs_minimize(f, x0, target, config=LBFGSConfig(), lower=lo, upper=hi))(r1.x[0])
    assert int(lb.status) == CONVERGED
    np.testing.assert_allclose(np.asarray(lb.x), [0.3, -0.2, 0.5, 0.6], atol=1e-5)


def test_particle_shift():
    cfg = ParticleConfig(init_std=0.25)
    mean = jnp.arange(12.0).reshape(4, 3)
    st = particle_init(mean, jax.random.key(0), config=cfg).replace(std=jnp.full((4, 3), 0.01))
    sh = particle_shift(st, 1, config=cfg)
    np.testing.assert_array_equal(np.asarray(sh.mean), np.concatenate([mean[1:], mean[-1:]]))
    np.testing.assert_array_equal(np.asarray(sh.std)[:3], 0.01)
    np.testing.assert_array_equal(np.asarray(sh.std)[3], 0.25)
    assert np.isinf(float(sh.best_value))
