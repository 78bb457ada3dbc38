"""Forward kinematics of the arm in pure JAX and damped-least-squares inverse kinematics.

The chain (body offsets, joint axes, tool site) is read once from the compiled MuJoCo model,
so FK here matches MuJoCo's to float precision (pinned by a test) while being a handful of
3x3 products: cheap enough to iterate IK inside a vmapped, jitted demonstrator without a
full MJX kinematics pass.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sarm_jax.envs import scene


@dataclasses.dataclass(frozen=True)
class ArmChain:
    root_pos: np.ndarray  # [3] world position of the chain's parent body (base)
    body_pos: np.ndarray  # [6, 3] offset of each jointed body in its parent
    body_rot: np.ndarray  # [6, 3, 3] fixed rotation of each body in its parent
    axis: np.ndarray  # [6, 3] joint axis in the body frame
    site_pos: np.ndarray  # [3] grasp site in the hand frame
    lower: np.ndarray  # [6] joint ranges
    upper: np.ndarray


def arm_chain(model: mujoco.MjModel) -> ArmChain:
    bodies = []
    for name in scene.ARM_JOINTS:
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if np.any(model.jnt_pos[j] != 0):
            raise ValueError(f"arm joint {name!r} must sit at its body origin for this FK")
        bodies.append((model.jnt_bodyid[j], model.jnt_axis[j].copy()))
    rots = []
    for b, _ in bodies:
        r = np.zeros(9)
        mujoco.mju_quat2Mat(r, model.body_quat[b])
        rots.append(r.reshape(3, 3))
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    parent = model.body_parentid[bodies[0][0]]
    if np.any(data.xmat[parent].reshape(3, 3) != np.eye(3)):
        raise ValueError("the arm's base body must not be rotated")
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "grasp")
    ranges = np.array(scene.ARM_RANGES)
    return ArmChain(
        root_pos=data.xpos[parent].copy(),
        body_pos=np.stack([model.body_pos[b] for b, _ in bodies]),
        body_rot=np.stack(rots),
        axis=np.stack([a for _, a in bodies]),
        site_pos=model.site_pos[site].copy(),
        lower=ranges[:, 0],
        upper=ranges[:, 1],
    )


def _axis_angle(axis: jax.Array, angle: jax.Array) -> jax.Array:
    x, y, z = axis
    c, s = jnp.cos(angle), jnp.sin(angle)
    k = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return jnp.eye(3) + s * k + (1 - c) * (k @ k)


def fk(chain: ArmChain, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World position [3] and rotation [3, 3] of the grasp site for arm joints q [6]."""
    pos = jnp.asarray(chain.root_pos, q.dtype)
    rot = jnp.eye(3, dtype=q.dtype)
    for i in range(6):
        pos = pos + rot @ chain.body_pos[i]
        rot = rot @ chain.body_rot[i] @ _axis_angle(jnp.asarray(chain.axis[i], q.dtype), q[i])
    return pos + rot @ chain.site_pos, rot


def orientation_error(rot: jax.Array, target: jax.Array) -> jax.Array:
    """Small-angle rotation vector taking `rot` to `target` (both [3, 3])."""
    return 0.5 * (jnp.cross(rot[:, 0], target[:, 0]) + jnp.cross(rot[:, 1], target[:, 1]) + jnp.cross(rot[:, 2], target[:, 2]))


def top_down_rotation(yaw: jax.Array) -> jax.Array:
    """Tool axis (hand x) pointing down, fingers closing along (cos yaw, sin yaw, 0)."""
    x = jnp.array([0.0, 0.0, -1.0])
    y = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), 0.0 * yaw])
    return jnp.stack([x, y, jnp.cross(x, y)], axis=1)


def tool_yaw(rot: jax.Array) -> jax.Array:
    """Yaw of the finger-closing axis (hand y) projected on the table plane."""
    return jnp.arctan2(rot[1, 1], rot[0, 1])


def dls_step(
    chain: ArmChain,
    q: jax.Array,
    target_pos: jax.Array,
    target_rot: jax.Array,
    damping: float = 0.05,
    rot_weight: float = 0.3,
    max_dq: float = 0.25,
) -> jax.Array:
    """One damped-least-squares update of q [6] toward a grasp-site pose, within joint ranges.

    The rotation error is weighted (metres vs radians) so a 1 cm position error and a 0.03 rad
    orientation error pull alike; `max_dq` caps each joint's change so a far target cannot
    fling the solution across a singularity.
    """
    w = jnp.array([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight], q.dtype)

    def err(qq):
        p, r = fk(chain, qq)
        return jnp.concatenate([target_pos - p, orientation_error(r, target_rot)]) * w

    e = err(q)
    jac = -jax.jacfwd(err)(q)  # d(pose)/dq, weighted
    jjt = jac @ jac.T + (damping**2) * jnp.eye(6, dtype=q.dtype)
    dq = jac.T @ jnp.linalg.solve(jjt, e)
    dq = jnp.clip(dq, -max_dq, max_dq)
    return jnp.clip(q + dq, chain.lower, chain.upper)


def solve_ik(chain: ArmChain, q0: jax.Array, target_pos, target_rot, iters: int = 30, **kw) -> jax.Array:
    def body(q, _):
        return dls_step(chain, q, target_pos, target_rot, **kw), None

    q, _ = jax.lax.scan(body, q0, None, length=iters)
    return q
