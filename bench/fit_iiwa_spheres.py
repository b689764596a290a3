"""Fit the KUKA iiwa 14's collision spheres from its MJCF meshes; regenerate its robot config.

    python bench/fit_iiwa_spheres.py                 # fit every link, write bench/results/fit_iiwa_spheres.md
    python bench/fit_iiwa_spheres.py --write-config  # ... and rewrite robots/kuka_iiwa_14/kuka_iiwa_14.yml
    python bench/fit_iiwa_spheres.py --quick         # one link, small sample counts (CPU smoke run)

The yml is generated entirely by this script (edit the constants here, not the yml): the sphere set
comes from `fit_spheres` on each body's mesh geoms in the body frame, and `self_collision_ignore`
from the kinematic tree and the fitted spheres (parent-child pairs always; grandparent pairs where
spheres overlap at the zero or the retract configuration). The script then checks that no pair left
for self-collision checking overlaps at those configurations.

Peer: the Drake sphere set that the MJCF carries as primitive collision geoms (class "collision"),
scored with the same coverage / over-volume measure.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from bench._common import write_table  # noqa: E402
from bench._spheres import checked_overlaps, fit_all, floats, ignore_lines, overlapping_pairs, rounded, sphere_lines  # noqa: E402
from jaxmotion.geometry.sphere_fit import mjcf_body_meshes, sphere_fit_quality  # noqa: E402

ROBOT_DIR = ROOT / "robots" / "kuka_iiwa_14"
MODEL = ROBOT_DIR / "iiwa14.xml"
CONFIG = ROBOT_DIR / "kuka_iiwa_14.yml"

# spheres per body (51 in all): more where the shape is long, bent or flat (link5's wrist fork),
# fewer on the static base
SPHERES_PER_LINK = {"base": 6, "link1": 7, "link2": 7, "link3": 6, "link4": 7, "link5": 8, "link6": 5,
                    "link7": 5}
COVERAGE_TARGET = 0.999  # of the fit's own surface samples; the committed set is checked at >= 0.99
SEED = 0
N_STARTS = 5  # refine every greedy start (fit_spheres tries 5 slacks); offline, so spend the time
# KUKA LBR iiwa 14 R820 datasheet axis speeds (85, 85, 100, 75, 130, 135, 135 deg/s)
VELOCITY_LIMIT = [1.483, 1.483, 1.745, 1.308, 2.268, 2.356, 2.356]
ACCELERATION_LIMIT = 15.0
JERK_LIMIT = 500.0
# elbow bent, tool pointing down in front of the base; checked collision-free below
RETRACT = [0.0, 0.5, 0.0, -1.6, 0.0, 1.0, 0.0]
TOOL_FRAMES = ["attachment"]  # the flange body of the MJCF (45 mm beyond link7's origin)


def drake_spheres(model: mujoco.MjModel, link: str) -> tuple[np.ndarray, np.ndarray]:
    b = model.body(link).id
    gs = [g for g in range(model.ngeom)
          if model.geom_bodyid[g] == b and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE]
    return np.asarray(model.geom_pos[gs]), np.asarray(model.geom_size[gs, 0])


def world_spheres(model: mujoco.MjModel, q, spheres: dict) -> dict[str, np.ndarray]:
    """{link: (n, 4) world-frame spheres} at joint configuration q (mujoco FK)."""
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    out = {}
    for link, (c, r) in spheres.items():
        b = model.body(link).id
        R = data.xmat[b].reshape(3, 3)
        out[link] = np.concatenate([c @ R.T + data.xpos[b], r[:, None]], axis=1)
    return out


def overlapping_link_pairs(model, q, spheres: dict) -> dict[tuple[str, str], float]:
    """{(a, b): deepest penetration} for link pairs with overlapping spheres at q."""
    return overlapping_pairs(world_spheres(model, q, spheres))


def derive_ignore(model, spheres: dict, configs) -> dict[str, list[str]]:
    """Parent-child pairs always; grandparent pairs that overlap at any of `configs`."""
    links = list(spheres)
    parent = {model.body(i).name: model.body(int(model.body_parentid[i])).name for i in range(1, model.nbody)}
    adjacent = {(a, b) for a in links for b in links if parent.get(b) == a}
    grand = {(a, b) for a in links for b in links if parent.get(parent.get(b, ""), None) == a}
    overlap = set()
    for q in configs:
        overlap |= set(overlapping_link_pairs(model, q, spheres))
    ignore = {}
    for a, b in sorted(adjacent | {p for p in grand if p in overlap or p[::-1] in overlap},
                       key=lambda p: (links.index(p[0]), links.index(p[1]))):
        ignore.setdefault(a, []).append(b)
    return ignore


def check_self_collision(model, spheres, ignore, configs) -> list[str]:
    """Problems: checked (not ignored) link pairs that overlap at one of `configs`."""
    return checked_overlaps({name: world_spheres(model, q, spheres) for name, q in configs.items()}, ignore)


def config_text(quality: dict, spheres: dict, ignore: dict) -> str:
    """The robot config yml; quality: {link: (coverage, over-volume)} of the committed spheres."""
    lines = [
        "# jaxmotion robot config (format documented in robots/README.md)",
        "# GENERATED by bench/fit_iiwa_spheres.py --write-config: edit the script, not this file.",
        "# Position limits come from the MJCF; collision spheres were fitted to each body's meshes",
        "# (jaxmotion.geometry.sphere_fit.fit_spheres); beside each link: coverage (fraction of the mesh",
        "# surface within 1 mm of a sphere) and over-volume (sphere volume outside the mesh / mesh volume).",
        "name: kuka_iiwa_14",
        "description: KUKA LBR iiwa 14 R820 (MJCF from MuJoCo Menagerie, BSD-3-Clause); velocity limits",
        "  from the KUKA datasheet; collision spheres fitted by jaxmotion.",
        f"model: {MODEL.name}",
        "base_link: base",
        f"tool_frames: [{', '.join(TOOL_FRAMES)}]",
        f"velocity_limit: {floats(VELOCITY_LIMIT)}",
        f"acceleration_limit: {ACCELERATION_LIMIT}",
        f"jerk_limit: {JERK_LIMIT}",
        f"retract: {floats(RETRACT)}",
        "lock_joints: {}",
    ]
    lines += sphere_lines(spheres, {link: f"coverage {cov:.4f}, over-volume {over:.2f}"
                                    for link, (cov, over) in quality.items()})
    lines += ignore_lines(ignore, "parent-child links; grandparents overlapping at zero / retract")
    lines.append("self_collision_buffer:  # metres added to each link's radii for self-collision only")
    for link in spheres:
        lines.append(f"  {link}: 0.0")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one link, small sample counts")
    ap.add_argument("--write-config", action="store_true", help=f"rewrite {CONFIG.relative_to(ROOT)}")
    args = ap.parse_args(argv)
    if args.quick and args.write_config:
        ap.error("--quick fits are not for committing; drop --quick to write the config")
    counts = {"link6": SPHERES_PER_LINK["link6"]} if args.quick else SPHERES_PER_LINK
    model = mujoco.MjModel.from_xml_path(str(MODEL))
    t0 = time.perf_counter()
    fits, secs = fit_all(mjcf_body_meshes(MODEL), counts, args.quick, COVERAGE_TARGET, SEED, n_starts=N_STARTS)
    spheres = {link: rounded(f) for link, f in fits.items()}

    meshes = mjcf_body_meshes(MODEL)
    rows, quality = [], {}
    n_q = 4000 if args.quick else 20000
    for link, f in fits.items():
        c, r = spheres[link]
        cov, over = quality[link] = sphere_fit_quality(meshes[link], c, r, n_q, n_volume_samples=5 * n_q,
                                                       seed=1)
        dc, dr = drake_spheres(model, link)
        dcov, dover = sphere_fit_quality(meshes[link], dc, dr, n_q, n_volume_samples=5 * n_q, seed=1)
        rows.append([link, len(r), cov, over, secs[link], len(dr), dcov, dover])

    notes = [f"Coverage: fraction of {n_q} surface samples within 1 mm of a sphere. Over-volume: volume "
             "of the sphere union outside the mesh / mesh volume (Monte Carlo; non-watertight meshes use "
             "their filled voxelisation). Ours: the fitted set rounded as committed; peer: the Drake "
             f"spheres in the MJCF's collision geoms. Coverage target {COVERAGE_TARGET}, seed {SEED}."]
    if not args.quick:
        zero = np.zeros(model.nq)
        ignore = derive_ignore(model, spheres, [zero, np.asarray(RETRACT)])
        bad = check_self_collision(model, spheres, ignore, {"zero": zero, "retract": np.asarray(RETRACT)})
        notes.append(f"Self-collision ignore pairs: {sum(len(v) for v in ignore.values())}; checked pairs "
                     f"overlapping at zero / retract: {bad or 'none'}.")
        if bad:
            print("self-collision at zero / retract:\n  " + "\n  ".join(bad), file=sys.stderr)
        if args.write_config:
            if bad:
                print("not writing the config: fix RETRACT or the sphere counts", file=sys.stderr)
                return 1
            CONFIG.write_text(config_text(quality, spheres, ignore))
            print(f"wrote {CONFIG}")
    notes.append(f"Total fit wall time {time.perf_counter() - t0:.1f} s (host, numpy + trimesh).")
    write_table("fit_iiwa_spheres", "iiwa 14 sphere fit: jaxmotion fit_spheres vs the MJCF's Drake spheres",
                ["link", "n ours", "coverage ours", "over-volume ours", "fit s", "n Drake",
                 "coverage Drake", "over-volume Drake"], rows, notes="\n\n".join(notes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
