"""The tight sphere patch of bench/patch_franka_spheres.py (`--tight`): it covers what the base spheres
leave out, and no added sphere reaches more than the bulge b (+ margin) out of the mesh."""

import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import fit_franka_spheres as F  # noqa: E402
from bench import patch_franka_spheres as P  # noqa: E402


@pytest.mark.parametrize("mesh", [trimesh.creation.box((0.2, 0.1, 0.06)),
                                  trimesh.creation.cylinder(0.04, 0.15, sections=24)], ids=["box", "cylinder"])
def test_tight_patch_covers_and_bounds_bulge(mesh):
    b = 0.01
    base = (np.array([[0.0, 0.0, 0.0]]), np.array([0.02]))  # covers a little of the middle, nothing of the surface
    pts = F.surface_samples(mesh, 20000, [0, 1])
    c, r = P.tight_patch(pts, base, mesh, b, [0, 2])
    assert len(r) > 0 and np.all(r > 0)
    assert F.outside(pts, np.concatenate([base[0], c]), np.concatenate([base[1], r])).max() <= 1e-9
    # fresh samples miss by little: the margin is sized for the script's 200k samples per link; these
    # 20k are sparser
    fresh = F.surface_samples(mesh, 20000, [0, 3])
    assert F.outside(fresh, np.concatenate([base[0], c]), np.concatenate([base[1], r])).max() <= 2 * P.TIGHT_MARGIN
    # every centre inside the mesh, every sphere within b + margin of the surface (the depth bound)
    depth = trimesh.proximity.signed_distance(mesh, c)
    assert np.all(depth >= -1e-9)
    assert np.all(r <= depth + b + P.TIGHT_MARGIN + 1e-9)
    assert F.bulge(mesh, c, r, 4000, [0, 4]) <= b + P.TIGHT_MARGIN + 1e-6
