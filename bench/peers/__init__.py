"""Side-by-side baselines for the benchmarks, each import-guarded (`AVAILABLE`).

- `ompl_rrtconnect`: OMPL 2.0.1 RRTConnect + path simplification on the CPU, with jaxmotion's
  collision check as state and motion validator (peer of bench/graph.py).
- `pinocchio_ik`, `tracik_ik`: pinocchio damped-least-squares IK and TRAC-IK (pytracik), one problem
  at a time on the CPU (peers of bench/ik.py).
"""
