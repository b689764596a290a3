"""bench.plan_launches' launch counter on compiled programs whose launches are known by construction."""

import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.plan_launches import launch_counts  # noqa: E402


def _program(trips: int, inner: int):
    def f(x, n):
        def body(i, x):  # an inner loop of known trips inside the outer loop's body
            x = jax.lax.fori_loop(0, inner, lambda j, y: jnp.tanh(y @ y.T * 0.01 + 0.1), x)
            return jnp.sin(x) + i
        x = jax.lax.fori_loop(0, trips, body, x)
        # a loop XLA cannot bound: its trips are data
        return jax.lax.while_loop(lambda c: c[0] < n, lambda c: (c[0] + 1, c[1] * 1.1), (0, x))[1]
    return jax.jit(f).lower(jnp.ones((8, 8)), jnp.int32(3)).compile().as_text()


def test_launch_counts_scale_with_trips_and_locate_loops():
    base = launch_counts(_program(6, 4))
    outer, inner, dyn = base["loops"]
    assert (outer["trips"], inner["trips"], dyn["trips"]) == (6, 4, None)
    assert (outer["depth"], inner["depth"], dyn["depth"]) == (0, 1, 0)
    assert inner["calls"] == 6  # runs once per outer trip
    # the outer body holds the whole inner loop: its launches per trip include all inner trips
    assert outer["per_trip"] > inner["launches"] >= 4 * inner["per_trip"]
    assert all("test_bench_launches.py" in lp["where"] for lp in base["loops"])
    # doubling a loop's trips adds exactly its launches per trip once more per added trip
    more_outer = launch_counts(_program(12, 4))
    assert more_outer["launches"] - base["launches"] == 6 * outer["per_trip"]
    more_inner = launch_counts(_program(6, 8))
    assert more_inner["launches"] - base["launches"] == 6 * 4 * inner["per_trip"]
    # a dynamic loop is counted at the trips asked for; every loop trip syncs with the host once
    three = launch_counts(_program(6, 4), dynamic_trips=3)
    assert three["launches"] - base["launches"] == 2 * dyn["per_trip"]
    assert three["syncs"] - base["syncs"] == 2


def test_kernel_profile_gaps_and_the_host_events_inside_them():
    """bench.kernel_profile on a synthetic trace: the device idle between kernels is charged to
    the kernel before each gap, and the host spans open during a long gap are summed by name."""
    from bench.kernel_profile import device_events, host_in_gaps, host_outside_span, idle_gaps

    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}}]

    def ev(pid, name, ts, dur, **args):
        return {"ph": "X", "pid": pid, "tid": 0, "name": name, "ts": ts, "dur": dur, "args": args}

    kernels = [ev(1, "k1", 0, 10, hlo_op="k1", hlo_module="m"), ev(1, "k2", 500, 10, hlo_op="k2", hlo_module="m"),
               ev(1, "k3", 520, 10, hlo_op="k3", hlo_module="m"), ev(1, "z", 100, 50, hlo_op="z", hlo_module="other")]
    host = [ev(2, "Execute", 0, 600), ev(2, "GraphUpdate", 100, 300), ev(2, "late", 505, 15)]
    events = meta + kernels + host
    dev = device_events({"traceEvents": events})
    assert {e["name"] for e in dev} == {"k1", "k2", "k3", "z"}
    calls = [(0.0, 0.001)]  # one call: trace time 0 to 1000 us
    gaps = idle_gaps(dev, calls, 0.0, {}, "m", 10)
    assert gaps[0][0] == "k1" and gaps[0][2] == 490.0 and gaps[0][3] == 1  # the other module's kernel is not ours
    rows = {r[0]: r[1:] for r in host_in_gaps(events, dev, calls, 0.0, "m", min_gap_us=200)}
    assert rows == {"Execute": [490.0, 1, 1], "GraphUpdate": [300.0, 1, 1]}  # the 10 us gap is below the bar
    # before the first kernel (0-0 us: empty) and after the last (530-1000 us; 'late' ends before)
    out = {r[0]: r[1:] for r in host_outside_span(events, dev, calls, 0.0, "m")}
    assert out == {"Execute": [70.0, 1, 1]}


def test_kernel_profile_groups_graph_kernels_by_launch():
    """Command-buffer kernels are grouped by graph and launch (correlation id); the host's
    cuGraphLaunch spans inside the calls are summed by name."""
    from bench.kernel_profile import device_events, graph_launches

    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}}]

    def ev(pid, name, ts, dur, **args):
        return {"ph": "X", "pid": pid, "tid": 0, "name": name, "ts": ts, "dur": dur, "args": args}

    g = dict(hlo_module="m", hlo_op="command_buffer_1", cuda_graph_id="7")
    kernels = [ev(1, "a", 0, 10, correlation_id="1", **g), ev(1, "b", 10, 10, correlation_id="1", **g),
               ev(1, "a", 100, 10, correlation_id="2", **g), ev(1, "b", 110, 10, correlation_id="2", **g),
               ev(1, "c", 200, 5, hlo_op="fusion", hlo_module="m")]
    host = [ev(2, "cuGraphLaunch (CudaGraph:7)", 50, 40), ev(2, "cuGraphLaunch (CudaGraph:7)", 2000, 99)]
    events = meta + kernels + host
    rows = graph_launches(events, device_events({"traceEvents": events}), [(0.0, 0.001)], 0.0, "m")
    assert rows == [["device", "command_buffer_1 (graph 7)", 2.0, 2.0, 40.0],
                    ["host", "cuGraphLaunch (CudaGraph:7)", 1.0, 40.0, 40.0]]  # the second launch is after the call


def test_kernel_profile_fusion_layouts_name_shapes_and_roots():
    """`fusion_signatures` reads a fusion's result, operand and fused-root shapes from compiled HLO: a
    transpose-only program shows the transposed layout, and a non-fusion op is left out."""
    from bench.kernel_profile import fusion_signatures

    text = jax.jit(lambda x: jnp.sin(x).T * 2.0 + 1.0).lower(jnp.ones((16, 8))).compile().as_text()
    fusions = re.findall(r"^\s*(?:ROOT\s+)?%([\w.\-]+) = [^\n]* fusion\(", text, re.M)
    assert fusions, text
    rows = fusion_signatures(text, ["cb:" + fusions[0].replace(".", "_")] + fusions + ["no_such_op"])
    assert len(rows) == len(fusions) + 1  # the kernel-name spelling found too; the unknown op dropped
    name, shape, operands, root = rows[0]
    assert "f32[8,16]" in shape and "f32[16,8]" in operands, rows[0]
    assert "->" in root and "f32[" in root
