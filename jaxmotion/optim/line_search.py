"""Parallel noisy line search (cuRobo's "Parallel Noisy Line Search"), shared by L-BFGS and GD.

Instead of a sequential backtracking loop, a fixed set of step magnitudes `a_1 < ... < a_K` is
tried at once: the K trial points `clip(x + a_i d, lower, upper)` are evaluated by ONE vmapped
value-and-gradient call, so a line search costs one batched evaluation and has no data-dependent
control flow (what makes it CUDA-graph / XLA-loop friendly).

With the projected steps `s_i = x_i - x`, value `f_i` and gradient `g_i` at the trials, and
`f_0, g_0` at `x`, the conditions are (Nocedal & Wright 3.6, 3.7):

    Armijo:       f_i <= f_0 + c1 * min(g_0 . s_i, 0)
    weak Wolfe:   Armijo  and  g_i . s_i >= c2 * g_0 . s_i
    strong Wolfe: Armijo  and  |g_i . s_i| <= c2 * |g_0 . s_i|

With `trial_gradients=False` (Armijo only) the trials' values are evaluated without gradients (the
backward pass is the larger part of a trajectory cost) and value and gradient are then evaluated at
the chosen trial alone: K forward passes plus one forward-backward instead of K forward-backward,
for the same chosen step whenever every trial's gradient is finite.

The largest magnitude meeting the selected condition is taken; for the Wolfe modes the largest
Armijo step is the fallback; when nothing passes, the smallest finite step is taken anyway (the
"noisy" step of the seed: it keeps the optimizer moving on noisy / non-smooth costs, and the
best-so-far record keeps the result safe). A trial with a NaN/inf value or gradient never passes
and is never taken; if all trials are non-finite the point does not move.

GPU cost is launches, not flops, at these sizes, so the search is built to fuse: every inner
product a caller needs from the trials (the slopes above, the projected-gradient norm for the
convergence test, and for L-BFGS the products with its history) is computed for all K trials in
ONE reduction pass (`trial_products`), and the choice among the K trials and the picking of the
chosen one are elementwise selects over the small static K axis (no argmax reductions, no
gathers).
"""

from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp

from jaxmotion._pytree import pytree_dataclass

LINE_SEARCH_MODES = ("armijo", "wolfe", "strong_wolfe")

# rows / columns of `trial_products`: L_i = [s_i, y_i, pg_i]; R_i = [s_i, y_i, pg_i, g_i, g_0, *history]
ROW_S, ROW_Y, ROW_PG = 0, 1, 2
COL_S, COL_Y, COL_PG, COL_G, COL_G0, COL_HISTORY = 0, 1, 2, 3, 4, 5


def resolve_value_and_grad(fun: Optional[Callable], value_and_grad_fn: Optional[Callable]) -> Callable:
    """The `(x, *args) -> (value, grad)` function to use: the user's, or autodiff of `fun`."""
    if value_and_grad_fn is not None:
        return value_and_grad_fn
    if fun is None:
        raise ValueError("pass an objective `fun(x, *args) -> scalar` or `value_and_grad_fn`")
    return jax.value_and_grad(fun)


def as_float_array(x) -> jax.Array:
    """`x` as a floating-point array (ints become the default float dtype)."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def evaluate(vg: Callable, x: jax.Array, args: tuple) -> tuple[jax.Array, jax.Array]:
    """`vg(x, *args)` with the value / gradient cast to x's dtype and shape (stable loop carries)."""
    value, grad = vg(x, *args)
    value = jnp.asarray(value, x.dtype)
    if value.shape != ():
        raise ValueError(f"the objective must return a scalar, got shape {value.shape}")
    grad = jnp.asarray(grad, x.dtype)
    if grad.shape != x.shape:
        raise ValueError(f"gradient shape {grad.shape} does not match x shape {x.shape}")
    return value, grad


def check_bounds(x: jax.Array, lower, upper):
    """Bounds as arrays of x's dtype that broadcast to x's shape (None stays None)."""
    out = []
    for name, b in (("lower", lower), ("upper", upper)):
        if b is None:
            out.append(None)
            continue
        b = jnp.asarray(b, x.dtype)
        try:
            shape = jnp.broadcast_shapes(b.shape, x.shape)
        except ValueError:
            shape = None
        if shape != x.shape:
            raise ValueError(f"{name} bound of shape {b.shape} does not broadcast to x shape {x.shape}")
        out.append(b)
    return tuple(out)


def project(x: jax.Array, lower, upper) -> jax.Array:
    """Clip `x` into the box [lower, upper] (either bound may be None)."""
    if lower is not None:
        x = jnp.maximum(x, lower)
    if upper is not None:
        x = jnp.minimum(x, upper)
    return x


def blocked_mask(x: jax.Array, grad: jax.Array, lower, upper) -> Optional[jax.Array]:
    """Variables held at a bound by a gradient pointing out of the box (the active set); None
    without bounds."""
    if lower is None and upper is None:
        return None
    blocked = jnp.zeros(x.shape, bool)
    if lower is not None:
        blocked = blocked | ((x <= lower) & (grad > 0))
    if upper is not None:
        blocked = blocked | ((x >= upper) & (grad < 0))
    return blocked


def projected_gradient(x: jax.Array, grad: jax.Array, lower, upper) -> jax.Array:
    """The gradient with active-set components zeroed; it is zero exactly at a box-KKT point."""
    blocked = blocked_mask(x, grad, lower, upper)
    return grad if blocked is None else jnp.where(blocked, jnp.zeros_like(grad), grad)


def clamp_direction(direction: jax.Array, step_clamp) -> jax.Array:
    """Scale `direction` uniformly so that no variable moves more than `step_clamp` (a float or an
    array broadcasting to the direction) at magnitude 1; the direction itself is kept."""
    if step_clamp is None:
        return direction
    clamp = jnp.asarray(step_clamp, direction.dtype)
    ratio = jnp.max(jnp.abs(direction) / clamp)
    return direction / jnp.maximum(ratio, 1.0)


def pick(index: jax.Array, stacked):
    """`tree[index]` along the leading (static, small) axis of every leaf, as a chain of selects:
    elementwise, fusible, and NaN-safe (unpicked NaNs never leak)."""
    def one(a):
        out = a[-1]
        for k in reversed(range(a.shape[0] - 1)):
            out = jnp.where(index == k, a[k], out)
        return out
    return jax.tree_util.tree_map(one, stacked)


def select_step(values: jax.Array, slopes: jax.Array, value0: jax.Array, slopes0: jax.Array,
                finite: jax.Array, *, mode: str, c1, c2) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Pick one of K trial steps (sorted by increasing magnitude).

    Args:
        values: (K,) cost at each trial.
        slopes: (K,) `g_i . s_i`, trial gradient along its own step.
        value0: () cost at the current point.
        slopes0: (K,) `g_0 . s_i`, current gradient along each step.
        finite: (K,) the trial's value and gradient are all finite.
        mode: "armijo", "wolfe" or "strong_wolfe".
        c1, c2: sufficient-decrease and curvature constants.

    Returns:
        index: int32, the chosen trial (0 when none is finite; the caller then stays put).
        accepted: bool, the chosen step satisfies the Armijo condition.
        any_finite: bool, some trial is finite (otherwise the step must not be taken).
    """
    if mode not in LINE_SEARCH_MODES:
        raise ValueError(f"line_search must be one of {LINE_SEARCH_MODES}, got {mode!r}")
    armijo = finite & (values <= value0 + c1 * jnp.minimum(slopes0, 0.0))
    if mode == "armijo":
        passed = armijo
    elif mode == "wolfe":
        passed = armijo & (slopes >= c2 * slopes0)
    else:
        passed = armijo & (jnp.abs(slopes) <= c2 * jnp.abs(slopes0))
    # unrolled over the static K axis: elementwise selects instead of reductions
    minus_one = jnp.int32(-1)
    last_passed, last_armijo, first_finite, any_finite = minus_one, minus_one, jnp.int32(0), finite[0]
    for k in range(values.shape[0]):
        last_passed = jnp.where(passed[k], jnp.int32(k), last_passed)
        last_armijo = jnp.where(armijo[k], jnp.int32(k), last_armijo)
        any_finite = any_finite | finite[k]
    for k in reversed(range(values.shape[0])):
        first_finite = jnp.where(finite[k], jnp.int32(k), first_finite)  # the "noisy" step
    index = jnp.where(last_passed >= 0, last_passed, jnp.where(last_armijo >= 0, last_armijo, first_finite))
    return index, last_armijo >= 0, any_finite


@pytree_dataclass
class Trials:
    """The K trial points of one line search (leading axis K) and their value / gradient."""

    x: jax.Array
    value: jax.Array
    grad: jax.Array


def trial_points(x: jax.Array, direction: jax.Array, scales, lower=None, upper=None) -> jax.Array:
    """(K, *x.shape): `clip(x + a_k d)` for the K static magnitudes."""
    scales = jnp.asarray(scales, x.dtype).reshape((-1,) + (1,) * x.ndim)
    return project(x[None] + scales * direction[None], lower, upper)


def evaluate_trials(vg: Callable, x: jax.Array, direction: jax.Array, args: tuple, scales,
                    lower=None, upper=None) -> Trials:
    """`clip(x + a_k d)` for the K static magnitudes, evaluated in one vmapped call."""
    points = trial_points(x, direction, scales, lower, upper)
    values, grads = jax.vmap(lambda t: evaluate(vg, t, args))(points)
    return Trials(x=points, value=values, grad=grads)


def trial_products(trials: Trials, x: jax.Array, grad: jax.Array, lower=None, upper=None,
                   history: Optional[jax.Array] = None) -> jax.Array:
    """All inner products needed after a line search, for every trial, in one reduction pass.

    With `s_i = x_i - x`, `y_i = g_i - g_0` and `pg_i` the projected gradient at trial i, returns
    P (K, 3, 5 + h) with P[i, a, b] = L_i[a] . R_i[b] for L_i = [s_i, y_i, pg_i] and
    R_i = [s_i, y_i, pg_i, g_i, g_0, history_1, ..., history_h] (`history`: (h, n) shared rows,
    e.g. L-BFGS's stored s and y vectors). The slopes are P[:, S, G] and P[:, S, G0].
    """
    k = trials.x.shape[0]
    flat = lambda a: a.reshape(k, -1)  # noqa: E731
    steps = flat(trials.x - x[None])
    ys = flat(trials.grad - grad[None])
    pgs = flat(jax.vmap(lambda t, g: projected_gradient(t, g, lower, upper))(trials.x, trials.grad))
    left = jnp.stack([steps, ys, pgs], axis=1)  # (K, 3, n)
    shared = grad.reshape(1, -1) if history is None else jnp.concatenate([grad.reshape(1, -1), history])
    right = jnp.concatenate([left, flat(trials.grad)[:, None],
                             jnp.broadcast_to(shared[None], (k,) + shared.shape)], axis=1)
    # multiply + sum (not a dot): one reduction fusion over n on GPU
    return jnp.sum(left[:, :, None, :] * right[:, None, :, :], axis=-1)


def choose(trials: Trials, products: jax.Array, value0: jax.Array, *, mode: str, c1, c2):
    """`select_step` on a trial set; a gradient with a NaN/inf makes its slope non-finite
    (steps are finite, and 0 * inf = NaN), so the slope's finiteness tests the whole gradient."""
    slopes = products[:, ROW_S, COL_G]
    finite = jnp.isfinite(trials.value) & jnp.isfinite(slopes) & jnp.isfinite(products[:, ROW_PG, COL_PG])
    index, accepted, any_finite = select_step(trials.value, slopes, value0, products[:, ROW_S, COL_G0], finite,
                                              mode=mode, c1=c1, c2=c2)
    return index, accepted, any_finite, finite


def lowest_finite(points: jax.Array, values: jax.Array, finite: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(point, value) of the trial (points (K, ...), values (K,)) with the lowest finite cost (value
    inf if none)."""
    values = jnp.where(finite, values, jnp.inf)
    best, best_value = jnp.int32(0), values[0]
    for k in range(1, values.shape[0]):
        better = values[k] < best_value
        best, best_value = jnp.where(better, jnp.int32(k), best), jnp.where(better, values[k], best_value)
    return pick(best, points), best_value


@pytree_dataclass
class LineSearchResult:
    """Outcome of one parallel line search (shapes for one problem).

    Attributes:
        x, value, grad: the new point (the old one when no trial was finite), its cost, gradient.
        index: int32, chosen magnitude (position in the scale list).
        accepted: bool, the step satisfies the Armijo condition (False for a noisy step).
        any_finite: bool, some trial had a finite value and gradient.
        min_x, min_value: the trial with the lowest finite cost (`inf` if none), for best-so-far.
        products: (3, 5 + h) the chosen trial's row of `trial_products`.
    """

    x: jax.Array
    value: jax.Array
    grad: jax.Array
    index: jax.Array
    accepted: jax.Array
    any_finite: jax.Array
    min_x: jax.Array
    min_value: jax.Array
    products: jax.Array


def line_search(vg: Callable, x: jax.Array, value: jax.Array, grad: jax.Array, direction: jax.Array,
                args: tuple, *, scales, mode: str, c1, c2, lower=None, upper=None,
                history: Optional[jax.Array] = None, trial_gradients: bool = True,
                value_fn: Optional[Callable] = None) -> LineSearchResult:
    """One parallel line search from `x` along `direction` (all arrays the shape of x).

    Args:
        vg: `(x, *args) -> (value, grad)` for one problem; it is vmapped over the K trials.
        x, value, grad: current point, its cost and gradient.
        direction: the search direction (a magnitude of 1 is the full step).
        args: extra objective arguments, shared by all trials.
        scales: K increasing positive step magnitudes (static).
        mode, c1, c2: acceptance rule, see `select_step`.
        lower, upper: optional box; trials are clipped into it (projected search).
        history: optional (h, n) rows whose products with the chosen step / gradient change /
            projected gradient are wanted too (see `trial_products`).
        trial_gradients: (static) evaluate every trial's gradient (needed by the Wolfe modes); with
            False (mode "armijo" only) the trials get values only and the chosen one its gradient
            (a chosen trial whose gradient is not finite counts as no finite trial).
        value_fn: optional `(x, *args) -> value` for the trials' values when `trial_gradients` is
            False (the objective itself: differentiating it would run a custom_vjp's forward rule,
            e.g. a kernel that also writes gradients); default: `vg`'s value.
    """
    if not trial_gradients:
        return _line_search_values_first(vg, value_fn, x, value, grad, direction, args, scales, mode, c1, c2,
                                         lower, upper, history)
    trials = evaluate_trials(vg, x, direction, args, scales, lower, upper)
    products = trial_products(trials, x, grad, lower, upper, history)
    index, accepted, any_finite, finite = choose(trials, products, value, mode=mode, c1=c1, c2=c2)
    chosen = pick(index, (trials.x, trials.value, trials.grad, products))
    min_x, min_value = lowest_finite(trials.x, trials.value, finite)
    return LineSearchResult(x=jnp.where(any_finite, chosen[0], x), value=jnp.where(any_finite, chosen[1], value),
                            grad=jnp.where(any_finite, chosen[2], grad), index=index, accepted=accepted,
                            any_finite=any_finite, min_x=min_x, min_value=min_value, products=chosen[3])


def check_trial_gradients(mode: str, trial_gradients) -> None:
    """Values-first searches (`trial_gradients` False) exist for the Armijo test only."""
    if trial_gradients is False and mode != "armijo":
        raise ValueError(f"trial_gradients=False needs line_search='armijo' (the {mode} test uses every "
                         "trial's gradient)")


def _line_search_values_first(vg, value_fn, x, value, grad, direction, args, scales, mode, c1, c2, lower, upper,
                              history):
    """`line_search` with values at the K trials and value + gradient at the chosen one only."""
    check_trial_gradients(mode, False)
    k = len(scales)
    points = trial_points(x, direction, scales, lower, upper)
    # without value_fn: the gradient output is unused, so XLA drops the backward pass of vg
    values = jax.vmap(lambda t: jnp.asarray(value_fn(t, *args) if value_fn is not None else vg(t, *args)[0],
                                            x.dtype))(points)
    slopes0 = jnp.sum((points - x[None]).reshape(k, -1) * grad.reshape(1, -1), axis=-1)
    finite = jnp.isfinite(values)
    index, accepted, any_finite = select_step(values, slopes0, value, slopes0, finite, mode="armijo", c1=c1, c2=c2)
    chosen_x = pick(index, points)
    chosen_value, chosen_grad = evaluate(vg, chosen_x, args)
    one = Trials(x=chosen_x[None], value=chosen_value[None], grad=chosen_grad[None])
    products = trial_products(one, x, grad, lower, upper, history)[0]
    moved = (any_finite & jnp.isfinite(chosen_value) & jnp.isfinite(products[ROW_S, COL_G])
             & jnp.isfinite(products[ROW_PG, COL_PG]))
    min_x, min_value = lowest_finite(points, values, finite)
    return LineSearchResult(x=jnp.where(moved, chosen_x, x), value=jnp.where(moved, chosen_value, value),
                            grad=jnp.where(moved, chosen_grad, grad), index=index, accepted=accepted & moved,
                            any_finite=moved, min_x=min_x, min_value=min_value, products=products)
