"""Run `python -m bench.<module>` against an earlier jaxmotion (an A/B in one GPU call).

    python bench/snap_run.py .snap/<name> <module> [args...]

<name> holds `jaxmotion/` and `jaxmotion_kernels/` of another commit (`git archive <commit> jaxmotion
jaxmotion_kernels | tar -x -C .snap/<name>`); the benchmark code is this tree's. Both packages are
imported from the snapshot before the benchmark runs, so its own `sys.path` insert of the repo root
no longer matters (`bench/gpu_run.sh`'s SNAP=<dir>).
"""

import runpy
import sys
from pathlib import Path

root = Path(__file__).resolve().parents[1]
snap, module, rest = Path(sys.argv[1]).resolve(), sys.argv[2], sys.argv[3:]
if not (snap / "jaxmotion" / "__init__.py").is_file():
    raise SystemExit(f"snap_run: {snap} has no jaxmotion/ package")
for data in ("robots", "scenes"):  # the packages find their data beside them
    if not (snap / data).exists():
        (snap / data).symlink_to(root / data)
sys.path[:0] = [str(snap), str(root)]
import jaxmotion  # noqa: E402,F401  (from the snapshot)
import jaxmotion_kernels  # noqa: E402,F401

assert Path(jaxmotion.__file__).resolve().is_relative_to(snap), jaxmotion.__file__
print(f"snap_run: jaxmotion from {snap}", flush=True)
sys.argv = [f"bench.{module}"] + rest
runpy.run_module(f"bench.{module}", run_name="__main__", alter_sys=True)
