"""The manipulation scene, written in code: table, 6-DoF arm with a parallel-jaw gripper, cubes.

Everything is primitive geoms, so nothing is downloaded.  The arm is a PUMA-like chain
(base yaw, shoulder pitch, elbow pitch, then a roll-pitch-roll spherical wrist) whose tool
axis is the local +x axis of the `hand` body; the two fingers slide along the hand's local y.
With the wrist roll at 0 the tool points straight down when shoulder + elbow + wrist pitch
sum to pi/2, which is what the scripted demonstrator uses for top-down grasps.

MJX-friendliness (why the options below are what they are):
* every geom has contype = conaffinity = 0 and collisions come only from explicit `<pair>`s,
  so the collision driver evaluates a handful of cheap primitive pairs (sphere-box,
  box-plane, sphere-plane) instead of all geom pairs;
* each finger pad is two spheres, so a grasp has four point contacts: enough to resist the
  cube rotating about the grasp axis, far cheaper than box-box pad contacts;
* the table's collision surface is a plane (box-plane and sphere-plane are the cheapest
  colliders); the table box itself is visual only;
* Newton solver with few iterations, pyramidal cones, dense Jacobian (GPU friendly), and a
  stiff impedance on the pad contacts so grasps hold without creeping;
* gravity compensation on the arm links (a real arm's controller does this), so position
  targets are tracked without steady-state droop.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

CONTROL_HZ = 30.0  # frames are 30 fps, as in the paper (a frame gap of 30 is one second)

ARM_JOINTS = ("shoulder_yaw", "shoulder_pitch", "elbow", "wrist_roll", "wrist_pitch", "hand_roll")
FINGER_JOINTS = ("finger_left", "finger_right")
ARM_RANGES = ((-2.9, 2.9), (-1.6, 1.9), (-1.2, 2.6), (-2.9, 2.9), (-2.2, 2.2), (-3.1, 3.1))
FINGER_RANGE = (0.0, 0.045)  # each finger slide travels 4.5 cm
PAD_RADIUS = 0.006
# The opening is the gap between the pads: 2 * slide - 2 * pad radius (7.8 cm fully open).
MAX_OPENING = 2 * FINGER_RANGE[1] - 2 * PAD_RADIUS
# Home pose: grasp point at about (0.35, 0, 0.25), tool pointing down (pitches sum to pi/2).
HOME_QPOS = (0.0, 0.08, 0.10, 0.0, np.pi / 2 - 0.18, 0.0)

CUBE_HALF = 0.025  # 5 cm wooden cube
CUBE_MASS = 0.1
CUBE_COLORS = ((0.85, 0.15, 0.15), (0.15, 0.35, 0.85), (0.95, 0.75, 0.1), (0.2, 0.7, 0.3), (0.6, 0.2, 0.7))

# Cube-lift: the goal region is a fixed box-shaped space above the table.
GOAL_CENTER = (0.42, 0.18, 0.20)
GOAL_HALF = (0.07, 0.07, 0.05)
LIFT_START = ((0.34, 0.54), (-0.20, 0.05))  # (x range, y range) of the cube's initial position

# Unload: cubes start in a source area and go to a target area, both marked on the table.
SOURCE_CENTER = (0.45, -0.19)
TARGET_CENTER = (0.45, 0.19)
AREA_HALF = (0.12, 0.12)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    n_cubes: int = 1
    goal_region: bool = True  # draw the cube-lift goal region
    areas: bool = False  # draw the unload source/target areas
    timestep: float = 1.0 / 300.0  # 10 physics steps per 30 Hz control step
    iterations: int = 4
    ls_iterations: int = 6
    friction: float = 1.0
    # Soft pyramidal contacts let a held cube creep down the pads (about 4 mm/s with the default
    # impedance); a stiffer impedance on the pad pairs cuts it to under 1 mm/s.  (impratio 10
    # stops the creep too, but makes cube-table impacts unstable at 4 solver iterations.)
    impratio: float = 1.0
    pad_solimp: tuple = (0.99, 0.99, 0.001)
    offscreen_size: int = 640


def _mat(rgba) -> str:
    return " ".join(f"{v:g}" for v in rgba)


def _cube_bodies(n_cubes: int) -> list[str]:
    """The free cubes' bodies, cube0 to cube{n_cubes - 1}."""
    h = CUBE_HALF
    cubes = []
    for i in range(n_cubes):
        r, g, b = CUBE_COLORS[i]
        # Initial positions are overwritten by reset(); spread them so the model is valid as is.
        cubes.append(f"""
    <body name="cube{i}" pos="{0.40 + 0.08 * i:g} -0.1 {h:g}">
      <freejoint name="cube{i}"/>
      <geom name="cube{i}" type="box" size="{h:g} {h:g} {h:g}" mass="{CUBE_MASS:g}" rgba="{r:g} {g:g} {b:g} 1"
            contype="0" conaffinity="0"/>
    </body>""")
    return cubes


def _contact_pairs(cfg: SceneConfig) -> list[str]:
    """Every collision the scene has: each cube with the table, the pads and the other cubes, and
    the fingertips with the table."""
    pairs = []
    fr = f"{cfg.friction:g} {cfg.friction:g} 0.005 0.0001 0.0001"
    pad_imp = " ".join(f"{v:g}" for v in cfg.pad_solimp)
    for i in range(cfg.n_cubes):
        pairs.append(f'<pair geom1="table" geom2="cube{i}" condim="3" friction="{fr}"/>')
        for pad in ("pad_l0", "pad_l1", "pad_r0", "pad_r1"):
            pairs.append(f'<pair geom1="{pad}" geom2="cube{i}" condim="3" friction="{fr}" solimp="{pad_imp}"/>')
        for j in range(i + 1, cfg.n_cubes):
            pairs.append(f'<pair geom1="cube{i}" geom2="cube{j}" condim="3" friction="{fr}"/>')
    for tip in ("pad_l1", "pad_r1"):
        pairs.append(f'<pair geom1="table" geom2="{tip}" condim="3" friction="{fr}"/>')
    return pairs


def _region_sites(cfg: SceneConfig) -> list[str]:
    """The visual marks on the table: the cube-lift goal region, the unload source/target areas."""
    sites = []
    if cfg.goal_region:
        gc, gh = GOAL_CENTER, GOAL_HALF
        sites.append(
            f'<site name="goal" type="box" pos="{gc[0]:g} {gc[1]:g} {gc[2]:g}" '
            f'size="{gh[0]:g} {gh[1]:g} {gh[2]:g}" rgba="0.1 0.9 0.2 0.25"/>'
        )
    if cfg.areas:
        for name, (cx, cy), rgba in (("source", SOURCE_CENTER, "0.9 0.5 0.1 0.35"), ("target", TARGET_CENTER, "0.1 0.9 0.2 0.35")):
            sites.append(
                f'<site name="{name}" type="box" pos="{cx:g} {cy:g} 0.0005" '
                f'size="{AREA_HALF[0]:g} {AREA_HALF[1]:g} 0.0005" rgba="{rgba}"/>'
            )
    return sites


def _arm_body(arm_range: dict[str, str]) -> str:
    """The arm's body tree, from the base to the gripper's fingers (`arm_range`: joint -> "lo hi")."""
    return f"""\
    <body name="base" pos="0 0 0">
      <geom type="cylinder" size="0.08 0.02" pos="0 0 0.02" material="dark" mass="4"/>
      <body name="link1" pos="0 0 0.04" gravcomp="1">
        <joint name="shoulder_yaw" axis="0 0 1" range="{arm_range['shoulder_yaw']}" damping="8"/>
        <geom type="cylinder" size="0.06 0.06" pos="0 0 0.06" material="metal" mass="2.5"/>
        <body name="upper_arm" pos="0 0 0.12" gravcomp="1">
          <joint name="shoulder_pitch" axis="0 1 0" range="{arm_range['shoulder_pitch']}" damping="10"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.32" size="0.04" material="metal" mass="2.0"/>
          <body name="forearm" pos="0 0 0.32" gravcomp="1">
            <joint name="elbow" axis="0 1 0" range="{arm_range['elbow']}" damping="6"/>
            <geom type="capsule" fromto="0 0 0 0.28 0 0" size="0.035" material="metal" mass="1.2"/>
            <body name="wrist1" pos="0.28 0 0" gravcomp="1">
              <joint name="wrist_roll" axis="1 0 0" range="{arm_range['wrist_roll']}" damping="1.5"/>
              <geom type="capsule" fromto="0 0 0 0.05 0 0" size="0.03" material="dark" mass="0.4"/>
              <body name="wrist2" pos="0.05 0 0" gravcomp="1">
                <joint name="wrist_pitch" axis="0 1 0" range="{arm_range['wrist_pitch']}" damping="1.5"/>
                <geom type="cylinder" fromto="0 -0.03 0 0 0.03 0" size="0.03" material="metal" mass="0.3"/>
                <body name="hand" pos="0.05 0 0" gravcomp="1">
                  <joint name="hand_roll" axis="1 0 0" range="{arm_range['hand_roll']}" damping="1"/>
                  <geom type="box" size="0.02 0.055 0.025" pos="0.02 0 0" material="dark" mass="0.35"/>
                  <camera name="wrist" pos="0.0 0 0.07" xyaxes="0 -1 0 0.5 0 0.866" fovy="70"/>
                  <site name="grasp" pos="0.119 0 0" size="0.006" rgba="1 0 0 0.5" group="3"/>
                  <body name="finger_left" pos="0.04 0 0" gravcomp="1">
                    <joint name="finger_left" class="finger"/>
                    <geom type="box" size="0.05 0.007 0.012" pos="0.05 0.007 0" material="metal" mass="0.05"/>
                    <geom name="pad_l0" type="sphere" size="0.006" pos="0.065 0.0 0" rgba="0.1 0.1 0.1 1" mass="0.005"/>
                    <geom name="pad_l1" type="sphere" size="0.006" pos="0.093 0.0 0" rgba="0.1 0.1 0.1 1" mass="0.005"/>
                  </body>
                  <body name="finger_right" pos="0.04 0 0" gravcomp="1">
                    <joint name="finger_right" class="finger" axis="0 -1 0"/>
                    <geom type="box" size="0.05 0.007 0.012" pos="0.05 -0.007 0" material="metal" mass="0.05"/>
                    <geom name="pad_r0" type="sphere" size="0.006" pos="0.065 0.0 0" rgba="0.1 0.1 0.1 1" mass="0.005"/>
                    <geom name="pad_r1" type="sphere" size="0.006" pos="0.093 0.0 0" rgba="0.1 0.1 0.1 1" mass="0.005"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def _actuators(arm_range: dict[str, str]) -> str:
    """One position actuator per arm joint and finger."""
    lo, hi = FINGER_RANGE
    return f"""\
  <actuator>
    <position name="shoulder_yaw" joint="shoulder_yaw" kp="400" ctrlrange="{arm_range['shoulder_yaw']}" forcerange="-80 80"/>
    <position name="shoulder_pitch" joint="shoulder_pitch" kp="600" ctrlrange="{arm_range['shoulder_pitch']}" forcerange="-120 120"/>
    <position name="elbow" joint="elbow" kp="400" ctrlrange="{arm_range['elbow']}" forcerange="-80 80"/>
    <position name="wrist_roll" joint="wrist_roll" kp="60" ctrlrange="{arm_range['wrist_roll']}" forcerange="-15 15"/>
    <position name="wrist_pitch" joint="wrist_pitch" kp="60" ctrlrange="{arm_range['wrist_pitch']}" forcerange="-15 15"/>
    <position name="hand_roll" joint="hand_roll" kp="30" ctrlrange="{arm_range['hand_roll']}" forcerange="-8 8"/>
    <position name="finger_left" joint="finger_left" kp="300" ctrlrange="{lo:g} {hi:g}" forcerange="-12 12"/>
    <position name="finger_right" joint="finger_right" kp="300" ctrlrange="{lo:g} {hi:g}" forcerange="-12 12"/>
  </actuator>"""


def scene_xml(cfg: SceneConfig = SceneConfig()) -> str:
    """MJCF of the scene with `cfg.n_cubes` free cubes named cube0, cube1, ..."""
    if cfg.n_cubes < 1:
        raise ValueError(f"scene needs at least one cube, got n_cubes={cfg.n_cubes}")
    if cfg.n_cubes > len(CUBE_COLORS):
        raise ValueError(f"scene supports at most {len(CUBE_COLORS)} cubes, got n_cubes={cfg.n_cubes}")
    lo, hi = FINGER_RANGE
    arm_range = {n: f"{a:g} {b:g}" for n, (a, b) in zip(ARM_JOINTS, ARM_RANGES)}
    cubes, pairs, sites = _cube_bodies(cfg.n_cubes), _contact_pairs(cfg), _region_sites(cfg)
    return f"""
<mujoco model="sarm_manipulation">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep!r}" iterations="{cfg.iterations}" ls_iterations="{cfg.ls_iterations}"
          solver="Newton" cone="pyramidal" impratio="{cfg.impratio:g}" jacobian="dense" integrator="Euler">
    <flag eulerdamp="enable"/>
  </option>
  <visual>
    <global offwidth="{cfg.offscreen_size}" offheight="{cfg.offscreen_size}"/>
    <!-- no shadow maps and no multisampling: on the CPU software GL they cost 7x and 2x the frame
         (16 ms with shadows, 4.6 ms with 4x MSAA, 2.1 ms with neither at 224 px) -->
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.6 0.6 0.6"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0" solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <joint armature="0.05" damping="2.0"/>
    <default class="finger">
      <!-- overdamped like a real parallel gripper: a fast, underdamped jaw slams the pads into
           the cube and squeezes it out like a seed -->
      <joint type="slide" axis="0 1 0" armature="0.01" damping="15" range="{lo:g} {hi:g}"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.62 0.52 0.40" rgb2="0.58 0.48 0.36" width="64" height="64"/>
    <material name="wood" texture="grid" texrepeat="6 6"/>
    <material name="metal" rgba="0.7 0.72 0.75 1" specular="0.4"/>
    <material name="dark" rgba="0.15 0.15 0.17 1"/>
  </asset>
  <worldbody>
    <light pos="0.4 0 1.5" dir="0 0 -1" diffuse="0.5 0.5 0.5" castshadow="false"/>
    <!-- the table top is z = 0: a collision plane and a visual slab with legs -->
    <geom name="table" type="plane" size="0.8 0.6 0.01" pos="0.35 0 0" rgba="0 0 0 0"/>
    <geom name="table_top" type="box" size="0.8 0.6 0.02" pos="0.35 0 -0.02" material="wood" mass="0"/>
    <geom name="table_leg" type="box" size="0.05 0.05 0.35" pos="0.35 0 -0.39" material="dark" mass="0"/>
    <camera name="top" pos="0.42 0 0.95" xyaxes="0 -1 0 1 0 0" fovy="45"/>
    {''.join(sites)}
{_arm_body(arm_range)}
    {''.join(cubes)}
  </worldbody>
  <contact>
    {chr(10).join('    ' + p for p in pairs)}
  </contact>
{_actuators(arm_range)}
</mujoco>
"""


def build_model(cfg: SceneConfig = SceneConfig()) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(scene_xml(cfg))


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Addresses into qpos/qvel/ctrl that the environments and the demonstrator need."""

    arm_qpos: np.ndarray  # [6]
    arm_dof: np.ndarray  # [6]
    finger_qpos: np.ndarray  # [2]
    finger_dof: np.ndarray  # [2]
    cube_qpos: np.ndarray  # [n_cubes] start of each cube's 7 free-joint coordinates
    cube_dof: np.ndarray  # [n_cubes] start of each cube's 6 free-joint velocities
    cube_body: np.ndarray  # [n_cubes]
    grasp_site: int
    hand_body: int
    pad_geoms: np.ndarray  # [4]
    tip_geoms: np.ndarray  # [2]
    table_geom: int
    cube_geoms: np.ndarray  # [n_cubes]


def scene_index(model: mujoco.MjModel) -> SceneIndex:
    def jid(name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)

    def gid(name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)

    n_cubes = sum(1 for i in range(model.nbody) if (model.body(i).name or "").startswith("cube"))
    arm = [jid(n) for n in ARM_JOINTS]
    fing = [jid(n) for n in FINGER_JOINTS]
    cubes = [jid(f"cube{i}") for i in range(n_cubes)]
    return SceneIndex(
        arm_qpos=np.array([model.jnt_qposadr[j] for j in arm]),
        arm_dof=np.array([model.jnt_dofadr[j] for j in arm]),
        finger_qpos=np.array([model.jnt_qposadr[j] for j in fing]),
        finger_dof=np.array([model.jnt_dofadr[j] for j in fing]),
        cube_qpos=np.array([model.jnt_qposadr[j] for j in cubes]),
        cube_dof=np.array([model.jnt_dofadr[j] for j in cubes]),
        cube_body=np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"cube{i}") for i in range(n_cubes)]),
        grasp_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "grasp"),
        hand_body=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "hand"),
        pad_geoms=np.array([gid(n) for n in ("pad_l0", "pad_l1", "pad_r0", "pad_r1")]),
        tip_geoms=np.array([gid(n) for n in ("pad_l1", "pad_r1")]),
        table_geom=gid("table"),
        cube_geoms=np.array([gid(f"cube{i}") for i in range(n_cubes)]),
    )
