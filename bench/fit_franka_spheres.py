"""Fit conservative collision spheres to the Franka Panda's URDF collision meshes; generate franka_panda_fitted.

    python bench/fit_franka_spheres.py                 # fit every link, write bench/results/fit_franka_spheres.md
    python bench/fit_franka_spheres.py --write-config  # ... and write robots/franka_panda_fitted/<name>.yml
    python bench/fit_franka_spheres.py --quick         # one link, small sample counts (CPU smoke run)

cuRobo's 61 spheres (robots/franka_panda/franka_panda.yml) leave parts of the collision meshes
uncovered (the cylinder waists of links 1-5, the hand's and fingers' corners), so a plan that is
collision-free for the spheres can still collide with its meshes. This script fits a second set that
covers the meshes:

1. each link's collision mesh from the URDF (yourdfpy; vertices merged, which makes every Franka
   collision mesh watertight; the collision `<origin>` applied, so the mesh is in the link frame; the
   right finger's mesh is finger.obj turned by pi about z by that origin) gets `fit_spheres` with
   coverage target 1.0 and rounded to 0.1 mm (never shrinking a sphere);
2. each link's radii then grow uniformly by the largest distance by which any of GROWTH_SAMPLES
   fresh surface samples (plus the mesh vertices) lies outside the link's spheres, plus
   GROWTH_MARGIN (for what may lie between the samples), so every sample is covered and "spheres
   collision-free" implies "meshes collision-free";
3. self-collision: cuRobo's ignore list, extended by the link pairs whose fitted spheres overlap at
   the retract or the (clipped) zero configuration, and buffers of 0.0 (the spheres already cover
   the meshes); the script checks that no checked pair overlaps at those configurations.

Everything else in the generated yml (model, base link, tool frames, limits, retract, locked
fingers, extra links) is copied from franka_panda.yml. Reported (bench/results/fit_franka_spheres.md):
per link coverage, over-volume, growth and fit time for both sets; the whole-robot coverage of the
posed meshes by all spheres at retract and random configurations; how many of the 700
MotionBenchMaker problems have their start or goal in collision under each set (and, with
python-fcl, under the meshes); and how far the base's spheres reach below its mounting plane (they
must cover the base's bottom rim, so a support surface flush with the base is in collision).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import trimesh  # noqa: E402
import yaml  # noqa: E402

from bench._common import write_table  # noqa: E402
from bench._spheres import (DECIMALS, _num, checked_overlaps, fit_all, floats, ignore_lines, overlapping_pairs,  # noqa: E402
                            rounded, sphere_lines, symmetric_pairs)
from jaxmotion.geometry.sphere_fit import _sample_surface, sphere_fit_quality  # noqa: E402

PEER_DIR = ROOT / "robots" / "franka_panda"
URDF = PEER_DIR / "franka_panda.urdf"
PEER_CONFIG = PEER_DIR / "franka_panda.yml"
NAME = "franka_panda_fitted"
CONFIG = ROOT / "robots" / NAME / f"{NAME}.yml"
MODEL = "../franka_panda/franka_panda.urdf"  # relative to CONFIG

# spheres per link (65 in all; cuRobo has 61). Chosen from fits of 3-12 spheres per link by the
# over-volume after growth and by how many of the MotionBenchMaker starts / goals (whose meshes are all
# collision-free) the link's spheres put into an obstacle: link5 (the wrist) 8 -> 12 spheres takes that
# from 48 problems to 12, the fingers 4 -> 5 from 25 / 15 to 18 / 7; link1 and link6 do as well with 4
# as with 5; link0 (the base, never near an obstacle there) keeps 6 so that its spheres reach less far
# below the mounting plane
SPHERES_PER_LINK = {"panda_link0": 6, "panda_link1": 4, "panda_link2": 5, "panda_link3": 5, "panda_link4": 5,
                    "panda_link5": 12, "panda_link6": 4, "panda_link7": 4, "panda_hand": 10,
                    "panda_leftfinger": 5, "panda_rightfinger": 5}
COVERAGE_TARGET = 1.0  # every fit sample inside a sphere: the growth below then stays small
N_SURFACE_SAMPLES = 12000  # per fit (fit_spheres' default is 4000): denser, so fresh samples stick out less
N_STARTS = 3
SEED = 0
GROWTH_SAMPLES = 200_000  # fresh surface samples per link deciding the growth (plus the mesh vertices)
GROWTH_MARGIN = 5e-4  # metres added to every link's growth: what the samples may miss between them
N_CHECK_SAMPLES = 100_000  # fresh surface samples per link for the whole-robot check
N_RANDOM_CONFIGS = 64  # random configurations (within limits) of the whole-robot check
N_QUALITY = 20000  # surface samples for coverage; 5x that Monte Carlo points for over-volume


# ---------------------------------------------------------------------------------- meshes, samples

def link_meshes(links) -> dict[str, trimesh.Trimesh]:
    """{link: its URDF collision mesh in the link frame}: the collision `<origin>` applied, duplicate
    vertices merged (the .obj files split them by normal, which leaves the meshes open)."""
    import yourdfpy

    u = yourdfpy.URDF.load(str(URDF), load_meshes=False, build_scene_graph=False, load_collision_meshes=False)
    out = {}
    for link in links:
        parts = []
        for c in u.link_map[link].collisions:
            m = trimesh.load(str((URDF.parent / c.geometry.mesh.filename).resolve()), force="mesh")
            m.merge_vertices(merge_tex=True, merge_norm=True)
            if c.geometry.mesh.scale is not None:
                m.apply_scale(np.asarray(c.geometry.mesh.scale, np.float64))
            if c.origin is not None:
                m.apply_transform(np.asarray(c.origin, np.float64))
            parts.append(m)
        out[link] = parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)
    return out


def surface_samples(mesh: trimesh.Trimesh, n: int, seed) -> np.ndarray:
    """n area-weighted surface points (the fitter's sampler) plus the mesh vertices (where a union
    of spheres is most likely left behind)."""
    pts = _sample_surface(mesh, n, np.random.default_rng(seed))[0]
    return np.concatenate([pts, np.asarray(mesh.vertices)])


def outside(points: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(P,) distance of each point outside the union of spheres (negative: inside); float64, squared
    distances by one matrix product per chunk of points."""
    c = np.asarray(centers, np.float64)
    r = np.asarray(radii, np.float64)
    cc = np.sum(c * c, axis=1)
    out = np.empty(len(points))
    for s in range(0, len(points), 65536):
        p = np.asarray(points[s:s + 65536], np.float64)
        d2 = np.sum(p * p, axis=1)[:, None] - 2.0 * p @ c.T + cc[None]
        out[s:s + len(p)] = np.min(np.sqrt(np.maximum(d2, 0.0)) - r[None], axis=1)
    return out


def bulge(mesh: trimesh.Trimesh, centers, radii, n: int, seed) -> float:
    """How far the union of spheres reaches out of the mesh: the largest distance to the mesh of
    `n` points on the union's boundary (area-weighted over the spheres; 0 if none is outside)."""
    c, r = np.asarray(centers, np.float64), np.asarray(radii, np.float64)
    rng = np.random.default_rng(seed)
    k = rng.choice(len(r), size=n, p=r**2 / np.sum(r**2))
    u = rng.normal(size=(n, 3))
    pts = c[k] + r[k, None] * u / np.linalg.norm(u, axis=1, keepdims=True)
    d = np.linalg.norm(pts[:, None] - c[None], axis=-1) - r[None]
    d[np.arange(n), k] = np.inf
    pts = pts[d.min(axis=1) >= 0.0]  # on the boundary of the union
    depth = trimesh.proximity.signed_distance(mesh, pts)  # > 0 inside
    return float(max(0.0, -depth.min())) if len(pts) else 0.0


# ---------------------------------------------------------------------------------- fit and growth

def grow(meshes, spheres: dict, n_samples: int) -> tuple[dict, dict]:
    """Each link's radii grown uniformly so that all of `n_samples` fresh surface samples (and the
    vertices) are inside, plus GROWTH_MARGIN, rounded up to DECIMALS. Returns ({link: (c, r)},
    {link: growth (m)})."""
    q = 10.0**-DECIMALS
    out, growth = {}, {}
    for k, (link, (c, r)) in enumerate(spheres.items()):
        worst = float(outside(surface_samples(meshes[link], n_samples, [SEED, 2, k]), c, r).max())
        g = np.ceil((max(worst, 0.0) + GROWTH_MARGIN) / q - 1e-9) * q
        growth[link] = float(np.round(g, DECIMALS))
        out[link] = (c, np.round(r + g, DECIMALS))
    return out, growth


def peer_spheres(links) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """cuRobo's spheres of `links` from franka_panda.yml."""
    cfg = yaml.safe_load(PEER_CONFIG.read_text())["collision_spheres"]
    return {link: (np.array([s["center"] for s in cfg[link]], float), np.array([s["radius"] for s in cfg[link]], float))
            for link in links}


# ---------------------------------------------------------------------------------- robot config

def config_text(spheres: dict, ignore: dict, added: list, comments: dict, model: str = MODEL) -> str:
    """The robot config yml: spheres and ignore pairs from the fit, the rest from franka_panda.yml."""
    peer = yaml.safe_load(PEER_CONFIG.read_text())
    assert "velocity_limit" not in peer  # velocity limits come from the URDF, as for franka_panda
    lock = peer["lock_joints"]
    lines = [
        "# jaxmotion robot config (format documented in robots/README.md)",
        "# GENERATED by bench/fit_franka_spheres.py --write-config: edit the script, not this file.",
        "# Collision spheres fitted to each link's URDF collision mesh (jaxmotion.geometry.sphere_fit.fit_spheres)",
        f"# and grown per link to cover {GROWTH_SAMPLES} fresh surface samples plus {GROWTH_MARGIN * 1000:g} mm.",
        "# Beside each link: coverage (fraction of the mesh surface within 1 mm of a sphere), over-volume",
        "# (sphere volume outside the mesh / mesh volume), the growth, and the same measures of cuRobo's set.",
        "# Everything else as in ../franka_panda/franka_panda.yml.",
        f"name: {NAME}",
        "description: Franka Emika Panda with hand; collision spheres fitted by jaxmotion to cover the URDF's",
        "  collision meshes (bench/fit_franka_spheres.py); limits, retract, ignore pairs (extended) from",
        "  franka_panda.yml (cuRobo's franka.yml, Apache-2.0).",
        f"model: {model}",
        f"base_link: {peer['base_link']}",
        f"tool_frames: [{', '.join(peer['tool_frames'])}]",
        f"acceleration_limit: {peer['acceleration_limit']}",
        f"jerk_limit: {peer['jerk_limit']}",
        f"retract: {floats(peer['retract'])}",
        "lock_joints:",
        *[f"  {j}: {v}" for j, v in lock.items()],
        "extra_links:",
    ]
    for link, spec in peer.get("extra_links", {}).items():
        lines += [f"  {link}:", f"    parent: {spec['parent']}",
                  f"    pose: [{', '.join(str(x) for x in spec['pose'])}]"]
    lines += sphere_lines(spheres, comments)
    note = "cuRobo's list" + (" + pairs overlapping at retract / zero: " + ", ".join(f"{a}-{b}" for a, b in added)
                              if added else "; no fitted pair overlaps at retract / zero beyond it")
    lines += ignore_lines(ignore, note)
    lines.append("self_collision_buffer:  # 0: the spheres already cover the meshes")
    for link in peer["self_collision_buffer"]:
        lines.append(f"  {link}: 0.0")
    return "\n".join(lines) + "\n"


def load_text(text: str):
    """The Robot of a config text (written to a temporary file with an absolute model path)."""
    import jaxmotion as jm

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"{NAME}.yml"
        p.write_text(text)
        return jm.load_robot(p)


def link_spheres(robot, q) -> dict[str, np.ndarray]:
    """{link: (n, 4) spheres in the base frame} at q, by jaxmotion's FK."""
    import jaxmotion as jm

    s = np.asarray(jm.forward_kinematics(robot, np.asarray(q, np.float32)).spheres, np.float64)
    sl = np.asarray(robot.sphere_link)
    return {robot.link_names[i]: s[sl == i] for i in dict.fromkeys(sl.tolist())}


def check_configs(robot) -> dict[str, np.ndarray]:
    return {"retract": np.asarray(robot.retract, np.float64),
            "zero": np.clip(np.zeros(robot.dof), np.asarray(robot.lower), np.asarray(robot.upper))}


def derive_ignore(spheres: dict, comments: dict) -> tuple[dict, list]:
    """cuRobo's ignore list plus the link pairs (with spheres) overlapping at retract / zero."""
    peer = yaml.safe_load(PEER_CONFIG.read_text())
    ignore = {a: list(bs) for a, bs in peer["self_collision_ignore"].items()}
    robot = load_text(config_text(spheres, ignore, [], comments, model=str(URDF)))
    skip = symmetric_pairs(ignore)
    order = list(robot.link_names)
    added = []
    for q in check_configs(robot).values():
        for a, b in overlapping_pairs(link_spheres(robot, q)):
            a, b = sorted((a, b), key=order.index)
            if (a, b) not in skip and (a, b) not in added:
                added.append((a, b))
    for a, b in added:
        ignore.setdefault(a, []).append(b)
    return ignore, added


# ---------------------------------------------------------------------------------- evaluations

def whole_robot_outside(robot, meshes, configs, seed) -> dict[str, float]:
    """{link: max over configs and fresh surface samples of the distance outside the union of ALL of
    the robot's spheres}, meshes posed by numpy_link_frames (float64), spheres by jaxmotion's FK."""
    import jaxmotion as jm
    from jaxmotion.validate import numpy_link_frames

    R, t = numpy_link_frames(robot, configs)
    S = np.asarray(jm.forward_kinematics(robot, np.asarray(configs, np.float32)).spheres, np.float64)
    worst = {}
    for k, (link, mesh) in enumerate(meshes.items()):
        i = robot.link_names.index(link)
        pts = surface_samples(mesh, N_CHECK_SAMPLES, [seed, 3, k])
        worst[link] = max(float(outside(pts @ R[n, i].T + t[n, i], S[n, :, :3], S[n, :, 3]).max())
                          for n in range(len(configs)))
    return worst


def mbm_collisions(robots: dict) -> tuple[list, dict]:
    """MotionBenchMaker problems (bench/graph.load_problems, cage fix as in the benchmarks) with
    start or goal in collision under each robot: (problems, {name: {start, goal, either, world,
    self, depth (per problem: deepest sphere penetration into the world, m), links, per_scene}})."""
    import jax
    import jax.numpy as jnp

    import jaxmotion as jm
    from bench.graph import load_problems, world_capacity

    problems = load_problems(None)
    cap = world_capacity(problems)
    worlds = jm.stack_worlds([jm.World.from_obstacles(p["obstacles"], cap) for p in problems])
    q = jnp.asarray(np.stack([[p["start"], p["goal"]] for p in problems]), jnp.float32)  # (n, 2, dof)
    scenes = np.array([p["scene"] for p in problems])
    out = {}
    for name, robot in robots.items():
        def status(w, qq, robot=robot):
            spheres = jm.forward_kinematics(robot, qq).spheres
            return (jm.in_collision(robot, w, qq), jm.in_collision(robot, w, qq, self_collision=False),
                    jm.sphere_world_distance(w, spheres))

        t0 = time.perf_counter()
        hit, world_hit, dist = (np.asarray(x) for x in jax.jit(jax.vmap(status))(worlds, q))
        seconds = time.perf_counter() - t0
        self_hit = hit & ~world_hit  # in collision with itself only (as far as the world check goes)
        sl = np.asarray(robot.sphere_link)
        links: dict[str, int] = {}  # link -> problems where one of its spheres is in the world
        for i in np.flatnonzero(world_hit.any(1)):
            for li in sorted(set(sl[(dist[i] < 0).any(0)].tolist())):
                links[robot.link_names[li]] = links.get(robot.link_names[li], 0) + 1
        bad = hit.any(1)
        out[name] = dict(start=int(hit[:, 0].sum()), goal=int(hit[:, 1].sum()), either=int(bad.sum()),
                         world=int(world_hit.any(1).sum()), self=int(self_hit.any(1).sum()),
                         depth=np.maximum(-dist.min(axis=(1, 2)), 0.0), bad=bad, links=links,
                         per_scene={s: int(bad[scenes == s].sum()) for s in dict.fromkeys(scenes.tolist())},
                         seconds=seconds)
        print(f"MBM {name}: start {out[name]['start']}, goal {out[name]['goal']}, either {out[name]['either']}, "
              f"links {links}, {seconds:.1f} s", flush=True)
    return problems, out


def mbm_mesh_collisions(robot, problems) -> np.ndarray:
    """(n,) bool: problems whose start or goal meshes collide (python-fcl; the world, or the robot
    itself on its checked link pairs)."""
    from bench.graph import world_capacity
    from jaxmotion import World
    from jaxmotion.validate import MeshValidator

    cap = world_capacity(problems)
    v = MeshValidator(robot, urdf=URDF)
    return np.array([bool(v.in_collision(World.from_obstacles(p["obstacles"], cap),
                                         np.stack([p["start"], p["goal"]])).any()) for p in problems])


def base_section(spheres: dict, peer_robot, robot) -> str:
    """Where the base link's spheres reach below its mounting plane (z = 0 of panda_link0), and what
    that means in the bundled franka_table scene (table top 1 cm below the base)."""
    import jaxmotion as jm

    def lowest(c, r):
        return float(np.min(np.asarray(c)[:, 2] - np.asarray(r)))

    peer = peer_spheres(["panda_link0"])["panda_link0"]
    world = jm.load_scene("franka_table")
    hit = {name: bool(jm.in_collision(r, world, np.asarray(r.retract, np.float32), self_collision=False))
           for name, r in (("fitted", robot), ("cuRobo", peer_robot))}
    return "\n".join([
        "## Base link and a support surface", "",
        f"Lowest point of panda_link0's spheres: fitted z = {lowest(*spheres['panda_link0']) * 1000:.1f} mm, cuRobo "
        f"z = {lowest(*peer) * 1000:.1f} mm (the base's mounting plane is z = 0). Covering the base's bottom rim "
        "makes the fitted spheres reach below it, so a floor or table top flush with the base is in collision "
        "with them at every configuration: in the bundled scene franka_table (table top 10 mm below the base) the "
        f"retract configuration is in world collision under the fitted set: {hit['fitted']}, under cuRobo's: "
        f"{hit['cuRobo']}. Worlds for the fitted robot need their support surface below the lowest point, or "
        "without the part under the base."])


def self_collision_problems(robot, ignore: dict) -> list[str]:
    """Checked link pairs overlapping at retract / zero (our overlap test and jaxmotion's in_collision)."""
    import jaxmotion as jm

    configs = check_configs(robot)
    bad = checked_overlaps({n: link_spheres(robot, q) for n, q in configs.items()}, ignore)
    empty = jm.World.from_obstacles({})
    for n, q in configs.items():
        if bool(jm.in_collision(robot, empty, np.asarray(q, np.float32))):
            bad.append(f"{n}: jaxmotion.in_collision is True")
    return bad


def whole_robot_section(robot, peer_robot, meshes, bad: list) -> str:
    """Markdown: max distance of the posed meshes outside all spheres, both sets; appends to `bad` if
    the fitted set leaves a sample out."""
    rng = np.random.default_rng(SEED)
    lo, hi = np.asarray(robot.lower, np.float64), np.asarray(robot.upper, np.float64)
    configs = np.concatenate([np.asarray(robot.retract, np.float64)[None],
                              rng.uniform(lo, hi, (N_RANDOM_CONFIGS, robot.dof))])
    ours = whole_robot_outside(robot, meshes, configs, SEED)
    peer = whole_robot_outside(peer_robot, meshes, configs, SEED)
    worst = max(ours.values())
    if worst > 1e-4:
        bad.append(f"whole robot: a mesh sample lies {worst * 1000:.3f} mm outside the fitted spheres")
    return "\n".join(
        ["## Whole robot", "",
         "Max distance (mm) of the posed link meshes outside the union of ALL of the robot's spheres, over the "
         f"retract and {N_RANDOM_CONFIGS} random configurations within the limits, {N_CHECK_SAMPLES} fresh surface "
         "samples per link plus its vertices (meshes posed by `jaxmotion.validate.numpy_link_frames`, spheres by "
         "`jaxmotion.forward_kinematics`; <= 0: covered).", "",
         "| link | fitted | cuRobo |", "|---|---|---|",
         *[f"| {link} | {ours[link] * 1000:.3f} | {peer[link] * 1000:.1f} |" for link in meshes],
         f"| **all** | **{worst * 1000:.3f}** | **{max(peer.values()) * 1000:.1f}** |"])


def mbm_section(robot, peer_robot, bad: list, mesh_check: bool) -> str:
    """Markdown: MotionBenchMaker starts / goals in collision under both sets (and their meshes);
    appends to `bad` if a mesh collision passes the fitted spheres."""
    problems, mbm = mbm_collisions({"fitted": robot, "cuRobo": peer_robot})
    n = len(problems)
    lines = ["## MotionBenchMaker starts and goals", "",
             f"The {n} MotionBenchMaker problems (bench/data/mbm/panda_mbm.json via `bench.graph.load_problems`, "
             "cage Cube1 shrunk as in the benchmarks): problems whose start or goal is in collision "
             "(`jaxmotion.in_collision`, world and self, margin 0, batched with `jax.vmap`) under each sphere set; "
             "*valid* = neither. \"self only\": in collision only through the self-collision check. Depth: the "
             "deepest sphere penetration into an obstacle over start and goal, among the invalid problems.", "",
             "| sphere set | start in collision | goal in collision | start or goal | world | self only | valid "
             "| depth median mm | depth max mm | s (jit + run, CPU) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in mbm.items():
        d = r["depth"][r["bad"]] * 1000 if r["bad"].any() else np.zeros(1)
        lines.append(f"| {name} | {r['start']} | {r['goal']} | {r['either']} | {r['world']} | {r['self']} | "
                     f"{n - r['either']} | {np.median(d):.1f} | {d.max():.1f} | {r['seconds']:.1f} |")
    for name, r in mbm.items():
        if r["either"]:
            scenes = ", ".join(f"{s} {k}" for s, k in r["per_scene"].items())
            links = ", ".join(f"{k} {v}" for k, v in sorted(r["links"].items(), key=lambda kv: -kv[1]))
            lines += ["", f"{name}: invalid problems per scene {scenes}; links with a sphere in an obstacle "
                          f"(problems) {links}."]
    from jaxmotion.validate import FCL_AVAILABLE

    if mesh_check and FCL_AVAILABLE:
        t1 = time.perf_counter()
        mesh_bad = {name: mbm_mesh_collisions(r, problems) for name, r in (("fitted", robot), ("cuRobo", peer_robot))}
        missed = {name: int((mesh_bad[name] & ~mbm[name]["bad"]).sum()) for name in mesh_bad}
        lines += ["", "Mesh check (`MeshValidator.in_collision`, python-fcl: the URDF collision meshes against the "
                  "exact obstacles, and against each other on the set's checked link pairs): problems with start or "
                  f"goal meshes in collision: {int(mesh_bad['fitted'].sum())} (fitted set's pairs), "
                  f"{int(mesh_bad['cuRobo'].sum())} (cuRobo's pairs); of these, valid under the spheres (missed by "
                  f"the sphere check): fitted {missed['fitted']}, cuRobo {missed['cuRobo']} "
                  f"({time.perf_counter() - t1:.0f} s)."]
        if missed["fitted"]:
            bad.append(f"MBM: {missed['fitted']} problems with mesh collisions pass the fitted sphere check")
    return "\n".join(lines)


def write_config(text: str, spheres: dict) -> None:
    """Write CONFIG; check that it loads by name and that MeshValidator finds franka_panda's URDF."""
    import jaxmotion as jm
    from jaxmotion.validate import FCL_AVAILABLE, MeshValidator, _urdf_for

    CONFIG.parent.mkdir(parents=True, exist_ok=True)
    CONFIG.write_text(text)
    print(f"wrote {CONFIG}")
    loaded = jm.load_robot(NAME)
    assert loaded.n_spheres == sum(len(r) for _, r in spheres.values())
    assert _urdf_for(loaded) == URDF.resolve(), _urdf_for(loaded)
    if FCL_AVAILABLE:
        MeshValidator(loaded)  # finds the URDF through the bundled config's model key


# ---------------------------------------------------------------------------------- main

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one link, small sample counts")
    ap.add_argument("--write-config", action="store_true", help=f"write {CONFIG.relative_to(ROOT)}")
    ap.add_argument("--no-mesh-check", action="store_true", help="skip the MBM start / goal mesh (fcl) check")
    args = ap.parse_args(argv)
    if args.quick and args.write_config:
        ap.error("--quick fits are not for committing; drop --quick to write the config")
    counts = {"panda_leftfinger": SPHERES_PER_LINK["panda_leftfinger"]} if args.quick else SPHERES_PER_LINK
    t0 = time.perf_counter()
    meshes = link_meshes(SPHERES_PER_LINK)
    meshes = {link: meshes[link] for link in counts}
    fits, secs = fit_all(meshes, counts, args.quick, COVERAGE_TARGET, SEED,
                         n_surface_samples=N_SURFACE_SAMPLES, n_starts=N_STARTS)
    fitted = {link: rounded(f) for link, f in fits.items()}
    n_grow = 20000 if args.quick else GROWTH_SAMPLES
    spheres, growth = grow(meshes, fitted, n_grow)
    peer = peer_spheres(counts)

    n_q = 4000 if args.quick else N_QUALITY
    rows, comments = [], {}
    for link in counts:
        m = meshes[link]
        q_kw = dict(n_volume_samples=5 * n_q, seed=1)
        _, over0 = sphere_fit_quality(m, *fitted[link], n_q, **q_kw)
        cov, over = sphere_fit_quality(m, *spheres[link], n_q, **q_kw)
        pcov, pover = sphere_fit_quality(m, *peer[link], n_q, **q_kw)
        fresh = surface_samples(m, n_grow, [SEED, 4, list(counts).index(link)])  # not those of the growth
        out_ours = float(outside(fresh, *spheres[link]).max())
        out_peer = float(outside(fresh, *peer[link]).max())
        b_ours = bulge(m, *spheres[link], n_q // 2, [SEED, 5])
        b_peer = bulge(m, *peer[link], n_q // 2, [SEED, 5])
        rows.append([link, len(spheres[link][1]), cov, over0, over, growth[link] * 1000, out_ours * 1000,
                     b_ours * 1000, secs[link], len(peer[link][1]), pcov, pover, out_peer * 1000, b_peer * 1000])
        comments[link] = (f"coverage {cov:.4f}, over-volume {over:.2f} ({over0:.2f} before growing "
                          f"{_num(growth[link] * 1000)} mm); cuRobo: {len(peer[link][1])} spheres, coverage "
                          f"{pcov:.4f}, over-volume {pover:.2f}")
    notes = [
        f"Ours: `fit_spheres` on each link's URDF collision mesh (link frame, vertices merged: watertight), "
        f"{N_SURFACE_SAMPLES if not args.quick else 1000} surface samples, coverage target {COVERAGE_TARGET}, "
        f"seed {SEED}; rounded to 0.1 mm, then every radius of the link grown by the largest distance outside "
        f"the link's spheres of {n_grow} fresh surface samples plus the vertices, + {GROWTH_MARGIN * 1000:g} mm. "
        "Peer: cuRobo's spheres (robots/franka_panda/franka_panda.yml).",
        f"Coverage: fraction of {n_q} surface samples within 1 mm of one of the link's spheres. Over-volume: volume "
        "of the union of the link's spheres outside the mesh / mesh volume (Monte Carlo, exact inside test). "
        f"Max outside: the largest distance outside the link's own spheres of {n_grow} other fresh surface samples "
        "plus the vertices (<= 0: all covered). Bulge: how far the link's spheres reach out of the mesh (largest "
        f"distance to the mesh of {n_q // 2} points on the boundary of the union of spheres)."]
    extra = []
    if not args.quick:
        import jaxmotion as jm

        ignore, added = derive_ignore(spheres, comments)
        text = config_text(spheres, ignore, added, comments)
        robot = load_text(text.replace(f"model: {MODEL}", f"model: {URDF}"))
        peer_robot = jm.load_robot("franka_panda")
        bad = self_collision_problems(robot, ignore)
        n_ign = sum(len(v) for v in ignore.values())
        notes.append(f"Self-collision: cuRobo's {n_ign - len(added)} ignore pairs plus {len(added)} overlapping "
                     f"at retract / zero ({', '.join(f'{a}-{b}' for a, b in added) or 'none'}); buffers 0.0; checked "
                     f"pairs overlapping at retract / zero: {bad or 'none'}.")
        if bad:
            print("self-collision at retract / zero:\n  " + "\n  ".join(bad), file=sys.stderr)
        extra.append(whole_robot_section(robot, peer_robot, meshes, bad))
        extra.append(mbm_section(robot, peer_robot, bad, mesh_check=not args.no_mesh_check))
        extra.append(base_section(spheres, peer_robot, robot))
        if args.write_config:
            if bad:
                print("not writing the config:\n  " + "\n  ".join(bad), file=sys.stderr)
                return 1
            write_config(text, spheres)
    notes.append(f"Spheres: {sum(len(r) for _, r in spheres.values())} fitted, "
                 f"{sum(len(r) for _, r in peer.values())} cuRobo. Total wall time {time.perf_counter() - t0:.1f} s "
                 "(host, numpy + trimesh; jax on CPU).")
    write_table("fit_franka_spheres", "Franka Panda sphere fit: conservative fitted set vs cuRobo's spheres",
                ["link", "n ours", "coverage ours", "over-volume ours before growth", "over-volume ours",
                 "growth mm", "max outside ours mm", "bulge ours mm", "fit s", "n cuRobo", "coverage cuRobo",
                 "over-volume cuRobo", "max outside cuRobo mm", "bulge cuRobo mm"], rows,
                notes="\n\n".join(notes), extra_sections="\n\n".join(extra))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
