#!/usr/bin/env bash
# Session 37's A/B of the FK kernel's tile joins inside the geometric planner (graph_s37_concat.md):
# bench.graph with jaxmotion_kernels.kinematics._join2 patched back to the concatenate spelling that
# dbe0779 replaced. On the GPU machine, after `source bench/device_prelude.sh`:
#   bash bench/graph_join_ab.sh "$PWD"; python -m bench.graph --no-ompl --no-batch --limit 20 --name graph_s37_b
cd "$1"
python - --no-ompl --no-batch --limit 20 --name graph_s37_concat <<'PY'
import sys, runpy
from jax import lax
import jaxmotion_kernels.kinematics as K
def join2(a, b):  # the spelling before dbe0779: concatenate of [..., 1] arrays
    nd = a.ndim
    return lax.concatenate([lax.expand_dims(a, (nd,)), lax.expand_dims(b, (nd,))], nd)
K._join2 = join2
sys.argv = ["bench.graph"] + sys.argv[1:]
runpy.run_module("bench.graph", run_name="__main__")
PY
