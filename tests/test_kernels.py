"""Pallas kernels vs their plain-jnp references (interpret mode on the CPU, compiled on a GPU).

Values and gradients on random inputs: odd batch sizes (masked last block), every primitive type,
masked obstacle slots placed where they would collide, disabled spheres (r <= 0), both sweep
directions with the speed metric active, and the World-gradient fallback.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmotion.costs.backend import world_table
from jaxmotion.costs.collision import sphere_world_distance
from jaxmotion.world import World, WorldCapacity, stack_worlds
from jaxmotion_kernels import config as kcfg
from jaxmotion_kernels.self_collision import self_collision
from jaxmotion_kernels.swept_collision import (obstacle_table, prepare_table, swept_world_collision, table_layout,
                                               world_collision)
from jaxmotion_kernels.world_distance import world_distance

# small blocks so that a few lanes already span several programs and a partial last block
SMALL = kcfg.KernelConfig(self_block_b=16, self_num_warps=1, self_tile_max_spheres=128,
                          self_tile_block_b=16, world_block=32, world_num_warps=1, self_gather_max_batch=0)


@pytest.fixture(scope="module", autouse=True)
def _fast_cpu_compiles():
    """Interpret-mode kernels are large XLA programs; skip XLA's optimisation passes on the CPU."""
    if kcfg.on_gpu():
        yield
        return
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


def _close(a, b, atol, what):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape, f"{what}: shapes {a.shape} vs {b.shape}"
    err = np.max(np.abs(a - b)) if a.size else 0.0
    assert err <= atol, f"{what}: max |kernel - reference| = {err:.3e} > {atol:.1e}"


# ---------------------------------------------------------------------------------- config


def test_resolve_impl(monkeypatch):
    with pytest.raises(ValueError, match="impl"):
        kcfg.resolve_impl("fast")
    assert kcfg.resolve_impl("reference") == "reference"
    assert kcfg.resolve_impl("kernel") == "kernel"
    monkeypatch.setenv("JAXMOTION_KERNELS", "0")
    assert not kcfg.use_kernels()
    assert kcfg.resolve_impl("auto") == "reference"
    monkeypatch.delenv("JAXMOTION_KERNELS")
    assert kcfg.use_kernels() == kcfg.on_gpu()
    assert kcfg.resolve_interpret(None) == (not kcfg.on_gpu())
    with pytest.raises(ValueError, match="power of two"):
        kcfg.KernelConfig(self_block_b=48)
    cfg = kcfg.KernelConfig(world_block=64, world_min_programs=512)
    assert cfg.world_block_for(12 * 32 * 61) == 32  # one trajopt batch: more, smaller programs
    assert cfg.world_block_for(100_000 * 61) == 64
    assert cfg.world_block_for(10) == 16


# ---------------------------------------------------------------------------- self collision

S_SELF = 11


def _self_inputs(seed, batch):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-0.3, 0.3, batch + (S_SELF, 3))
    r = rng.uniform(0.01, 0.08, batch + (S_SELF, 1))
    r[..., 3, 0] = -0.05  # disabled sphere: must never be picked, even with its buffer
    r[..., 5, 0] = 0.0
    return jnp.asarray(np.concatenate([c, r], -1), jnp.float32)


PAIRS = np.array([(i, j) for i in range(S_SELF) for j in range(i + 1, S_SELF) if (i * 7 + j) % 4],
                 np.int32)
BUFFER = jnp.asarray(np.linspace(0.0, 0.03, S_SELF), jnp.float32)


@pytest.fixture(scope="module")
def self_fns():
    def make(impl, cfg):
        f = lambda s, b: self_collision(s, PAIRS, b, impl=impl, config=cfg)  # noqa: E731
        vg = jax.value_and_grad(lambda s, b: jnp.sum(jnp.sin(3.0 * f(s, b))), argnums=(0, 1))
        return jax.jit(f), jax.jit(vg)

    return {"reference": make("reference", None), "tile": make("kernel", SMALL),
            "loop": make("kernel", dataclasses.replace(SMALL, self_tile_max_spheres=0)),
            "gather": make("kernel", GATHER)}


# several pair chunks (45 pairs in chunks of 8, the last one padded) and a partial last block
GATHER = dataclasses.replace(SMALL, self_gather_max_batch=1 << 30, self_gather_pairs=8, self_gather_block_b=4,
                             self_gather_num_warps=1)


@pytest.mark.parametrize("variant", ["tile", "loop", "gather"])
@pytest.mark.parametrize("seed,batch", [(0, (37,)), (1, (3, 5)), (2, (1,))])
def test_self_collision_matches_reference(self_fns, variant, seed, batch):
    sph = _self_inputs(seed, batch)
    val_k, vg_k = self_fns[variant]
    val_r, vg_r = self_fns["reference"]
    ck, cr = val_k(sph, BUFFER), val_r(sph, BUFFER)
    assert 0.2 < float(jnp.mean(cr > 0)) < 1.0 or batch == (1,), "inputs should mix hits and misses"
    _close(ck, cr, 1e-6, "self-collision value")
    (vk, (gsk, gbk)), (vr, (gsr, gbr)) = vg_k(sph, BUFFER), vg_r(sph, BUFFER)
    _close(vk, vr, 1e-5, "value of value_and_grad")
    _close(gsk, gsr, 1e-5, "d/d spheres")
    _close(gbk, gbr, 1e-5, "d/d buffer")
    assert np.all(np.asarray(gsk)[..., 3, :] == 0) and np.all(np.asarray(gsk)[..., 5, :] == 0), \
        "disabled spheres got a gradient"


@pytest.mark.parametrize("seed,batch", [(3, (37,)), (4, (2, 3))])
def test_self_collision_distance_matches_reference(seed, batch):
    from jaxmotion_kernels import self_collision_distance
    from jaxmotion_kernels import self_collision_distance_reference as reference

    sph = _self_inputs(seed, batch)
    f = jax.jit(lambda s: self_collision_distance(s, PAIRS, BUFFER, impl="kernel", config=GATHER))
    d, r = f(sph), reference(sph, PAIRS, BUFFER)
    assert np.any(np.asarray(r) < 0) and np.any(np.asarray(r) > 0)
    _close(d, r, 1e-6, "self-collision distance")
    if len(batch) == 2:  # under vmap (plan_path_batch vmaps its validity checks)
        _close(jax.vmap(f)(sph), r, 1e-6, "self-collision distance under vmap")
    off = sph.at[..., 3].set(0.0)  # every sphere disabled: FAR_DISTANCE, as the reference
    _close(f(off), reference(off, PAIRS, BUFFER), 0.0, "distance with every sphere disabled")
    # the policy: "auto" takes the gather kernel only up to self_gather_max_batch
    assert kcfg.DEFAULT_CONFIG.self_gather_max_batch == int(
        __import__("os").environ.get("JAXMOTION_SELF_GATHER_MAX_BATCH", "16384") or 16384)


def test_self_collision_gather_ties_pick_first_pair():
    # three pairs with the same penetration: the first in table order carries the gradient
    sph = jnp.array([[[0.0, 0, 0, 0.1], [0.15, 0, 0, 0.1], [0.0, 0.15, 0, 0.1], [0.0, 0, 0.15, 0.1]]])
    pairs = np.array([[0, 2], [0, 1], [0, 3]])
    buf = jnp.zeros(4)
    cfg = dataclasses.replace(GATHER, self_gather_pairs=2)  # the tie spans two chunks
    gk = jax.grad(lambda s: self_collision(s, pairs, buf, impl="kernel", config=cfg)[0])(sph)
    gr = jax.grad(lambda s: self_collision(s, pairs, buf, impl="reference")[0])(sph)
    _close(gk, gr, 1e-6, "tie gradient")
    assert np.asarray(gk)[0, 2, 1] != 0 and not np.any(np.asarray(gk)[0, 1])


def test_self_collision_analytic():
    # two spheres 0.15 apart with radii 0.1 + 0.1 and buffers 0.01 + 0.02: penetration 0.08
    sph = jnp.array([[[0.0, 0.0, 0.0, 0.1], [0.15, 0.0, 0.0, 0.1], [5.0, 0.0, 0.0, 0.1]]])
    buf = jnp.array([0.01, 0.02, 0.0])
    pairs = np.array([[0, 1], [1, 2]])
    f = lambda s: self_collision(s, pairs, buf, impl="kernel")[0]  # noqa: E731
    np.testing.assert_allclose(float(f(sph)), 0.08, atol=1e-6)
    g = np.asarray(jax.grad(f)(sph))[0]
    np.testing.assert_allclose(g, [[1, 0, 0, 1], [-1, 0, 0, 1], [0, 0, 0, 0]], atol=1e-6)
    far = sph.at[0, 1, 0].set(1.0)  # no overlap: zero cost, zero gradient
    assert float(f(far)) == 0.0 and not np.any(np.asarray(jax.grad(f)(far)))


def test_self_collision_rejects_bad_pairs():
    sph = _self_inputs(0, (2,))
    with pytest.raises(ValueError, match="outside"):
        self_collision(sph, np.array([[0, S_SELF]]), BUFFER, impl="kernel")
    with pytest.raises(ValueError, match="buffer"):
        self_collision(sph, PAIRS, BUFFER[:-1], impl="kernel")


# --------------------------------------------------------------------------- world collision


def _rand_quat(rng):
    q = rng.normal(size=4)
    return (q / np.linalg.norm(q)).tolist()


def _world():
    """Every primitive type, rotated, plus padded slots; one obstacle of each type (and a big
    cuboid over everything) disabled: they must contribute nothing."""
    rng = np.random.default_rng(7)

    def pose():
        return rng.uniform(-0.35, 0.35, 3).tolist() + _rand_quat(rng)

    obs = {
        "cuboid": [{"name": f"box{i}", "dims": rng.uniform(0.05, 0.3, 3).tolist(), "pose": pose()}
                   for i in range(3)] + [{"name": "box_off", "dims": [2.0, 2.0, 2.0], "pose": pose()}],
        "cylinder": [{"name": "cyl0", "radius": 0.08, "height": 0.3, "pose": pose()},
                     {"name": "cyl_off", "radius": 0.5, "height": 1.0, "pose": pose()}],
        "capsule": [{"name": "cap0", "radius": 0.05, "length": 0.25, "pose": pose()},
                    {"name": "cap_off", "radius": 0.5, "length": 1.0, "pose": pose()}],
        "sphere": [{"name": "ball0", "radius": 0.1, "position": rng.uniform(-0.3, 0.3, 3).tolist()},
                   {"name": "ball_off", "radius": 0.8, "position": [0.0, 0.0, 0.0]}],
    }
    world = World.from_obstacles(obs, WorldCapacity(cuboids=6, cylinders=3, capsules=3, spheres=3))
    for name in ("box_off", "cyl_off", "cap_off", "ball_off"):
        world = world.set_enabled(name, False)
    return world


def _spheres(seed, shape):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-0.3, 0.3, shape + (3,))
    r = rng.uniform(0.01, 0.08, shape + (1,))
    r.reshape(-1)[::9] = -0.02  # some disabled spheres
    return jnp.asarray(np.concatenate([c, r], -1), jnp.float32)


@pytest.fixture(scope="module")
def world():
    return _world()


@pytest.fixture(scope="module")
def world_fns():
    def make(impl, cfg):
        f = lambda w, s, e: world_collision(w, s, e, impl=impl, config=cfg)  # noqa: E731
        vg = jax.value_and_grad(lambda w, s, e: jnp.sum(jnp.sin(20.0 * f(w, s, e))), argnums=(1, 2))
        return jax.jit(f), jax.jit(vg)

    return {"kernel": make("kernel", SMALL), "reference": make("reference", None),
            "noskip": make("kernel", dataclasses.replace(SMALL, world_skip_far=False))}


def test_world_collision_matches_reference(world, world_fns):
    sph = _spheres(0, (9, 7))  # 63 lanes: two blocks of 32, the second partial
    eta = jnp.float32(0.03)
    (fk, vgk), (fr, vgr) = world_fns["kernel"], world_fns["reference"]
    ck, cr = fk(world, sph, eta), fr(world, sph, eta)
    assert 0.15 < float(jnp.mean(cr > 0)) < 0.9, "inputs should mix hits and misses"
    _close(ck, cr, 2e-6, "world cost")
    (vk, (gk, ek)), (vr, (gr, er)) = vgk(world, sph, eta), vgr(world, sph, eta)
    _close(vk, vr, 1e-4, "value of value_and_grad")
    _close(gk, gr, 1e-4, "d/d spheres")
    _close(ek, er, 1e-3 * max(1.0, abs(float(er))), "d/d activation distance")
    # the disabled obstacles cover most spheres: enabling them must change the cost
    on = world.set_enabled("box_off", True)
    assert float(jnp.sum(fr(on, sph, eta))) > float(jnp.sum(cr)) + 1.0


def test_world_collision_skip_is_exact(world, world_fns):
    sph = _spheres(1, (40,))
    ref = world_fns["reference"][0](world, sph, 0.02)
    for variant in ("kernel", "noskip"):
        _close(world_fns[variant][0](world, sph, 0.02), ref, 2e-6, f"world cost ({variant})")


def test_world_gradient_fallback(world):
    """Gradients w.r.t. obstacle poses and sizes come from the reference and must be correct."""
    sph = _spheres(2, (12,))
    small = World.from_obstacles(
        {"cuboid": [{"name": "b", "dims": [0.3, 0.2, 0.25], "pose": [0.05, 0, 0, 0.9, 0.1, 0.3, 0.2]}],
         "sphere": [{"name": "s", "radius": 0.12, "position": [-0.1, 0.1, 0.05]}]},
        WorldCapacity(cuboids=2, cylinders=0, capsules=0, spheres=1))
    names = ("cuboid_pose", "cuboid_dims", "sphere_center", "sphere_radius")
    leaves = {n: getattr(small, n) for n in names}

    def f(impl, prepared=False):
        def cost(leaves, s):
            w = small.replace(**leaves)
            # prepared: the table built from the same world, as solvers do outside their loops
            table = prepare_table(w) if prepared else None
            return jnp.sum(world_collision(w, s, 0.02, impl=impl, config=SMALL, table=table))

        return jax.jit(jax.grad(cost, argnums=(0, 1)))(leaves, sph)

    (gr, sr) = f("reference")
    for name in ("cuboid_pose", "sphere_radius"):
        assert float(jnp.max(jnp.abs(gr[name]))) > 0, f"test needs a nonzero d/d {name}"
    for prepared in (False, True):  # a given table adds nothing: its cotangent is zero
        gk, sk = f("kernel", prepared)
        for name in names:
            _close(gk[name], gr[name], 1e-5, f"d/d world.{name} (table given: {prepared})")
        _close(sk, sr, 1e-5, "d/d spheres alongside world gradients")


def test_obstacle_table_masks_and_bounds(world):
    table, layout = obstacle_table(world, jnp.float32)
    assert [k for k, _, _ in layout] == ["cuboid", "cylinder", "capsule", "sphere"]
    assert layout == table_layout(world)
    np.testing.assert_array_equal(np.asarray(prepare_table(world)), np.asarray(table))
    assert table.shape == (6 + 3 + 3 + 3, 19)
    bound = np.asarray(table[:, 3])
    valid = np.concatenate([np.asarray(world.mask(k)) for k, _, _ in layout])
    assert np.all(bound[~valid] < 0) and np.all(bound[valid] > 0)
    # the centre column is the obstacle position
    np.testing.assert_allclose(np.asarray(table[:3, :3]), np.asarray(world.cuboid_pose[:3, :3]),
                               atol=1e-6)


def test_empty_world_and_batch():
    empty = World.empty(WorldCapacity(cuboids=2, cylinders=0, capsules=0, spheres=0))
    sph = _spheres(3, (2, 3, 4))
    out = world_collision(empty, sph, impl="kernel", config=SMALL)
    assert out.shape == (2, 3, 4) and not np.any(np.asarray(out))


# --------------------------------------------------------------------------- world distance


@pytest.fixture(scope="module")
def distance_fns():
    def make(impl, cfg):
        f = lambda w, s, c: world_distance(w, s, c, impl=impl, config=cfg)  # noqa: E731
        return jax.jit(f), jax.jit(jax.vmap(f, in_axes=(0, 0, None)))

    return {"kernel": make("kernel", SMALL), "reference": make("reference", None),
            "noskip": make("kernel", dataclasses.replace(SMALL, world_skip_far=False))}


def test_world_distance_matches_reference(world, distance_fns):
    """min(cap, sphere distance) on 63 lanes (a partial last block), with caps that clip most, some
    and none of the distances; disabled spheres report min(cap, FAR_DISTANCE) as the reference."""
    sph = _spheres(5, (9, 7))
    full = distance_fns["reference"][0](world, sph, 1e3)
    assert 0.1 < float(jnp.mean(full < 0)) < 0.9, "inputs should mix penetrations and clearances"
    for cap in (0.0, 0.03, 1e3):
        ref = distance_fns["reference"][0](world, sph, cap)
        assert float(jnp.max(ref)) <= cap
        for variant in ("kernel", "noskip"):
            _close(distance_fns[variant][0](world, sph, cap), ref, 2e-6, f"distance ({variant}, cap {cap})")
    # vmapped over stacked worlds (the planner's batched queries): the second world has its big box on
    two = stack_worlds([world, world.set_enabled("box_off", True)])
    sph2 = jnp.stack([sph, _spheres(6, (9, 7))])
    ref2 = distance_fns["reference"][1](two, sph2, 0.05)
    assert float(jnp.mean(ref2[1] < 0)) > float(jnp.mean(ref2[0] < 0))
    _close(distance_fns["kernel"][1](two, sph2, 0.05), ref2, 2e-6, "distance under vmap")


def test_world_distance_gradient_is_the_reference_gradient(world):
    sph = _spheres(8, (5, 4))
    leaves = {n: getattr(world, n) for n in ("cuboid_pose", "cylinder_radius")}

    def grads(impl):
        def f(leaves, s):
            return jnp.sum(jnp.sin(7.0 * world_distance(world.replace(**leaves), s, 0.05, impl=impl, config=SMALL)))
        return jax.jit(jax.grad(f, argnums=(0, 1)))(leaves, sph)

    (gw_r, gs_r), (gw_k, gs_k) = grads("reference"), grads("kernel")
    assert float(jnp.max(jnp.abs(gs_r))) > 0 and float(jnp.max(jnp.abs(gw_r["cuboid_pose"]))) > 0
    _close(gs_k, gs_r, 1e-5, "d/d spheres")
    for name in leaves:
        _close(gw_k[name], gw_r[name], 1e-5, f"d/d world.{name}")


def test_in_collision_with_the_distance_kernel_matches_reference():
    """`in_collision` (the planner's validity check) with the kernel and a prepared table gives the
    reference's answers on Franka configurations in a MotionBenchMaker scene, margins 0 and 2 cm."""
    import jaxmotion as jm
    from jaxmotion.world import read_scene

    robot = jm.load_robot("franka_panda")
    scene = read_scene("mbm_bookshelf_small_0")
    w = scene.world
    rng = np.random.default_rng(9)
    lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
    q = jnp.asarray(rng.uniform(lo, hi, (48, robot.dof)), jnp.float32)
    table = world_table(w, "kernel")
    spheres = jm.forward_kinematics(robot, q).spheres
    d = np.asarray(sphere_world_distance(w, spheres))
    for margin in (0.0, 0.02):
        ref = jax.jit(lambda q: jm.in_collision(robot, w, q, margin, impl="reference"))(q)
        ker = jax.jit(lambda q: jm.in_collision(robot, w, q, margin, impl="kernel", table=table))(q)
        assert 0 < int(jnp.sum(ref)) < q.shape[0], "configurations should mix collisions and free ones"
        # a configuration may flip only where some sphere sits within float rounding of the margin
        flip = np.asarray(ref != ker)
        near = np.any(np.abs(d - margin) < 1e-5, axis=-1)
        assert not np.any(flip & ~near), f"margin {margin}: {int(flip.sum())} answers differ"


# --------------------------------------------------------------------------- swept collision

T_SW, S_SW, B_SW = 6, 5, 3


def _trajectories(seed):
    """Random walks with large steps (swept both ways, speed metric on) and slow spheres."""
    rng = np.random.default_rng(seed)
    steps = rng.normal(0.0, 0.09, (B_SW, T_SW, S_SW, 3))
    steps[:, :, 0] *= 0.05  # a slow sphere: never swept, never speed-scaled
    c = rng.uniform(-0.3, 0.3, (B_SW, 1, S_SW, 3)) + np.cumsum(steps, axis=1)
    r = np.broadcast_to(rng.uniform(0.02, 0.06, (B_SW, 1, S_SW, 1)), (B_SW, T_SW, S_SW, 1)).copy()
    r[:, :, 4] = -1.0  # disabled
    return jnp.asarray(np.concatenate([c, r], -1), jnp.float32)


@pytest.fixture(scope="module")
def swept_fns():
    def make(impl):
        def f(w, s, dt, e):
            return swept_world_collision(w, s, dt, e, 2, True, impl=impl, config=SMALL)

        vg = jax.value_and_grad(lambda w, s, dt, e: jnp.sum(jnp.sin(10.0 * f(w, s, dt, e))),
                                argnums=(1, 2, 3))
        return jax.jit(f), jax.jit(vg)

    return {"kernel": make("kernel"), "reference": make("reference")}


@pytest.fixture(scope="module")
def swept_world(world):
    """Cuboids and capsules only (the per-type SDF code is shared with the discrete kernel, tested
    on every type above); keeps the interpret-mode compile small."""
    cap = WorldCapacity(cuboids=6, cylinders=0, capsules=3, spheres=0)
    return World(**{**{f: getattr(world, f) for f in ("cuboid_pose", "cuboid_dims", "cuboid_mask",
                                                     "capsule_pose", "capsule_radius",
                                                     "capsule_length", "capsule_mask")},
                    **{f: getattr(World.empty(cap), f) for f in (
                        "cylinder_pose", "cylinder_radius", "cylinder_height", "cylinder_mask",
                        "sphere_center", "sphere_radius", "sphere_mask", "voxel_pose", "voxel_center",
                        "voxel_dims", "voxel_sdf", "voxel_mask")}})


def test_swept_collision_matches_reference(swept_world, swept_fns):
    world = swept_world
    traj = _trajectories(0)
    dt = jnp.asarray([0.05, 0.1, 0.2], jnp.float32)
    eta = jnp.float32(0.025)
    (fk, vgk), (fr, vgr) = swept_fns["kernel"], swept_fns["reference"]
    ck, cr = fk(world, traj, dt, eta), fr(world, traj, dt, eta)
    assert ck.shape == (B_SW, T_SW, S_SW)
    assert 0.1 < float(jnp.mean(cr > 0)) < 0.9, "inputs should mix hits and misses"
    _close(ck, cr, 1e-5 * max(1.0, float(jnp.max(cr))), "swept cost")
    (vk, gk), (vr, gr) = vgk(world, traj, dt, eta), vgr(world, traj, dt, eta)
    _close(vk, vr, 1e-4, "value of value_and_grad")
    scale = [max(1.0, float(jnp.max(jnp.abs(g)))) for g in gr]
    _close(gk[0], gr[0], 1e-4 * scale[0], "d/d spheres")
    _close(gk[1], gr[1], 1e-4 * scale[1], "d/d dt")
    _close(gk[2], gr[2], 1e-4 * scale[2], "d/d activation distance")
    assert float(jnp.max(jnp.abs(gr[1]))) > 0, "speed metric should be active somewhere"


def test_library_ik_cost_with_kernels_matches_reference():
    """IK's collision terms through `IKConfig.collision_impl="kernel"` (interpret mode here), under
    vmap and grad, equal the reference path; a bad impl name is rejected at config time."""
    import jaxmotion as jm
    from jaxmotion.planning.ik import IKConfig, _ik_cost
    from jaxmotion.world import load_scene

    robot = jm.load_robot("franka_panda")
    shelf = load_scene("mbm_bookshelf_small_0")
    from jaxmotion.costs.collision import world_collision_cost

    q = jax.random.uniform(jax.random.PRNGKey(0), (256, robot.dof), minval=robot.lower, maxval=robot.upper)
    # configurations whose spheres are near the shelf: the world term is active (self-collision too)
    hit = jnp.sum(world_collision_cost(shelf, jm.forward_kinematics(robot, q).spheres, 0.01), -1) > 0
    q = jnp.concatenate([q[hit][:3], robot.retract[None]])
    assert int(jnp.sum(hit)) >= 3
    goals = jm.forward_kinematics(robot, robot.retract).tool_poses[None]
    out = {}
    for impl, prepared in (("reference", False), ("kernel", False), ("kernel", True)):
        cfg = IKConfig(collision_impl=impl)
        fn = jax.vmap(jax.value_and_grad(lambda x, r, w: _ik_cost(  # noqa: E731
            x, r, w, goals, r.retract, cfg, table=world_table(w, impl) if prepared else None)), (0, None, None))
        out[impl, prepared] = jax.jit(fn)(q, robot, shelf)
    for prepared in (False, True):  # the table built in the cost, or given (as solve_ik passes it)
        np.testing.assert_allclose(out["kernel", prepared][0], out["reference", False][0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(out["kernel", prepared][1], out["reference", False][1], rtol=1e-4, atol=1e-4)
    assert np.all(np.asarray(out["reference", False][0])[:3] > 1.0)  # the collision terms dominate there
    with pytest.raises(ValueError, match="collision_impl"):
        IKConfig(collision_impl="fast")


def test_library_trajopt_cost_with_kernels_matches_reference():
    """Trajopt's self and world collision terms (swept on the waypoints, or discrete on the interpolant)
    through `TrajOptConfig.collision_impl="kernel"` (interpret mode here) with the obstacle table
    given, value and gradient over a batch of seeds, equal the reference path."""
    import jaxmotion as jm
    from jaxmotion.planning import trajopt as to
    from jaxmotion.costs.collision import self_collision_cost, swept_world_collision_cost
    from jaxmotion.world import read_scene

    robot = jm.load_robot("franka_panda")
    scene = read_scene("mbm_bookshelf_small_0")
    shelf = scene.world
    T = 10
    start = jnp.asarray(scene.problems[0]["start"], jnp.float32)
    goal_q = jnp.asarray(scene.problems[0]["goal"], jnp.float32)
    goal_pose = jm.forward_kinematics(robot, goal_q).tool_poses[None]
    ramp = jnp.linspace(0.0, 1.0, T)[:, None]
    # noisy straight lines between the scene's start and goal: both collision terms are active
    x = start + ramp * (goal_q - start) + 0.6 * jax.random.normal(jax.random.PRNGKey(1), (2, T, robot.dof))
    sph = jm.forward_kinematics(robot, x).spheres
    assert float(jnp.sum(swept_world_collision_cost(shelf, sph, 0.1, 0.025))) > 0.1
    assert float(jnp.sum(self_collision_cost(sph, robot.self_collision_pairs, robot.self_collision_buffer))) > 0.1
    out = {}
    # the swept world term (interp_steps=0) and the discrete one on the interpolant (the default), the
    # kernels given the table as trajopt's solver loop passes it (the kernels' own tests build it inside)
    for impl, m, prepared in (("reference", 0, False), ("kernel", 0, True), ("reference", 3, False),
                              ("kernel", 3, True)):
        cfg = to.TrajOptConfig(horizon=T, collision_impl=impl, interp_steps=m)
        fn = jax.vmap(jax.value_and_grad(lambda x, r, w: to.trajectory_cost(  # noqa: E731
            x, 0.1, r, w, start, goal_pose, goal_q, cfg, False, table=world_table(w, impl) if prepared else None)),
            (0, None, None))
        out[impl, m, prepared] = jax.jit(fn)(x, robot, shelf)
    for impl, m, prepared in out:
        ref = out["reference", m, False]
        np.testing.assert_allclose(out[impl, m, prepared][0], ref[0], rtol=1e-4)
        np.testing.assert_allclose(out[impl, m, prepared][1], ref[1], rtol=1e-3, atol=1e-2)
    with pytest.raises(ValueError, match="collision_impl"):
        to.TrajOptConfig(collision_impl="fast")
