"""Scene, kinematics and grasp physics (plain MuJoCo and the host backend: fast on CPU)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from sarm_jax.envs import ik, make_env, rollouts, scene


@pytest.fixture(scope="module")
def model():
    return scene.build_model()


def test_scene_structure(model):
    ix = scene.scene_index(model)
    assert (model.nq, model.nv, model.nu) == (15, 14, 8)  # 6 arm + 2 finger joints + free cube
    # MJX-friendly: no implicit collisions, only the explicit pairs.
    assert np.all(model.geom_contype == 0) and np.all(model.geom_conaffinity == 0)
    pairs = {(model.geom(a).name, model.geom(b).name) for a, b in zip(model.pair_geom1, model.pair_geom2)}
    assert pairs == {("table", "cube0"), ("pad_l0", "cube0"), ("pad_l1", "cube0"), ("pad_r0", "cube0"),
                     ("pad_r1", "cube0"), ("table", "pad_l1"), ("table", "pad_r1")}
    assert model.opt.jacobian == mujoco.mjtJacobian.mjJAC_DENSE
    assert model.opt.iterations == 4 and model.opt.ls_iterations == 6
    assert model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert {model.cam(i).name for i in range(model.ncam)} == {"top", "wrist"}
    goal = model.site("goal")
    np.testing.assert_allclose(goal.size, scene.GOAL_HALF)
    assert goal.rgba[3] < 0.5  # translucent
    # realistic masses: an arm of about 8 kg, a 100 g cube, joint limits and position servos
    assert 6.0 < model.body_subtreemass[model.body("link1").id] < 10.0
    assert model.body_mass[ix.cube_body[0]] == pytest.approx(scene.CUBE_MASS)
    assert np.all(model.jnt_limited[[model.joint(n).id for n in scene.ARM_JOINTS + scene.FINGER_JOINTS]])
    assert np.all(model.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)  # position actuators
    assert model.opt.timestep * 10 == pytest.approx(1 / 30, rel=1e-12)


def test_unload_scene_pairs():
    m = scene.build_model(scene.SceneConfig(n_cubes=3, goal_region=False, areas=True))
    names = {(m.geom(a).name, m.geom(b).name) for a, b in zip(m.pair_geom1, m.pair_geom2)}
    assert ("cube0", "cube2") in names and ("cube1", "cube2") in names
    assert m.npair == 3 * 5 + 3 + 2
    with pytest.raises(ValueError, match="at least one cube"):
        scene.scene_xml(scene.SceneConfig(n_cubes=0))


def test_fk_matches_mujoco(model):
    chain = ik.arm_chain(model)
    d = mujoco.MjData(model)
    ix = scene.scene_index(model)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(chain.lower, chain.upper) * 0.8
        d.qpos[ix.arm_qpos] = q
        mujoco.mj_kinematics(model, d)
        p, r = ik.fk(chain, jnp.asarray(q, jnp.float32))
        np.testing.assert_allclose(p, d.site_xpos[ix.grasp_site], atol=2e-6)
        np.testing.assert_allclose(r, d.site_xmat[ix.grasp_site].reshape(3, 3), atol=2e-6)


def test_dls_ik_reaches_top_down_poses(model):
    chain = ik.arm_chain(model)
    solve = jax.jit(lambda p, yaw: ik.solve_ik(chain, jnp.asarray(scene.HOME_QPOS, jnp.float32), p, ik.top_down_rotation(yaw), iters=40))
    for target, yaw in [((0.34, -0.2, 0.025), 1.2), ((0.54, 0.05, 0.025), 1.9), ((0.42, 0.18, 0.2), 1.57)]:
        q = solve(jnp.array(target), jnp.float32(yaw))
        p, r = ik.fk(chain, q)
        assert np.abs(np.asarray(p) - target).max() < 1e-3
        assert np.abs(np.asarray(ik.orientation_error(r, ik.top_down_rotation(yaw)))).max() < 1e-3
        assert np.all(q >= chain.lower) and np.all(q <= chain.upper)


def test_grasp_holds_under_motion():
    """An expert grasps, lifts, carries and then holds the cube for 4 s: it must not slip out."""
    env = make_env("cube_lift", hold_steps=10_000)  # never 'succeed': keep holding
    r = rollouts.rollout_host(env, jax.random.key(3), ["expert"] * 4, horizon=240)
    from sarm_jax.envs import demonstrator as dl

    for i in range(4):
        stage = r.stage[i]
        hold = np.nonzero(stage == dl.HOLD)[0]
        assert len(hold) > 100, "the expert should be holding the cube in the goal region"
        # cube centre relative to the grasp site, from the recorded qpos (FK of the arm)
        chain = env.chain
        q = r.qpos[i, hold]
        grasp = np.stack([np.asarray(ik.fk(chain, jnp.asarray(x[env.index.arm_qpos], jnp.float32))[0]) for x in q[::10]])
        cube = q[::10, env.index.cube_qpos[0] : env.index.cube_qpos[0] + 3]
        offset = cube - grasp
        assert np.abs(offset).max() < 0.02  # still between the pads
        assert np.ptp(offset[:, 2]) < 0.004  # creeps less than 4 mm over the hold
