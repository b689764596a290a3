"""Batched L-BFGS with a parallel noisy line search (cuRobo's "Parallel L-BFGS Optimization").

Written for one problem and lifted with `jax.vmap`; the whole run is one `lax.while_loop` (or a
fixed-count `fori_loop`) so it jits into a single XLA program.

History. The last `m` pairs `s_k = x_{k+1} - x_k` (projected, i.e. the step actually taken after
clipping) and `y_k = g_{k+1} - g_k` are kept in (m, n) buffers in age order (row 0 newest): a new
pair enters at row 0 and the oldest drops out. (A ring buffer indexed by `count % m` holds the same
pairs, but under vmap each problem has its own count, so its writes become scatters and the
two-loop recursion needs per-problem gathers; the age-ordered buffer is one fused rewrite with
static slices, and the same memory traffic as the masked write a vmapped ring buffer does.) A pair
is stored only if it meets the curvature condition `s.y > eps |s||y|`, so the implied inverse
Hessian stays positive definite.

Beside the buffers the state keeps their inner products (S Y^T, Y Y^T) and their products with the
current projected gradient pg (S pg, Y pg, pg.pg). All of these change only through the new pair
and the new gradient, and the line search computes the needed products for every trial in its one
reduction pass, so after the cost evaluation an iteration is elementwise work. The two-loop
recursion (Nocedal & Wright, Alg. 7.4) runs on these scalars only (ages: 0 newest):

    first loop (newest to oldest):  alpha_i = rho_i (s_i.pg - sum_{j<i} alpha_j s_i.y_j)
    scaling:                        gamma = s_0.y_0 / y_0.y_0
    second loop (oldest to newest): beta_i = rho_i (gamma (y_i.pg - sum_j alpha_j y_i.y_j)
                                                   + sum_{k>i} (alpha_k - beta_k) s_k.y_i)
    direction:                      d = -gamma pg + gamma sum_j alpha_j y_j + sum_k (beta_k - alpha_k) s_k

which gives exactly the vectors of the textbook recursion (rho_i = 1 / s_i.y_i), with one
elementwise pass over the n-vectors instead of 2m dependent reductions: on a GPU each of those
would be a kernel launch, and at cuRobo's sizes launches, not flops, are the solver's cost.

Bounds are handled by projection: the gradient is projected (components held at a bound by an
outward gradient are zeroed, and the direction is zeroed there too), trial points are clipped, and
the stored pairs use the clipped steps. Without history (first step, after a reset) the direction
is steepest descent scaled to at most unit length. A non-descent direction falls back to that; a
line search with no finite trial clears the history and retries along steepest descent, and only
a failure of that ends the problem with NONFINITE.
"""

from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp

from jaxmotion._pytree import pytree_dataclass, static_field
from jaxmotion.optim import descent
from jaxmotion.optim.line_search import (COL_HISTORY, COL_PG, COL_S, COL_Y, ROW_PG, ROW_S, ROW_Y,
                                         as_float_array, blocked_mask, check_bounds, clamp_direction,
                                         evaluate, line_search, project, projected_gradient,
                                         resolve_value_and_grad)
from jaxmotion.optim.result import CONVERGED


@pytree_dataclass
class LBFGSConfig:
    """L-BFGS settings. Static fields change the program (recompile); the float fields are pytree
    leaves, so passing the config as a `jit` argument lets them be tuned without recompiling.

    Attributes:
        history: (static) number m of (s, y) pairs kept.
        max_iterations: (static) iteration budget.
        line_search_scales: (static) increasing step magnitudes tried in parallel each iteration.
        line_search: (static) "armijo", "wolfe" or "strong_wolfe".
        fixed_iterations: (static) run exactly `max_iterations` steps (fori_loop; finished problems
            are frozen) instead of a while_loop that stops once every problem has finished.
        trial_gradients: (static) True: the line search evaluates the gradient at every trial (the
            Wolfe modes need them); False (armijo only): values at the trials, value and gradient at
            the chosen one (K forward passes + 1 backward instead of K backward, the same steps; a
            2.8x faster trajopt stage on a CPU, bench/results/plan_profile_cpu.md); None (default):
            False for armijo on the CPU, True otherwise (a GPU is launch-bound at these sizes:
            `descent.trial_gradients`).
        freeze_finished: (static) True: a finished (converged / non-finite) problem's state is held
            (one select per state leaf each iteration). False, with `fixed_iterations` only: it steps
            on; the result, the best point seen, can still only improve, but the status is that of
            the last step. Saves those selects per iteration on a GPU, where each is a kernel launch.
        unroll: (static) with `fixed_iterations`, steps per trip of the loop (`lax.fori_loop`'s
            `unroll`): the same iterates up to float rounding, a k-times larger loop body to compile, and the loop-carry
            copies of the state once per k steps instead of every step.
        c1, c2: Armijo and curvature constants, 0 < c1 < c2 < 1.
        gradient_tol: converged when ||projected gradient||_2 <= this.
        cost_delta_tol: converged when an Armijo-accepted step changes the cost by at most this,
            relative to max(|f|, 1) (0 disables it only up to exactly-unchanged costs).
        step_clamp: None, or the largest |step| per variable at magnitude 1 (float or an array
            broadcasting to x, e.g. 0.1 rad); the direction is scaled uniformly to respect it.
    """

    history: int = static_field(default=4)
    max_iterations: int = static_field(default=100)
    line_search_scales: tuple = static_field(default=(0.01, 0.3, 0.7, 1.0))
    line_search: str = static_field(default="armijo")
    fixed_iterations: bool = static_field(default=False)
    trial_gradients: Optional[bool] = static_field(default=None)
    freeze_finished: bool = static_field(default=True)
    unroll: int = static_field(default=1)
    c1: float = 1e-4
    c2: float = 0.9
    gradient_tol: float = 1e-5
    cost_delta_tol: float = 2.2e-9
    step_clamp: Optional[float] = None

    def __post_init__(self):
        object.__setattr__(self, "line_search_scales", descent.as_scale_tuple(self.line_search_scales))
        if not isinstance(self.history, int) or self.history < 1:
            raise ValueError(f"history must be a positive int, got {self.history!r}")
        descent.validate_descent_config(self)
        if not isinstance(self.unroll, int) or isinstance(self.unroll, bool) or self.unroll < 1:
            raise ValueError(f"unroll must be a positive int, got {self.unroll!r}")
        if not self.freeze_finished and not self.fixed_iterations:
            raise ValueError("freeze_finished=False needs fixed_iterations=True (a while loop stops only when "
                             "every problem has finished, so finished problems must stay finished)")


@pytree_dataclass
class LBFGSState:
    """Solver state for one problem (leading batch axes when vmapped); n = x.size, m = history.

    Attributes:
        x: (...) current point; value: () its cost; grad: (...) its gradient.
        hist: (2m, n) the stored steps s (rows :m) and gradient changes y (rows m:), row 0 of each
            newest; rows >= count are unused (properties `s`, `y`).
        prods: (2m + 2, m) their inner products: sy (rows :m, sy[i, j] = s_i . y_j), yy (rows m:2m,
            yy[i, j] = y_i . y_j), sg and yg (rows 2m, 2m + 1: s_i . pg and y_i . pg for the projected
            gradient pg at x) (properties `sy`, `yy`, `sg`, `yg`). One array each, not six: on a GPU
            every rewritten loop-carried array was a fusion plus a copy back into the carry per
            iteration, and the line search took the history as one more concatenation (the H100's
            compiled plan; the merged layout is not yet timed there).
        gg: () pg . pg.
        count: int32, valid pairs (<= m; 0 after a history reset).
        best_x, best_value: best finite point seen and its cost (inf if none).
        iteration: int32 iterations taken; status: int32 `Status` code.
    """

    x: jax.Array
    value: jax.Array
    grad: jax.Array
    hist: jax.Array
    prods: jax.Array
    gg: jax.Array
    count: jax.Array
    best_x: jax.Array
    best_value: jax.Array
    iteration: jax.Array
    status: jax.Array

    @property
    def converged(self) -> jax.Array:
        return self.status == CONVERGED

    @property
    def m(self) -> int:
        return self.prods.shape[-1]

    @property
    def s(self) -> jax.Array:
        return self.hist[..., :self.m, :]

    @property
    def y(self) -> jax.Array:
        return self.hist[..., self.m:, :]

    @property
    def sy(self) -> jax.Array:
        return self.prods[..., :self.m, :]

    @property
    def yy(self) -> jax.Array:
        return self.prods[..., self.m:2 * self.m, :]

    @property
    def sg(self) -> jax.Array:
        return self.prods[..., 2 * self.m, :]

    @property
    def yg(self) -> jax.Array:
        return self.prods[..., 2 * self.m + 1, :]


def lbfgs_init(x0, fun: Optional[Callable] = None, *args, config: LBFGSConfig = LBFGSConfig(),
               lower=None, upper=None, value_and_grad_fn: Optional[Callable] = None) -> LBFGSState:
    """Start state at `x0` (clipped into the bounds), with an empty history.

    Args:
        x0: start point, any shape (e.g. (T, dof) for trajopt, (dof,) for IK).
        fun: `fun(x, *args) -> scalar` for one problem (may be None if `value_and_grad_fn` is given).
        *args: extra objective arguments.
        config: static sizes and tolerances.
        lower, upper: optional bounds broadcasting to x.
        value_and_grad_fn: optional `(x, *args) -> (value, grad)` used instead of autodiff.
    """
    vg = resolve_value_and_grad(fun, value_and_grad_fn)
    x = as_float_array(x0)
    lower, upper = check_bounds(x, lower, upper)
    x = project(x, lower, upper)
    value, grad = evaluate(vg, x, args)
    m, n, dt = config.history, x.size, x.dtype
    pg = projected_gradient(x, grad, lower, upper).reshape(-1)
    return LBFGSState(
        x=x, value=value, grad=grad,
        hist=jnp.zeros((2 * m, n), dt), prods=jnp.zeros((2 * m + 2, m), dt), gg=jnp.sum(pg * pg),
        count=jnp.int32(0),
        **descent.initial_fields(x, value, grad, config, lower, upper))


def _safe_inverse(a, valid):
    ok = valid & (a != 0)
    return jnp.where(ok, 1.0 / jnp.where(ok, a, 1.0), 0.0)


def two_loop_coefficients(state: LBFGSState) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Coefficients of the L-BFGS direction d = c_g pg + sum_j a_y[j] y_j + sum_j a_s[j] s_j.

    Returns (c_g, a_y (m,), a_s (m,), slope) with slope = pg . d, all from the stored inner
    products (no pass over the n-vectors; unrolled over the static m, so it is elementwise).
    With no valid pair everything is 0 and the caller uses steepest descent.
    """
    m = state.m
    valid = jnp.arange(m) < state.count
    sy, yy, sg, yg = state.sy, state.yy, state.sg, state.yg
    rho = _safe_inverse(jnp.diagonal(sy), valid)
    alpha = [None] * m
    for i in range(m):  # newest -> oldest
        acc = sg[i]
        for j in range(i):
            acc = acc - alpha[j] * sy[i, j]
        alpha[i] = rho[i] * acc
    gamma = sy[0, 0] * _safe_inverse(yy[0, 0], valid[0])
    beta = [None] * m
    for i in reversed(range(m)):  # oldest -> newest
        acc = yg[i]
        for j in range(m):
            acc = acc - alpha[j] * yy[i, j]
        acc = gamma * acc
        for k in range(i + 1, m):
            acc = acc + (alpha[k] - beta[k]) * sy[k, i]
        beta[i] = rho[i] * acc
    c_g = -gamma
    coef_y = [gamma * a for a in alpha]
    coef_s = [b - a for a, b in zip(alpha, beta)]
    slope = c_g * state.gg
    for j in range(m):
        slope = slope + coef_y[j] * yg[j] + coef_s[j] * sg[j]
    return c_g, jnp.stack(coef_y), jnp.stack(coef_s), slope


def lbfgs_direction(state: LBFGSState, lower=None, upper=None) -> tuple[jax.Array, jax.Array]:
    """The search direction at `state.x` (x-shaped) and whether it is steepest descent."""
    x, grad = state.x, state.grad
    blocked = blocked_mask(x, grad, lower, upper)
    pg = (grad if blocked is None else jnp.where(blocked, 0.0, grad)).reshape(-1)
    c_g, coef_y, coef_s, slope = two_loop_coefficients(state)
    # L-BFGS unless there is no history or it would not descend (NaN-safe: NaN fails the test)
    use_lbfgs = (state.count > 0) & (slope < 0)
    steepest = -jnp.minimum(1.0, jax.lax.rsqrt(jnp.maximum(state.gg, jnp.finfo(x.dtype).tiny)))
    d = jnp.where(use_lbfgs, c_g, steepest) * pg
    for j in range(state.m):  # unrolled: one elementwise pass over the buffers
        d = d + jnp.where(use_lbfgs, coef_y[j], 0.0) * state.y[j] + jnp.where(use_lbfgs, coef_s[j], 0.0) * state.s[j]
    d = d.reshape(x.shape)
    if blocked is not None:
        d = jnp.where(blocked, 0.0, d)
    return d, ~use_lbfgs


def _update_history(state: LBFGSState, ls, keep_history) -> dict:
    """Push the new pair (if it meets the curvature condition) and refresh the inner products,
    all from the chosen trial's products (`ls.products`, rows [s, y, pg], columns
    [s, y, pg, g, g0, S_0..S_{m-1}, Y_0..Y_{m-1}] of the pre-step buffers)."""
    m = state.m
    dt = state.x.dtype
    p = ls.products
    ss, sy_, yy_ = p[ROW_S, COL_S], p[ROW_S, COL_Y], p[ROW_Y, COL_Y]
    s_pg, y_pg, gg = p[ROW_S, COL_PG], p[ROW_Y, COL_PG], p[ROW_PG, COL_PG]
    hs, hy = COL_HISTORY, COL_HISTORY + m
    s_dot_y_old = p[ROW_S, hy:hy + m]  # s_new . y_j
    y_dot_s_old = p[ROW_Y, hs:hs + m]  # y_new . s_j
    y_dot_y_old = p[ROW_Y, hy:hy + m]  # y_new . y_j
    pg_dot_s = p[ROW_PG, hs:hs + m]  # pg_new . s_j
    pg_dot_y = p[ROW_PG, hy:hy + m]  # pg_new . y_j
    eps = jnp.finfo(dt).eps
    good = (keep_history & jnp.isfinite(sy_) & jnp.isfinite(yy_) & (ss > 0)
            & (sy_ > eps * jnp.sqrt(ss) * jnp.sqrt(yy_)))
    s_new = (ls.x - state.x).reshape(1, -1)
    y_new = (ls.grad - state.grad).reshape(1, -1)
    # pushed: the new pair at age 0, the others one older, the oldest dropped (static slices)
    push = lambda new, old: jnp.concatenate([new, old[:-1]], axis=0)  # noqa: E731
    sy_row = jnp.concatenate([sy_[None], s_dot_y_old[:-1]])  # s_new . y_j (new ages)
    sy_col = jnp.concatenate([sy_[None], y_dot_s_old[:-1]])  # s_j . y_new
    yy_row = jnp.concatenate([yy_[None], y_dot_y_old[:-1]])
    sy_pushed = jnp.concatenate([sy_row[None], jnp.concatenate([sy_col[1:, None], state.sy[:-1, :-1]], 1)], 0)
    yy_pushed = jnp.concatenate([yy_row[None], jnp.concatenate([yy_row[1:, None], state.yy[:-1, :-1]], 1)], 0)
    count = jnp.where(keep_history, state.count, 0)
    moved = ls.any_finite  # no finite trial: x and pg did not change
    hist = jnp.concatenate([push(s_new, state.s), push(y_new, state.y)], axis=0)
    sg = jnp.where(moved, jnp.where(good, push(s_pg[None], pg_dot_s), pg_dot_s), state.sg)
    yg = jnp.where(moved, jnp.where(good, push(y_pg[None], pg_dot_y), pg_dot_y), state.yg)
    pairs = jnp.where(good, jnp.concatenate([sy_pushed, yy_pushed], axis=0), state.prods[:2 * m])
    return dict(
        hist=jnp.where(good, hist, state.hist),
        prods=jnp.concatenate([pairs, sg[None], yg[None]], axis=0),
        gg=jnp.where(moved, gg, state.gg),
        count=jnp.where(good, jnp.minimum(count + 1, m), count).astype(jnp.int32))


def lbfgs_step(state: LBFGSState, fun: Optional[Callable] = None, *args, config: LBFGSConfig = LBFGSConfig(),
               lower=None, upper=None, value_and_grad_fn: Optional[Callable] = None) -> LBFGSState:
    """One L-BFGS iteration: direction, parallel line search, history and best-so-far update.

    A state whose status is not RUNNING is returned unchanged. Arguments as in `lbfgs_init`; the
    bounds must be the ones the state was initialised with.
    """
    vg = resolve_value_and_grad(fun, value_and_grad_fn)
    x = state.x
    lower, upper = check_bounds(x, lower, upper)
    direction, steepest = lbfgs_direction(state, lower, upper)
    direction = clamp_direction(direction, config.step_clamp)
    ls = line_search(vg, x, state.value, state.grad, direction, args,
                     scales=config.line_search_scales, mode=config.line_search,
                     c1=jnp.asarray(config.c1, x.dtype), c2=jnp.asarray(config.c2, x.dtype),
                     lower=lower, upper=upper, history=state.hist,
                     trial_gradients=descent.trial_gradients(config),
                     value_fn=fun)
    # no finite trial: clear the history (retry along steepest descent); give up if that was it
    fields = descent.step_fields(state, ls, config, give_up=steepest)
    fields.update(_update_history(state, ls, ls.any_finite))
    if not config.freeze_finished:
        return state.replace(**fields)
    return descent.freeze_finished(state, state.replace(**fields))


def lbfgs_minimize(fun: Optional[Callable], x0, *args, config: LBFGSConfig = LBFGSConfig(), lower=None,
                   upper=None, value_and_grad_fn: Optional[Callable] = None,
                   return_state: bool = False):
    """Minimize `fun(x, *args)` from `x0` within optional bounds.

    Batch with vmap, e.g. `jax.vmap(lambda x0, a: lbfgs_minimize(fun, x0, a, config=cfg))(X0, A)`;
    each problem stops changing once it has finished while the others run on.

    Returns:
        `OptResult` (best point, its cost, iterations, converged, status); with `return_state`
        also the final `LBFGSState`, as `(result, state)`.

    >>> import jax.numpy as jnp
    >>> r = lbfgs_minimize(lambda x: jnp.sum((x - 2.0) ** 2), jnp.zeros(3))
    >>> bool(r.converged), [round(float(v), 4) for v in r.x]
    (True, [2.0, 2.0, 2.0])
    """
    state = lbfgs_init(x0, fun, *args, config=config, lower=lower, upper=upper,
                       value_and_grad_fn=value_and_grad_fn)
    step = lambda s: lbfgs_step(s, fun, *args, config=config, lower=lower, upper=upper,  # noqa: E731
                                value_and_grad_fn=value_and_grad_fn)
    state, result = descent.run(state, step, config)
    return (result, state) if return_state else result
