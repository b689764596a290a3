"""Helpers shared by the sphere-fitting scripts (bench/fit_iiwa_spheres.py, bench/fit_franka_spheres.py).

Robot-agnostic: rounding a fit for committing, the number format and the sphere / ignore-list blocks
of a generated robot config yml, and overlap checks of world-frame sphere sets (posed by whatever
kinematics the caller has: mujoco for the iiwa's MJCF, jaxmotion's FK for the Franka's URDF).
"""

from __future__ import annotations

import numpy as np

from bench._common import time_fn

DECIMALS = 4  # metres: 0.1 mm


def rounded(fit, radii=None) -> tuple[np.ndarray, np.ndarray]:
    """Centres rounded to DECIMALS; each radius grown by its centre's shift and rounded up, so
    rounding never uncovers a point. `fit`: a SphereFit, or (n, 3) centres with `radii` (n,)."""
    centers = np.asarray(fit.centers if radii is None else fit, dtype=np.float64)
    radii = np.asarray(fit.radii if radii is None else radii, dtype=np.float64)
    q = 10.0**-DECIMALS
    c = np.round(centers, DECIMALS)
    shift = np.linalg.norm(c - centers, axis=1)
    r = np.ceil((radii + shift) / q - 1e-9) * q
    return c, np.round(r, DECIMALS)


def _num(x: float) -> str:
    """Fixed point with DECIMALS digits, trailing zeros dropped but one decimal kept: 1.0, 0.0768."""
    t = f"{float(x):.{DECIMALS}f}".rstrip("0")
    t = t + "0" if t.endswith(".") else t
    return "0.0" if t in ("-0.0", "0.0") else t


def floats(v) -> str:
    """A yml flow list of numbers in `_num` format: [0.0, -0.03, 0.12]."""
    return "[" + ", ".join(_num(x) for x in np.asarray(v, dtype=float).reshape(-1)) + "]"


def sphere_lines(spheres: dict, comments: dict | None = None) -> list[str]:
    """The `collision_spheres:` block of a robot config; spheres: {link: (centres (n, 3), radii (n,))},
    comments: {link: text after the link's key}."""
    lines = ["collision_spheres:"]
    for link, (c, r) in spheres.items():
        note = (comments or {}).get(link)
        lines.append(f"  {link}:" + (f"  # {note}" if note else ""))
        for ci, ri in zip(c, r):
            lines.append(f"  - {{center: {floats(ci)}, radius: {_num(ri)}}}")
    return lines


def ignore_lines(ignore: dict, comment: str = "") -> list[str]:
    """The `self_collision_ignore:` block; ignore: {link: [links]} in the order to write."""
    lines = ["self_collision_ignore:" + (f"  # {comment}" if comment else "")]
    for a, bs in ignore.items():
        lines.append(f"  {a}: [{', '.join(bs)}]")
    return lines


def overlapping_pairs(world: dict[str, np.ndarray]) -> dict[tuple[str, str], float]:
    """{(a, b): deepest penetration} for link pairs whose spheres overlap; world: {link: (n, 4)
    world-frame spheres (x, y, z, r)}, pairs in the order of `world`'s keys."""
    links = list(world)
    out = {}
    for i, a in enumerate(links):
        for b in links[i + 1:]:
            d = np.linalg.norm(world[a][:, None, :3] - world[b][None, :, :3], axis=-1)
            pen = float(np.max(world[a][:, None, 3] + world[b][None, :, 3] - d))
            if pen > 0:
                out[(a, b)] = pen
    return out


def symmetric_pairs(ignore: dict) -> set[tuple[str, str]]:
    """{(a, b), (b, a)} for every pair of an ignore mapping {a: [b, ...]}."""
    skip = {(a, b) for a, bs in ignore.items() for b in bs}
    return skip | {(b, a) for a, b in skip}


def checked_overlaps(worlds: dict[str, dict], ignore: dict) -> list[str]:
    """Problems: checked (not ignored) link pairs that overlap; worlds: {config name: {link: (n, 4)
    world-frame spheres}}."""
    skip = symmetric_pairs(ignore)
    bad = []
    for name, world in worlds.items():
        for pair, pen in overlapping_pairs(world).items():
            if pair not in skip:
                bad.append(f"{name}: {pair[0]}-{pair[1]} overlap by {pen * 1000:.1f} mm")
    return bad


def fit_all(meshes: dict, counts: dict[str, int], quick: bool, coverage_target: float, seed: int,
            **full_kw) -> tuple[dict, dict]:
    """{link: SphereFit}, {link: seconds}: `fit_spheres` on meshes[link] with counts[link] spheres;
    `quick`: small sample counts (smoke runs), else `full_kw` (e.g. n_starts)."""
    from jaxmotion.geometry.sphere_fit import fit_spheres

    kw = (dict(n_surface_samples=1000, n_quality_samples=4000, max_candidates=600, n_starts=1) if quick
          else full_kw)
    fits, secs = {}, {}
    for link, n in counts.items():
        out = {}

        def run(link=link, n=n, out=out):
            out["fit"] = fit_spheres(meshes[link], n, coverage_target=coverage_target, seed=seed, **kw)
            return out["fit"].radii

        secs[link] = time_fn(run, warmup=0, repeat=1, min_time=0.0)["median"]
        fits[link] = out["fit"]
        print(f"{link}: {n} spheres, coverage {fits[link].coverage:.4f}, over-volume "
              f"{fits[link].over_volume:.3f}, {secs[link]:.1f} s", flush=True)
    return fits, secs
