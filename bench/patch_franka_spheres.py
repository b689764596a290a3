"""cuRobo's Franka spheres patched where they leave the collision meshes uncovered: how many are needed.

    python bench/patch_franka_spheres.py           # writes bench/results/patch_franka_spheres.md
    python bench/patch_franka_spheres.py --tight   # writes bench/results/patch_franka_spheres_tight.md

cuRobo's 61 spheres (`franka_panda`) leave up to 65 mm of panda_link5's collision mesh (and 90 mm of
link6's, 15 mm of the hand's) outside every sphere, so a plan free of collision for the spheres can
hit an obstacle with its meshes: `jaxmotion.validate` calls that a false success (two of 24 hard
MotionBenchMaker problems on the CPU, both panda_link5 against a cuboid:
bench/results/motion_gen_cpu_default_h100fails.md). The conservative fitted set (`franka_panda_fitted`)
covers the meshes but sticks out of them everywhere, which puts ~40 of the 700 MotionBenchMaker starts
and goals (whose meshes are free) in collision.

This set keeps cuRobo's spheres and adds, per link, spheres of the fitted set chosen greedily: while
any of N_SAMPLES surface samples (plus the mesh vertices) of the link's mesh lies outside the union,
the fitted sphere that covers most of them is added. The fitted set covers every sample (it was grown
to), so the patched union does too; it reaches out of the mesh only where a needed fitted sphere does.
Self-collision: cuRobo's ignore pairs and buffers; the script checks that no checked pair overlaps at
the retract or zero configuration. Reported: spheres added per link, max outside before / after on
fresh samples, whole-robot coverage at random configurations, and the MotionBenchMaker starts / goals
in collision under cuRobo's, the patched and the fitted set.

Result (2026-12-18): every link needs every one of its fitted spheres (cuRobo's miss a part of each
fitted sphere's share), so the patched set is cuRobo's plus all of the fitted set, with the fitted
set's invalid starts / goals: no robot config is generated from it.

`--tight` patches with spheres that reach at most a bulge b out of the mesh instead: candidate
centres p inside the mesh (surface samples pushed inwards by a few depths, the vertices pushed along
their normals, the filled voxels) get radius depth(p) + b, so any point of the sphere outside the
mesh is within b of the surface (the segment from p to it crosses the surface at least depth(p) from
p); a sample no candidate reaches gets a sphere of radius b centred on it. The same greedy cover picks
them, per link and b. Reported: spheres added and the MotionBenchMaker starts / goals they put in
collision.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import yaml  # noqa: E402

from bench import fit_franka_spheres as F  # noqa: E402
from bench._common import write_table  # noqa: E402
from bench._spheres import checked_overlaps, floats, sphere_lines  # noqa: E402

NAME = "franka_panda_patched"
FITTED = ROOT / "robots" / "franka_panda_fitted" / "franka_panda_fitted.yml"
N_SAMPLES = 200_000  # surface samples per link deciding which fitted spheres are added
SEED = 0


def fitted_spheres(links) -> dict:
    cfg = yaml.safe_load(FITTED.read_text())["collision_spheres"]
    return {link: (np.array([s["center"] for s in cfg[link]], float), np.array([s["radius"] for s in cfg[link]], float))
            for link in links}


def patch(points: np.ndarray, base: tuple, extra: tuple) -> list[int]:
    """Indices of `extra` spheres added greedily until no point lies outside base + added."""
    out = F.outside(points, *base) > 0.0
    pts = points[out]
    c, r = extra
    inside = np.linalg.norm(pts[:, None] - c[None], axis=-1) <= r[None]  # (P, n_extra)
    chosen: list[int] = []
    left = np.ones(len(pts), bool)
    while left.any():
        gain = inside[left].sum(0)
        k = int(np.argmax(gain))
        if gain[k] == 0:
            raise RuntimeError(f"{int(left.sum())} samples outside every sphere of the fitted set")
        chosen.append(k)
        left &= ~inside[:, k]
    return sorted(chosen)


TIGHT_DEPTHS = (0.005, 0.01, 0.015, 0.02, 0.03, 0.04, 0.06)  # m, besides b / 2 and 2 b
TIGHT_MARGIN = 5e-4  # m added to every tight radius: what the samples may miss between them


def tight_candidates(mesh, bulge_m: float, seed) -> tuple[np.ndarray, np.ndarray]:
    """(centres (n, 3), radii (n,)) of spheres inside-centred in `mesh` that reach <= bulge_m out of it."""
    import trimesh

    from jaxmotion.geometry.sphere_fit import _sample_surface

    p, n = _sample_surface(mesh, 1500, np.random.default_rng(seed))
    v, vn = np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals)
    c = np.concatenate([p - d * n for d in (0.5 * bulge_m, *TIGHT_DEPTHS)]
                       + [v - 0.5 * bulge_m * vn, v - 2.0 * bulge_m * vn,
                          mesh.voxelized(mesh.extents.max() / 30).fill().points])
    depth = trimesh.proximity.signed_distance(mesh, c)  # > 0 inside
    keep = depth > 5e-4
    return c[keep], depth[keep] + bulge_m


def tight_patch(points: np.ndarray, base: tuple, mesh, bulge_m: float, seed) -> tuple[np.ndarray, np.ndarray]:
    """Spheres reaching <= bulge_m (+ TIGHT_MARGIN) out of `mesh`, chosen greedily until every point
    outside `base` is covered; the greedy works on subsets of <= 4000 of the points left."""
    from scipy.spatial import cKDTree

    pts = points[F.outside(points, *base) > 0.0]
    c, r = tight_candidates(mesh, bulge_m, seed)
    reach = np.full(len(pts), np.inf)  # by candidate chunks: F.outside would hold (65536, all candidates)
    for s in range(0, len(r), 256):
        reach = np.minimum(reach, F.outside(pts, c[s:s + 256], r[s:s + 256]))
    lone = pts[reach > -1e-12]  # reached by no candidate (or only just): a sphere of radius b on each
    c, r = np.concatenate([c, lone]), np.concatenate([r, np.full(len(lone), bulge_m)])
    chosen: list[int] = []
    left = np.ones(len(pts), bool)
    rng = np.random.default_rng(seed)
    while left.any():
        sub = np.flatnonzero(left)
        sub = rng.choice(sub, min(4000, len(sub)), replace=False)
        sets = [np.asarray(x, int) for x in cKDTree(pts[sub]).query_ball_point(c, r)]
        alive = np.ones(len(sub), bool)
        while alive.any():
            gain = [alive[x].sum() for x in sets]
            k = int(np.argmax(gain))
            if gain[k] == 0:  # float rounding between the two distance computations
                raise RuntimeError(f"{int(alive.sum())} samples reached by no candidate sphere")
            chosen.append(k)
            alive[sets[k]] = False
        left = F.outside(pts, c[chosen], r[chosen]) > 1e-12
    return c[chosen], r[chosen] + TIGHT_MARGIN


def tight_main(bulges_mm, link_sets, n_samples: int = N_SAMPLES) -> int:
    """bench/results/patch_franka_spheres_tight.md: spheres added and MotionBenchMaker starts / goals in
    collision for cuRobo's set patched with tight spheres of each bulge on each set of links
    (link_sets: [(links, bulges in mm, or None for bulges_mm)])."""
    import jaxmotion as jm

    t0 = time.perf_counter()
    links = list(F.SPHERES_PER_LINK)
    meshes = F.link_meshes(links)
    peer = F.peer_spheres(links)
    robots, rows = {"cuRobo (franka_panda)": jm.load_robot("franka_panda")}, []
    for which, bulges in link_sets:
        for b in bulges or bulges_mm:
            spheres, added = dict(peer), {}
            for link in which:
                k = links.index(link)
                pts = F.surface_samples(meshes[link], n_samples, [SEED, 11, k])
                c, r = tight_patch(pts, peer[link], meshes[link], b * 1e-3, [SEED, 13, k])
                spheres[link] = (np.concatenate([peer[link][0], c]), np.concatenate([peer[link][1], r]))
                added[link] = len(r)
                fresh = F.surface_samples(meshes[link], n_samples, [SEED, 12, k])
                print(f"b {b} mm {link}: +{len(r)}, max outside {F.outside(fresh, *spheres[link]).max() * 1e3:.2f} mm, "
                      f"bulge {F.bulge(meshes[link], c, r, 10000, [SEED, 5]) * 1e3:.2f} mm", flush=True)
            robot, bad_self = patched_robot(spheres, added)
            name = f"b {b} mm on {', '.join(which)}"
            robots[name] = robot
            rows.append([name, sum(added.values()), robot.n_spheres, ", ".join(bad_self) or "none"])
    _, mbm = F.mbm_collisions(robots)
    rows = [[*row, mbm[row[0]]["start"], mbm[row[0]]["goal"], mbm[row[0]]["either"],
             ", ".join(f"{k} {v}" for k, v in mbm[row[0]]["links"].items()) or "-"] for row in rows]
    base = mbm["cuRobo (franka_panda)"]
    notes = (f"cuRobo's spheres (robots/franka_panda/franka_panda.yml) plus, on the links named, spheres reaching at most "
             f"b (+{TIGHT_MARGIN * 1e3:g} mm) out of the link's URDF collision mesh, chosen greedily until all of "
             f"{n_samples} surface samples plus the vertices are inside (`--tight`, module docstring). MotionBenchMaker: "
             "the 700 problems (cage Cube1 shrunk 4 cm), whose start and goal meshes are all free (fit_franka_spheres.md); "
             f"cuRobo's set puts {base['either']} in collision. Self: checked pairs overlapping at retract / zero. "
             f"Wall time {time.perf_counter() - t0:.0f} s (CPU).")
    write_table("patch_franka_spheres_tight", "Franka Panda: cuRobo's spheres patched with tight spheres (bulge <= b)",
                ["patch", "added", "spheres", "self overlaps", "MBM start", "MBM goal", "MBM either", "links in the world"],
                rows, notes=notes)
    return 0


def config_text(spheres: dict, added: dict) -> str:
    """franka_panda.yml with its collision spheres replaced by the patched set (everything else kept)."""
    peer_text = F.PEER_CONFIG.read_text()
    peer = yaml.safe_load(peer_text)
    head = [
        "# jaxmotion robot config (format documented in robots/README.md)",
        "# GENERATED by bench/patch_franka_spheres.py (loaded for its measurements, not bundled).",
        "# cuRobo's spheres (../franka_panda/franka_panda.yml) plus, per link, the spheres of",
        "# ../franka_panda_fitted/franka_panda_fitted.yml needed to cover the link's collision mesh.",
        f"name: {NAME}",
        "description: Franka Emika Panda with hand; cuRobo's collision spheres (franka.yml, Apache-2.0) plus",
        "  spheres of jaxmotion's fitted set where cuRobo's leave the URDF collision meshes uncovered",
        "  (bench/patch_franka_spheres.py); everything else as franka_panda.yml.",
        "model: ../franka_panda/franka_panda.urdf",
        f"base_link: {peer['base_link']}",
        f"tool_frames: [{', '.join(peer['tool_frames'])}]",
        f"acceleration_limit: {peer['acceleration_limit']}",
        f"jerk_limit: {peer['jerk_limit']}",
        f"retract: {floats(peer['retract'])}",
        "lock_joints:",
        *[f"  {j}: {v}" for j, v in peer["lock_joints"].items()],
        "extra_links:",
    ]
    for link, spec in peer.get("extra_links", {}).items():
        head += [f"  {link}:", f"    parent: {spec['parent']}", f"    pose: [{', '.join(str(x) for x in spec['pose'])}]"]
    comments = {link: f"cuRobo's {len(r) - added.get(link, 0)} + {added.get(link, 0)} fitted"
                for link, (_, r) in spheres.items()}
    lines = head + sphere_lines(spheres, comments)
    lines.append(yaml.safe_dump({"self_collision_ignore": peer["self_collision_ignore"]}, sort_keys=False,
                                default_flow_style=None).rstrip())
    lines.append(yaml.safe_dump({"self_collision_buffer": peer["self_collision_buffer"]}, sort_keys=False).rstrip())
    return "\n".join(lines) + "\n"


def patched_robot(spheres: dict, added: dict):
    """(Robot of config_text(spheres, added), checked self-collision pairs overlapping at retract / zero
    under cuRobo's ignore list)."""
    robot = F.load_text(config_text(spheres, added).replace("model: ../franka_panda/franka_panda.urdf",
                                                            f"model: {F.URDF}"))
    ignore = yaml.safe_load(F.PEER_CONFIG.read_text())["self_collision_ignore"]
    return robot, checked_overlaps({n: F.link_spheres(robot, q) for n, q in F.check_configs(robot).items()}, ignore)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=N_SAMPLES)
    ap.add_argument("--tight", action="store_true", help="patch with spheres of bounded bulge (module docstring)")
    ap.add_argument("--bulge-mm", default="4,8,15", help="--tight: bulges b to try (mm)")
    ap.add_argument("--links", default="panda_link5",
                    help="--tight: ';'-separated sets of ','-separated links to patch, each optionally with its own "
                         "bulges after '@' (panda_link5@4,8;panda_link6@15)")
    args = ap.parse_args(argv)
    if args.tight:
        sets = [(spec.split("@")[0].split(","), [float(b) for b in spec.split("@")[1].split(",")] if "@" in spec else None)
                for spec in args.links.split(";")]
        return tight_main([float(b) for b in args.bulge_mm.split(",")], sets, args.samples)
    import jaxmotion as jm

    t0 = time.perf_counter()
    links = list(F.SPHERES_PER_LINK)
    meshes = F.link_meshes(links)
    peer, fitted = F.peer_spheres(links), fitted_spheres(links)
    spheres, added, rows = {}, {}, []
    for k, link in enumerate(links):
        pts = F.surface_samples(meshes[link], args.samples, [SEED, 11, k])
        idx = patch(pts, peer[link], fitted[link])
        c = np.concatenate([peer[link][0], fitted[link][0][idx]])
        r = np.concatenate([peer[link][1], fitted[link][1][idx]])
        spheres[link], added[link] = (c, r), len(idx)
        fresh = F.surface_samples(meshes[link], args.samples, [SEED, 12, k])
        before, after = float(F.outside(fresh, *peer[link]).max()), float(F.outside(fresh, c, r).max())
        b_peer = F.bulge(meshes[link], *peer[link], 10000, [SEED, 5])
        b_new = F.bulge(meshes[link], c, r, 10000, [SEED, 5])
        rows.append([link, len(peer[link][1]), len(idx), before * 1e3, after * 1e3, b_peer * 1e3, b_new * 1e3])
        print(f"{link}: +{len(idx)} spheres, max outside {before * 1e3:.1f} -> {after * 1e3:.2f} mm", flush=True)
    robot, bad_self = patched_robot(spheres, added)
    peer_robot = jm.load_robot("franka_panda")
    fitted_robot = jm.load_robot("franka_panda_fitted")
    rng = np.random.default_rng(SEED)
    configs = rng.uniform(np.asarray(robot.lower), np.asarray(robot.upper), (F.N_RANDOM_CONFIGS, robot.dof))
    configs = np.concatenate([np.asarray(robot.retract)[None], configs])
    whole_new = F.whole_robot_outside(robot, meshes, configs, SEED)
    whole_peer = F.whole_robot_outside(peer_robot, meshes, configs, SEED)
    _, mbm = F.mbm_collisions({"cuRobo (franka_panda)": peer_robot, NAME: robot, "franka_panda_fitted": fitted_robot})
    notes = [
        f"Per link: cuRobo's spheres (robots/franka_panda/franka_panda.yml) plus the spheres of the fitted set "
        f"(robots/franka_panda_fitted) chosen greedily until all of {args.samples} surface samples plus the vertices "
        "of the link's URDF collision mesh are inside. Max outside: the largest distance outside the link's spheres "
        f"of {args.samples} other fresh samples plus the vertices (<= 0: covered). Bulge: how far the link's spheres "
        "reach out of the mesh (10000 points on the union's boundary).",
        f"Spheres: {sum(len(r) for _, r in spheres.values())} ({sum(len(r) for _, r in peer.values())} cuRobo + "
        f"{sum(added.values())} fitted). Self-collision: cuRobo's ignore pairs and buffers; checked pairs "
        f"overlapping at retract / zero: {bad_self or 'none'}. Wall time {time.perf_counter() - t0:.0f} s (CPU)."]
    whole = ["## Whole robot", "",
             f"Max distance (mm) of the posed link meshes outside the union of all the robot's spheres, at the retract "
             f"and {F.N_RANDOM_CONFIGS} random configurations, {F.N_CHECK_SAMPLES} fresh samples per link (<= 0: covered).",
             "", "| link | cuRobo | patched |", "|---|---|---|"]
    whole += [f"| {link} | {whole_peer[link] * 1e3:.1f} | {whole_new[link] * 1e3:.3f} |" for link in links]
    mb = ["## MotionBenchMaker starts and goals in collision", "",
          "The 700 problems (cage Cube1 shrunk 4 cm, as in the benchmarks); the meshes of every start and goal are "
          "free (fit_franka_spheres.md). A problem with its start or goal in collision under a set is invalid for a "
          "planner using it.", "", "| set | start | goal | either | world | self | links in the world |", "|---|---|---|---|---|---|---|"]
    for name, m in mbm.items():
        mb.append(f"| {name} | {m['start']} | {m['goal']} | {m['either']} | {m['world']} | {m['self']} | "
                  f"{', '.join(f'{k} {v}' for k, v in m['links'].items()) or '-'} |")
    write_table("patch_franka_spheres", "Franka Panda: cuRobo's spheres patched to cover the collision meshes",
                ["link", "n cuRobo", "added", "max outside cuRobo mm", "max outside patched mm", "bulge cuRobo mm",
                 "bulge patched mm"], rows, notes="\n\n".join(notes),
                extra_sections="\n".join(whole) + "\n\n" + "\n".join(mb))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
