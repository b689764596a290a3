"""Shared benchmark plumbing: timing on device, result tables with date / device / commit."""

from __future__ import annotations

import datetime
import os
import subprocess
import time
from pathlib import Path

import jax
import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def device_name() -> str:
    d = jax.devices()[0]
    kind = getattr(d, "device_kind", d.platform)
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f.startswith("--xla_gpu"))
    return f"{d.platform}:{kind} x{jax.device_count()} (jax {jax.__version__})" + (f", XLA_FLAGS {flags}" if flags else "")


def commit() -> str:
    env = os.environ.get("JAXMOTION_COMMIT")
    if env:
        return env
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parent, timeout=10)
        sha = out.stdout.strip() or "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, cwd=Path(__file__).resolve().parent,
                               timeout=10).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except Exception:  # no git on the device copy
        return "unknown"


def block(x):
    return jax.tree_util.tree_map(lambda a: a.block_until_ready() if hasattr(a, "block_until_ready") else a, x)


def time_fn(fn, *args, warmup: int = 3, repeat: int = 20, min_time: float = 0.2) -> dict:
    """Median / p10 / p90 wall time (s) of `fn(*args)` with results blocked; compiles in warm-up."""
    t0 = time.perf_counter()
    block(fn(*args))  # compile + first run: printed so a run cut at its limit shows where time went
    print(f"first call {time.perf_counter() - t0:.1f} s", flush=True)
    for _ in range(warmup - 1):
        block(fn(*args))
    times = []
    t_start = time.perf_counter()
    while len(times) < repeat or (time.perf_counter() - t_start < min_time and len(times) < 10 * repeat):
        t0 = time.perf_counter()
        block(fn(*args))
        times.append(time.perf_counter() - t0)
    t = np.array(times)
    return {"median": float(np.median(t)), "p10": float(np.percentile(t, 10)),
            "p90": float(np.percentile(t, 90)), "n": len(t)}


def _fed_back(x, out):
    """x (batch, ...) plus 1e-30 x the first column of `out`'s first non-empty leaf: the next chained
    call's input, so that calls depend on each other and cannot be merged or hoisted."""
    leaf = next(a for a in jax.tree_util.tree_leaves(out) if a.size)
    col = leaf.reshape(leaf.shape[0], -1)[:, :1].reshape((leaf.shape[0],) + (1,) * (x.ndim - 1))
    return x + 1e-30 * col.astype(x.dtype)


def loop_time(fn, x, inner: int = 32, **kw) -> float:
    """Device time (s) of one `fn(x)` call without the per-call dispatch: `inner` calls chained in one
    jitted `fori_loop` (each call's input is x plus 1e-30 x a slice of the previous outputs, so
    calls cannot be merged or hoisted; every output is loop-carried, so none is dead code), the
    median wall time of that loop (`time_fn`) divided by `inner`. x: (batch, ...)."""
    import jax.numpy as jnp

    out0 = jax.eval_shape(fn, x)

    @jax.jit
    def looped(x):
        def body(_, c):
            xi, _ = c
            out = fn(xi)
            return _fed_back(xi, out), out
        init = (x, jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), out0))
        return jax.lax.fori_loop(0, inner, body, init)

    return time_fn(looped, x, **kw)["median"] / inner


def chain_time(fn, x, inner: int = 8, **kw) -> float:
    """Device time (s) of one `fn(x)` call without a loop: `inner` calls written out one after another
    in one jitted function (each call's input is x plus 1e-30 x a slice of the previous outputs, and
    every call's outputs are returned, so none is dead code), the median wall time of that function
    divided by `inner`. Unlike `loop_time` it pays no loop trip per call (a while loop's per-trip cost
    on a GPU, ~30 us, is most of a small FK call there); it still pays one dispatch per `inner` calls."""
    @jax.jit
    def chained(x):
        outs = []
        for _ in range(inner):
            out = fn(x)
            x = _fed_back(x, out)
            outs.append(out)
        return x, outs

    return time_fn(chained, x, **kw)["median"] / inner


def typed_override(old, v: str, spec: str):
    """A `--variant` value `v` typed as the field's default `old`: True / False for a bool (and for a
    field whose default is None), "None" for None, an int for another field whose default is None."""
    if v == "None":
        return None
    if isinstance(old, bool) or (old is None and v in ("True", "False")):  # bool("False") is True
        if v not in ("True", "False"):
            raise SystemExit(f"expected True or False, got {v!r} in --variant {spec!r}")
        return v == "True"
    return int(v) if old is None else type(old)(v)


def field_overrides(base, items, spec: str) -> dict:
    """'field=value' items (each may hold several, comma-separated) -> {field: value typed as
    `base`'s field, `typed_override`}; a field `base` (a dataclass) lacks exits naming its class."""
    kw = {}
    for item in (i for s in items for i in s.split(",") if i):
        k, _, v = item.partition("=")
        if not hasattr(base, k):
            raise SystemExit(f"unknown {type(base).__name__} field {k!r} in {spec!r}")
        kw[k] = typed_override(getattr(base, k), v, spec)
    return kw


def plan_via_batch(robot, world, start, goal, cfg, key=None, meshes=None):
    """`jm.plan` as it ran up to session 40, the peer of today's single program: `plan_batch` of one
    problem, then a jitted slice of its result (three dispatches and eager reshapes per query)."""
    from jaxmotion.planning import motion_gen as mg

    return mg._first_of_batch(mg.plan_batch(robot, world, start[None], mg._as_batch_of_one(goal), cfg, key, meshes))


def markdown_table(header: list[str], rows: list[list]) -> list[str]:
    """The lines of a markdown table, numbers formatted by `_fmt`."""
    return (["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join(_fmt(v) for v in r) + " |" for r in rows])


def write_table(name: str, title: str, header: list[str], rows: list[list], notes: str = "",
                extra_sections: str = "", quiet: bool = False) -> Path:
    """Write bench/results/<name>.md with date, device, commit, and a markdown table."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    lines = [f"# {title}", "",
             f"- date: {datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
             f"- device: {device_name()}",
             f"- commit: {commit()}", ""]
    if notes:
        lines += [notes, ""]
    lines += markdown_table(header, rows)
    if extra_sections:
        lines += ["", extra_sections]
    path = RESULTS / f"{name}.md"
    path.write_text("\n".join(lines) + "\n")
    out = os.environ.get("OUT")
    if out:  # the device run brings $OUT back
        Path(out, f"{name}.md").write_text("\n".join(lines) + "\n")
    if not quiet:
        print("\n".join(lines))
    return path


class LiveRows(list):
    """Table rows that rewrite bench/results/<name>.md (marked PARTIAL) after every append, so a
    run stopped at its time limit still leaves what it measured. The final `write_table` call
    replaces the partial table."""

    def __init__(self, name: str, title: str, header: list[str], notes: str = ""):
        super().__init__()
        self.name, self.title, self.header, self.notes = name, title, header, notes

    def append(self, row):
        super().append(row)
        print("row:", " | ".join(_fmt(v) for v in row), flush=True)
        try:
            write_table(self.name, self.title, self.header, list(self),
                        "PARTIAL: this run stopped before the table was complete; rows so far.\n\n" + self.notes,
                        quiet=True)
        except Exception as e:  # never lose the measurement itself
            print(f"partial table not written: {e}", flush=True)


def _fmt(v) -> str:
    if isinstance(v, float):
        if v == 0 or 1e-3 <= abs(v) < 1e5:
            return f"{v:.4g}"
        return f"{v:.3e}"
    return str(v)
