"""The Robot pytree: a kinematic tree with collision spheres.

Links are stored in topological order (parents before children, link 0 is the base). Each link
has the joint that connects it to its parent. Every joint's scalar value is
`multiplier * q[source] + offset`: an actuated joint has multiplier 1, offset 0; a mimic joint
points at its master's actuated index with the mimic multiplier/offset; a locked or fixed joint
has source -1 and its value in `offset`.

Static (hashed metadata): names, parent indices, joint types, joint sources, sphere->link map,
tool links, the self-collision sphere-pair table. Dynamic (jax.Array leaves, vmappable and
differentiable): joint origins, axes, mimic coefficients, limits, retract configuration, sphere
centres and radii, self-collision buffers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxmotion._pytree import StaticArray, pytree_dataclass, static_field

FIXED = 0
REVOLUTE = 1
PRISMATIC = 2


@pytree_dataclass
class Robot:
    """A robot as spheres on a kinematic tree.

    Shapes: `n_links` links (incl. the base), `dof` actuated joints, `n_spheres` spheres.
    """

    # dynamic leaves
    joint_origin_pos: jax.Array  # (n_links, 3) parent-link -> joint frame translation
    joint_origin_rot: jax.Array  # (n_links, 3, 3) parent-link -> joint frame rotation
    joint_axis: jax.Array  # (n_links, 3) unit axis in the joint frame
    joint_multiplier: jax.Array  # (n_links,) value = multiplier * q[source] + offset
    joint_offset: jax.Array  # (n_links,)
    lower: jax.Array  # (dof,) position limits, rad or m
    upper: jax.Array  # (dof,)
    velocity_limit: jax.Array  # (dof,) rad/s
    acceleration_limit: jax.Array  # (dof,) rad/s^2
    jerk_limit: jax.Array  # (dof,) rad/s^3
    retract: jax.Array  # (dof,) default configuration
    sphere_centers: jax.Array  # (n_spheres, 3) in the owning link's frame
    sphere_radii: jax.Array  # (n_spheres,)
    self_collision_buffer: jax.Array  # (n_spheres,) added to the radius for self-collision
    # static metadata
    name: str = static_field()
    link_names: tuple = static_field()  # (n_links,)
    joint_names: tuple = static_field()  # (dof,) actuated joints, in q order
    parent: tuple = static_field()  # (n_links,) parent link index, -1 for the base
    joint_type: tuple = static_field()  # (n_links,) FIXED / REVOLUTE / PRISMATIC
    joint_source: tuple = static_field()  # (n_links,) index into q or -1
    sphere_link: StaticArray = static_field()  # (n_spheres,) owning link index
    tool_links: tuple = static_field()  # (n_tools,) link indices of the tool frames
    self_collision_pairs: StaticArray = static_field()  # (P, 2) sphere index pairs to check
    locked_joints: tuple = static_field(default=())  # ((name, value), ...) for reporting

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def n_links(self) -> int:
        return len(self.link_names)

    @property
    def n_spheres(self) -> int:
        return int(self.sphere_link.shape[0])

    @property
    def n_tools(self) -> int:
        return len(self.tool_links)

    @property
    def tool_names(self) -> tuple:
        return tuple(self.link_names[i] for i in self.tool_links)

    def link_index(self, name: str) -> int:
        try:
            return self.link_names.index(name)
        except ValueError:
            raise KeyError(f"robot {self.name!r} has no link {name!r}; links: {list(self.link_names)}") from None

    def check_q(self, q) -> None:
        """Raise a clear error when `q` (..., dof) has the wrong trailing size (call time, not traced)."""
        shape = np.shape(q)
        if len(shape) == 0 or shape[-1] != self.dof:
            raise ValueError(f"q must have shape (..., {self.dof}) for {self.name!r}, got {shape}")


def as_float_array(x, dtype=None) -> jax.Array:
    return jnp.asarray(np.asarray(x, dtype=np.float64), dtype=dtype or jnp.float32)
