"""Scripted demonstrator: a jittable phase machine driving the arm by damped-least-squares IK.

Per cube the phases are reach (above the cube), align (descend around it), grasp (close the
jaw), lift, carry (to the goal region / a target slot), then hold (cube-lift) or lower and
release (unload).  The operator commands joint positions: each control step moves a reference
point for the grasp site toward the phase's goal at the operator's speed, and a few DLS
iterations on the *commanded* joints track it (like a teleoperator's joint targets, free of
the arm's tracking lag).

Every step reports a **stage**: the index of the dense subtask being worked on (for unload,
`7 * cubes_done + phase`).  Stages only move forward by one, but can fall back on a retry or a
drop, which is what makes annotations exact (`annotations.stage_annotations`).

Quality knobs, mixed by operator profiles (expert / average / poor): speed, hesitation
pauses, jitter, misgrasp and retry, drop and regrasp, detours, and serious mistakes (the
gripper driven hard into the table, labelled as a mistake segment).  A carried cube that slips
out is a failed attempt: the frames from the slip until the cube is held again are reported
as a mistake segment (the episode then leaves reward-model training, like the table hit),
since no tiling of subtasks can label a regression.

Failure injection for evaluation rollouts, each ending in a state that shows its class:
`hold_outside` (cube-lift: lift the cube part of the way and hold it there, below the goal
region, until the episode ends; unload: place one cube, then carry the next part of the way
and hold it outside the target area: PSE), `stop_after_one` (unload: place one cube, then
idle above it: PSE), `miss_giveup` (close beside the cube, then open and retreat upward: FE,
never grasped) and `push_away` (shove the cube off, then retreat: FE).  While retreating the
demonstrator reports the reach stage (the approach is undone); after a last release it
reports the next cube's reach (the release is done).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sarm_jax.envs import ik, scene

# Phases within one cube.
REACH, ALIGN, GRASP, LIFT, CARRY, HOLD = 0, 1, 2, 3, 4, 5  # cube-lift ends in HOLD
LOWER, RELEASE = 5, 6  # unload: after CARRY
PUSH, IDLE, RETREAT = 10, 11, 12  # failure modes (not stages)
RETREAT_Z = 0.22  # height of the grasp point above the table after giving up (above the reach height)
UNLOAD_PHASES = 7

FAILURES = ("none", "hold_outside", "miss_giveup", "push_away", "stop_after_one")
HOLD_FRACTION = (0.15, 0.45)  # unload hold_outside: how far along the carry the next cube is held
# cube-lift hold_outside: grasp-point height (m) at which the lift stops.  Low in the lift, so
# the held state looks like an early lift (sparse progress ~0.6) to any frame-wise model: held
# mid-carry it looked like progress ~0.8, which the paper's SE rule (final > 0.8) cannot tell
# from success.  The cube centre stays above the `LIFT_CLEARANCE` of the ground truth.
HOLD_HEIGHT = (0.075, 0.11)


@dataclasses.dataclass(frozen=True)
class Profile:
    """One operator's habits. Probabilities are per attempt unless said otherwise."""

    speed: float  # m/s of the reference point in free motion
    speed_spread: float  # per-episode multiplicative spread (uniform +-)
    pause_prob: float  # per step: start a hesitation pause
    pause_steps: tuple[int, int]  # pause length range (control steps)
    jitter: float  # std (m) of the operator's tremor on the IK target
    misgrasp: float  # grasp attempt placed beside the cube (closes on air, retries)
    drop: float  # per carry: the cube slips out (then regrasp)
    detour: float  # per free motion: go via a random waypoint
    mistake: float  # per episode: drive the gripper hard into the table


PROFILES = {
    "expert": Profile(0.32, 0.1, 0.0, (0, 0), 0.0003, 0.0, 0.0, 0.0, 0.0),
    "average": Profile(0.22, 0.2, 0.006, (6, 18), 0.0015, 0.15, 0.08, 0.25, 0.05),
    "poor": Profile(0.15, 0.25, 0.015, (10, 30), 0.003, 0.3, 0.2, 0.5, 0.2),
    # Mixed sets in which duration does not tell good data from bad (RA-BC): a hesitant expert
    # moves and grasps like the expert but stops for long pauses (slow episodes of good
    # chunks; pauses stay short enough that an alignment never stalls into a retry), a careless
    # one rushes (faster than the expert, so an episode with a misgrasp or a drop still takes
    # about an expert's time) and misgrasps, drops and detours (fast episodes with failed
    # attempts).
    "hesitant": Profile(0.32, 0.1, 0.045, (25, 75), 0.0003, 0.0, 0.0, 0.0, 0.0),
    "careless": Profile(0.45, 0.15, 0.0, (0, 0), 0.001, 0.3, 0.2, 0.4, 0.1),
}


@struct.dataclass
class Knobs:
    """Per-episode draws from a profile (plus the injected failure), as arrays for vmap."""

    speed: jax.Array
    pause_prob: jax.Array
    pause_lo: jax.Array
    pause_hi: jax.Array
    jitter: jax.Array
    misgrasp: jax.Array
    drop: jax.Array
    detour: jax.Array
    mistake_at_attempt: jax.Array  # int: the align attempt that hits the table (-1: never)
    failure: jax.Array  # int index into FAILURES


def sample_knobs(rng, profile: str | Profile, failure: str = "none") -> Knobs:
    if isinstance(profile, str):
        if profile not in PROFILES:
            raise ValueError(f"unknown operator profile {profile!r}; expected one of {sorted(PROFILES)}")
        profile = PROFILES[profile]
    if failure not in FAILURES:
        raise ValueError(f"unknown failure mode {failure!r}; expected one of {FAILURES}")
    k1, k2 = jax.random.split(rng)
    speed = profile.speed * (1 + profile.speed_spread * jax.random.uniform(k1, (), minval=-1, maxval=1))
    mistake = jax.random.uniform(k2, ()) < profile.mistake
    return Knobs(
        speed=speed,
        pause_prob=jnp.float32(profile.pause_prob),
        pause_lo=jnp.int32(profile.pause_steps[0]),
        pause_hi=jnp.int32(max(profile.pause_steps[1], profile.pause_steps[0] + 1)),
        jitter=jnp.float32(profile.jitter),
        misgrasp=jnp.float32(profile.misgrasp),
        drop=jnp.float32(profile.drop),
        detour=jnp.float32(profile.detour),
        mistake_at_attempt=jnp.where(mistake, 0, -1).astype(jnp.int32),
        failure=jnp.int32(FAILURES.index(failure)),
    )


@struct.dataclass
class DemoState:
    rng: jax.Array
    knobs: Knobs
    phase: jax.Array  # int32
    phase_steps: jax.Array  # steps spent in the current phase
    done_cubes: jax.Array  # cubes placed so far (unload)
    handled: jax.Array  # [n_cubes] bool: cubes this operator has placed (unload)
    cube: jax.Array  # index of the cube being handled
    p_ref: jax.Array  # [3] reference for the grasp site
    yaw_ref: jax.Array
    q_cmd: jax.Array  # [6] commanded arm joints
    grip: jax.Array  # commanded opening
    noise: jax.Array  # [3] tremor (OU process)
    pause_left: jax.Array
    via: jax.Array  # [3] detour waypoint
    via_active: jax.Array
    offset: jax.Array  # [2] misgrasp offset of the current attempt
    align_attempts: jax.Array
    mistake_active: jax.Array
    drop_in: jax.Array  # steps until a planned slip (-1: none)
    lost_steps: jax.Array  # consecutive steps the carried cube was not held
    failed: jax.Array  # an injected failure has happened: hover from now on
    stage: jax.Array  # dense subtask index (for annotations)
    hold_at: jax.Array  # [3] hold_outside: where the carried cube is held
    regrasping: jax.Array  # a carried cube slipped out and is not held again yet (mistake)


class _Now(NamedTuple):
    """What a step of the demonstrator reads off its state and the observation."""

    phase: jax.Array
    steps: jax.Array  # steps spent in the phase, this one included
    ee: jax.Array  # [3] the grasp site
    cube: jax.Array  # [3] the cube being handled
    held: jax.Array
    fail_hold: jax.Array  # the injected failure is hold_outside (unload: and a cube is placed)
    fail_miss: jax.Array
    fail_push: jax.Array
    fail_stop: jax.Array


class Demonstrator:
    """`init(rng, obs, knobs) -> DemoState`, `act(ds, obs) -> (ds, action, stage, mistake)`.

    Both are pure and jittable, per world; vmap them for a batch.  Works on observations only
    (the task's privileged cube state included), so it drives the MJX env and the host backend
    alike.
    """

    def __init__(self, env):
        self.env = env
        self.chain = env.chain
        self.unload = env.n_cubes > 1 or getattr(env, "is_unload", False)
        self.n_cubes = env.n_cubes
        self.hover_z = 0.10  # pre-grasp height of the grasp point above the cube centre
        self.lift_z = float(scene.GOAL_CENTER[2]) if not self.unload else 0.15

    @property
    def num_stages(self) -> int:
        return self.n_cubes * UNLOAD_PHASES if self.unload else HOLD + 1

    # ---- helpers -------------------------------------------------------------------------
    def _cube_yaw(self, quat):
        w, x, y, z = quat
        # The cube's x axis projected on the table; a cube repeats every pi/2.
        r00 = 1 - 2 * (y * y + z * z)
        r10 = 2 * (x * y + w * z)
        return jnp.arctan2(r10, r00)

    def _grasp_yaw(self, quat):
        # Close the fingers on a pair of faces, choosing the pair nearest the home yaw (pi/2)
        # so the hand roll stays well inside its range.
        d = self._cube_yaw(quat) - np.pi / 2
        d = jnp.mod(d + np.pi / 4, np.pi / 2) - np.pi / 4
        return np.pi / 2 + d

    def _carry_goal(self, env_obs, ds):
        if not self.unload:
            return jnp.asarray(scene.GOAL_CENTER, jnp.float32)
        slot = self.env.target_slots[jnp.minimum(ds.done_cubes, self.n_cubes - 1)]
        return jnp.concatenate([slot, jnp.array([self.lift_z], jnp.float32)])

    def init(self, rng, obs, knobs: Knobs) -> DemoState:
        q = obs["joint_pos"][:6]
        zero3 = jnp.zeros(3, jnp.float32)
        rng, k = jax.random.split(rng)
        ds = DemoState(
            rng=rng, knobs=knobs, phase=jnp.int32(REACH), phase_steps=jnp.int32(0),
            done_cubes=jnp.int32(0), handled=jnp.zeros(self.n_cubes, bool), cube=jnp.int32(0), p_ref=obs["grasp_pos"],
            yaw_ref=ik.tool_yaw(obs["grasp_rot"]), q_cmd=q, grip=jnp.float32(scene.MAX_OPENING),
            noise=zero3, pause_left=jnp.int32(0), via=zero3, via_active=jnp.bool_(False),
            offset=jnp.zeros(2, jnp.float32), align_attempts=jnp.int32(0),
            mistake_active=jnp.bool_(False), drop_in=jnp.int32(-1), lost_steps=jnp.int32(0),
            failed=jnp.bool_(False), stage=jnp.int32(0), hold_at=zero3, regrasping=jnp.bool_(False),
        )
        ds = ds.replace(cube=self._next_cube(obs, ds))
        return self._enter_free_motion(ds, k, obs, self._reach_goal(obs, ds))

    def _next_cube(self, obs, ds):
        if not self.unload:
            return jnp.int32(0)
        # Any order: the nearest cube that is not placed yet.
        d = jnp.linalg.norm(obs["cube_pos"][:, :2] - obs["grasp_pos"][:2], axis=-1)
        d = jnp.where(ds.handled, jnp.inf, d)
        return jnp.argmin(d).astype(jnp.int32)

    def _reach_goal(self, obs, ds):
        c = obs["cube_pos"][ds.cube]
        return jnp.array([c[0], c[1], c[2] + self.hover_z])

    def _enter_free_motion(self, ds, rng, obs, goal):
        """A reach or carry starts: maybe plan a detour via a random waypoint."""
        k1, k2 = jax.random.split(rng)
        use = jax.random.uniform(k1) < ds.knobs.detour
        side = jax.random.uniform(k2, (3,), minval=jnp.array([-0.08, -0.10, 0.04]), maxval=jnp.array([0.08, 0.10, 0.10]))
        mid = 0.5 * (obs["grasp_pos"] + goal)
        via = mid + side
        via = via.at[2].set(jnp.clip(via[2], 0.12, 0.32))
        return ds.replace(via=via, via_active=use)

    # ---- the step ------------------------------------------------------------------------
    def act(self, ds: DemoState, obs) -> tuple[DemoState, jax.Array, jax.Array, jax.Array]:
        kn = ds.knobs
        rng, k_pause, k_plen, k_noise, k_mis, k_off, k_drop, k_dropt, k_via = jax.random.split(ds.rng, 9)
        now = self._now(ds, obs)
        goal, true_carry_goal = self._goal(ds, obs, now)
        p_ref, paused, ref_at_goal, via_active, err = self._move_reference(ds, now, goal)
        yaw_ref = self._yaw_ref(ds, obs, now.phase)
        grip, carrying = self._jaw(ds, now.phase)
        new_phase, new_steps, released, lost_steps, dropped = self._transitions(
            ds, obs, now, ref_at_goal, err, carrying)
        entering = new_steps == 0
        kn, attempts, offset, mistake_active, drop_in, hold_at, regrasping = self._attempt_events(
            ds, now, (k_mis, k_off, k_drop, k_dropt, k_via), new_phase, entering, yaw_ref, carrying, dropped,
            true_carry_goal)
        done_cubes, cube_next, handled, new_phase, new_steps, entering = self._after_release(
            ds, obs, now, released, new_phase, new_steps, entering)
        new_ds = ds.replace(cube=cube_next, done_cubes=done_cubes, handled=handled)
        free = entering & ((new_phase == REACH) | (new_phase == CARRY))
        planned = self._enter_free_motion(new_ds, k_via, obs, jnp.where(new_phase == CARRY, true_carry_goal, self._reach_goal(obs, new_ds)))
        via = jnp.where(free, planned.via, ds.via)
        via_active = jnp.where(free, planned.via_active, via_active)
        pause_left, noise = _pause_and_tremor(ds, kn, paused, now.phase, k_pause, k_plen, k_noise)

        # --- IK on the commanded joints
        target = p_ref + noise
        rot = ik.top_down_rotation(yaw_ref)
        q = ik.dls_step(self.chain, ds.q_cmd, target, rot)
        q = ik.dls_step(self.chain, q, target, rot)
        action = jnp.concatenate([q, grip[None]]).astype(jnp.float32)

        stage = self._stage(ds, new_phase, done_cubes, released)
        failed = ds.failed | (new_phase == IDLE)
        out = ds.replace(
            rng=rng, knobs=kn, phase=new_phase, phase_steps=new_steps, done_cubes=done_cubes, handled=handled, cube=cube_next,
            p_ref=p_ref, yaw_ref=yaw_ref, q_cmd=q, grip=grip, noise=noise, pause_left=pause_left,
            via=via, via_active=via_active, offset=offset, align_attempts=attempts,
            mistake_active=mistake_active, drop_in=drop_in, lost_steps=lost_steps, failed=failed, stage=stage,
            hold_at=hold_at, regrasping=regrasping,
        )
        # The frame this action is taken at belongs to the phase the action serves.
        return out, action, stage, mistake_active | regrasping

    def _now(self, ds: DemoState, obs) -> _Now:
        failure = ds.knobs.failure
        phase, steps = ds.phase, ds.phase_steps + 1
        ee = obs["grasp_pos"]
        cube = obs["cube_pos"][ds.cube]
        held = obs["grasped"][ds.cube]
        fail_hold = failure == FAILURES.index("hold_outside")
        if self.unload:  # after one cube is placed: a first cube held up is too little progress to see
            fail_hold = fail_hold & (ds.done_cubes >= 1)
        fail_miss = failure == FAILURES.index("miss_giveup")
        fail_push = failure == FAILURES.index("push_away")
        fail_stop = failure == FAILURES.index("stop_after_one")
        return _Now(phase, steps, ee, cube, held, fail_hold, fail_miss, fail_push, fail_stop)

    def _goal(self, ds: DemoState, obs, now: _Now) -> tuple[jax.Array, jax.Array]:
        """(where the reference point heads in this phase, the true carry goal)."""
        cube, fail_hold = now.cube, now.fail_hold
        reach_goal = self._reach_goal(obs, ds)
        align_goal = jnp.array([cube[0] + ds.offset[0], cube[1] + ds.offset[1], cube[2]])
        # Serious mistake: drive the jaw fast into the table beside the cube.
        hit_goal = jnp.array([cube[0] + 0.07, cube[1], -0.03])
        true_carry_goal = self._carry_goal(obs, ds)
        carry_goal = jnp.where(fail_hold, ds.hold_at, true_carry_goal)
        lift_goal = jnp.array([ds.p_ref[0], ds.p_ref[1], self.lift_z])
        lower_goal = carry_goal.at[2].set(scene.CUBE_HALF + 0.004)
        release_goal = carry_goal.at[2].set(scene.CUBE_HALF + 0.09)
        push_low = jnp.array([cube[0], cube[1] + 0.07, 0.035])
        push_high = push_low.at[2].set(0.10)
        push_goal = push_low + jnp.array([0.0, -0.25, 0.0])
        goals = {
            REACH: reach_goal, ALIGN: jnp.where(ds.mistake_active, hit_goal, align_goal), GRASP: ds.p_ref,
            LIFT: lift_goal if self.unload else jnp.where(fail_hold, ds.hold_at, lift_goal), CARRY: carry_goal,
        }
        if self.unload:
            goals.update({LOWER: lower_goal, RELEASE: jnp.where(ds.phase_steps > 12, release_goal, ds.p_ref)})
        else:
            goals[HOLD] = carry_goal
        goals[PUSH] = jnp.where(ds.phase_steps < 15, push_high, jnp.where(ds.phase_steps < 35, push_low, push_goal))
        goals[IDLE] = ds.p_ref
        # above the cube wherever it is now (a push may have driven the reference out of reach)
        goals[RETREAT] = jnp.array([cube[0], cube[1], RETREAT_Z])
        goal = ds.p_ref
        for ph, g in goals.items():
            goal = jnp.where(now.phase == ph, g, goal)
        return jnp.where(ds.via_active, ds.via, goal), true_carry_goal

    def _move_reference(self, ds: DemoState, now: _Now, goal):
        """Moves the reference toward the goal at the operator's speed (paused: stays); returns
        (p_ref, paused, ref_at_goal, via_active, err: the grasp site's distance to the goal)."""
        phase = now.phase
        speed = ds.knobs.speed * jnp.where((phase == ALIGN) | (phase == LOWER if self.unload else False), 0.45, 1.0)
        speed = jnp.where(ds.mistake_active, 0.6, speed)
        speed = jnp.where(phase == PUSH, 0.25, speed)
        step_len = speed / scene.CONTROL_HZ
        delta = goal - ds.p_ref
        dist = jnp.linalg.norm(delta)
        paused = ds.pause_left > 0
        move = jnp.where(paused, 0.0, jnp.minimum(1.0, step_len / jnp.maximum(dist, 1e-9)))
        p_ref = ds.p_ref + move * delta
        ref_at_goal = jnp.linalg.norm(goal - p_ref) < 1e-4
        via_active = ds.via_active & ~ref_at_goal
        err = jnp.linalg.norm(goal - now.ee)
        return p_ref, paused, ref_at_goal, via_active, err

    def _yaw_ref(self, ds: DemoState, obs, phase):
        """Faces the cube's sides while getting it; keeps the yaw while carrying."""
        target_yaw = jnp.where(phase <= ALIGN, self._grasp_yaw(obs["cube_quat"][ds.cube]), ds.yaw_ref)
        target_yaw = jnp.where(phase == PUSH, np.pi / 2, target_yaw)
        return ds.yaw_ref + jnp.clip(target_yaw - ds.yaw_ref, -0.06, 0.06)

    def _jaw(self, ds: DemoState, phase):
        """(commanded opening, whether a cube is being carried): opened at once, closed at a
        gentle 0.12 m/s, opened when a planned slip is due."""
        open_w = jnp.float32(scene.MAX_OPENING - 0.003)
        opening = (phase == REACH) | (phase == ALIGN) | (phase == RETREAT) | (phase == RELEASE if self.unload else False)
        grip = jnp.where(opening, open_w, ds.grip)
        closing = (phase == GRASP) | (phase == PUSH)
        grip = jnp.where(closing, jnp.maximum(ds.grip - 0.12 / scene.CONTROL_HZ, 0.0), grip)
        carrying = (phase == LIFT) | (phase == CARRY) | ((phase == LOWER) if self.unload else (phase == HOLD))
        slipping = (ds.drop_in == 0) & carrying
        return jnp.where(slipping, open_w, grip), carrying

    def _transitions(self, ds: DemoState, obs, now: _Now, ref_at_goal, err, carrying):
        """The phase machine's step: (phase, steps in it, released, lost_steps, dropped)."""
        phase, steps, ee, cube, held = now.phase, now.steps, now.ee, now.cube, now.held
        new_phase, new_steps = phase, steps
        reached = ref_at_goal & ~ds.via_active & (err < 0.012)
        # REACH -> ALIGN
        new_phase, new_steps = _go((phase == REACH) & reached & now.fail_push, PUSH, new_phase, new_steps)
        new_phase, new_steps = _go((phase == REACH) & reached & ~now.fail_push, ALIGN, new_phase, new_steps)
        # ALIGN: a table hit recovers back to REACH; a push-away failure starts pushing.
        # the fingertips (2 cm below the grasp point) have struck the table, or time is up
        hit_done = ds.mistake_active & ((ee[2] < 0.021) | (steps > 25))
        new_phase, new_steps = _go((phase == ALIGN) & hit_done, REACH, new_phase, new_steps)
        aligned = (phase == ALIGN) & ~ds.mistake_active & ref_at_goal & (err < 0.006) & (obs["gripper_opening"][0] > 0.06)
        new_phase, new_steps = _go(aligned, GRASP, new_phase, new_steps)
        # The cube moved away (knocked, or squeezed out), or alignment stalls: reach again.
        astray = (jnp.linalg.norm(cube[:2] + ds.offset - ee[:2]) > 0.04) & (ee[2] < cube[2] + 0.05)
        stalled = steps > 150
        new_phase, new_steps = _go((phase == ALIGN) & ~ds.mistake_active & (astray | stalled), REACH, new_phase, new_steps)
        # GRASP: held -> LIFT; closed on air -> retry (or give up)
        settled = steps >= 16
        new_phase, new_steps = _go((phase == GRASP) & settled & held, LIFT, new_phase, new_steps)
        missed = (phase == GRASP) & (steps >= 28) & ~held
        new_phase, new_steps = _go(missed & now.fail_miss, RETREAT, new_phase, new_steps)
        new_phase, new_steps = _go(missed & ~now.fail_miss, ALIGN, new_phase, new_steps)
        # LIFT -> CARRY
        lifted = (jnp.abs(ee[2] - self.lift_z) < 0.02) & ref_at_goal
        if not self.unload:
            lifted = lifted | obs["in_goal"]  # a regrasp next to the goal lifts straight into it
        new_phase, new_steps = _go((phase == LIFT) & lifted, CARRY, new_phase, new_steps)
        if self.unload:
            new_phase, new_steps = _go((phase == CARRY) & reached, LOWER, new_phase, new_steps)
            new_phase, new_steps = _go((phase == LOWER) & ref_at_goal & (err < 0.008), RELEASE, new_phase, new_steps)
            released = (phase == RELEASE) & (ds.phase_steps > 12) & ref_at_goal & (err < 0.015)
        else:
            # Hold from the moment the cube is inside the goal region (when the task's success
            # counter starts), so the hold subtask is exactly the frames success waits for.
            new_phase, new_steps = _go((phase == CARRY) & obs["in_goal"] & ~now.fail_hold, HOLD, new_phase, new_steps)
            released = jnp.bool_(False)
        # hold_outside: at the hold point the operator stops, the cube still in the closed jaw.
        hold_phase = CARRY if self.unload else LIFT
        new_phase, new_steps = _go((phase == hold_phase) & now.fail_hold & reached, IDLE, new_phase, new_steps)
        # Lost the cube while carrying it: regrasp (the failed attempt is a mistake segment, below).
        lost_steps = jnp.where(carrying & ~held, ds.lost_steps + 1, 0)
        dropped = carrying & (lost_steps >= 4)
        new_phase, new_steps = _go(dropped, REACH, new_phase, new_steps)
        new_phase, new_steps = _go((phase == PUSH) & (steps > 35) & ref_at_goal, RETREAT, new_phase, new_steps)
        new_phase, new_steps = _go((phase == RETREAT) & ((ref_at_goal & (err < 0.02)) | (steps > 90)), IDLE, new_phase, new_steps)
        return new_phase, new_steps, released, lost_steps, dropped

    def _attempt_events(self, ds: DemoState, now: _Now, keys, new_phase, entering, yaw_ref, carrying, dropped,
                        true_carry_goal):
        """The per-attempt random events drawn on entering a phase (misgrasp offset, table hit,
        planned slip, hold point): (knobs, align attempts, offset, mistake_active, drop_in,
        hold_at, regrasping)."""
        k_mis, k_off, k_drop, k_dropt, k_via = keys
        kn, phase, ee = ds.knobs, now.phase, now.ee
        to_align = entering & (new_phase == ALIGN)
        attempts = ds.align_attempts + to_align.astype(jnp.int32)
        misgrasp = to_align & ((jax.random.uniform(k_mis) < kn.misgrasp) | now.fail_miss) & (phase != GRASP)
        # Beside the cube, along the axis the fingers do not close on, so they meet air.
        side = jnp.where(jax.random.uniform(k_off) < 0.5, -1.0, 1.0)
        yaw_c = yaw_ref + np.pi / 2
        off = jnp.where(misgrasp, side * 0.045 * jnp.array([jnp.cos(yaw_c), jnp.sin(yaw_c)]), 0.0)
        offset = jnp.where(to_align, off, ds.offset)
        mistake_active = ds.mistake_active | (to_align & (attempts - 1 == kn.mistake_at_attempt))
        # the mistake segment lasts until the re-reach has finished
        mistake_active = jnp.where((phase == REACH) & (new_phase == ALIGN) & ds.mistake_active, False, mistake_active)
        kn = kn.replace(mistake_at_attempt=jnp.where(to_align & (attempts - 1 == kn.mistake_at_attempt), -2, kn.mistake_at_attempt))
        to_carry = entering & (new_phase == CARRY)
        plan_drop = to_carry & (jax.random.uniform(k_drop) < kn.drop)
        drop_in = jnp.where(plan_drop, jax.random.randint(k_dropt, (), 4, 14), jnp.where(ds.drop_in >= 0, ds.drop_in - carrying, -1))
        # hold_outside: a point part of the way to the goal, kept clear of the goal/target area
        # (whose near edge is at y_edge) so the held cube never counts as in it.
        frac = jax.random.uniform(jax.random.fold_in(k_via, 1), (), minval=HOLD_FRACTION[0], maxval=HOLD_FRACTION[1])
        hold_pt = ee + frac * (true_carry_goal - ee)
        y_edge = (scene.TARGET_CENTER[1] - scene.AREA_HALF[1]) if self.unload else (scene.GOAL_CENTER[1] - scene.GOAL_HALF[1])
        hold_pt = hold_pt.at[1].set(jnp.minimum(hold_pt[1], y_edge - 0.04)).at[2].set(true_carry_goal[2])
        if self.unload:
            hold_at = jnp.where(to_carry & now.fail_hold, hold_pt, ds.hold_at)
        else:
            h = jax.random.uniform(jax.random.fold_in(k_via, 2), (), minval=HOLD_HEIGHT[0], maxval=HOLD_HEIGHT[1])
            to_lift = entering & (new_phase == LIFT)
            hold_at = jnp.where(to_lift & now.fail_hold, ds.p_ref.at[2].set(h), ds.hold_at)
        # A slip is a failed attempt: a mistake segment from its detection until the cube is held again.
        regrasping = (ds.regrasping | dropped) & ~(entering & (new_phase == LIFT))
        drop_in = jnp.where(entering & (new_phase == REACH), -1, drop_in)
        return kn, attempts, offset, mistake_active, drop_in, hold_at, regrasping

    def _after_release(self, ds: DemoState, obs, now: _Now, released, new_phase, new_steps, entering):
        """Unload: a released cube is placed; the operator picks the next one, or stops.  Returns
        (done_cubes, cube, handled, phase, steps in it, entering a phase)."""
        if not self.unload:
            return ds.done_cubes, ds.cube, ds.handled, new_phase, new_steps, entering
        done_cubes = ds.done_cubes + released.astype(jnp.int32)
        stop_now = released & now.fail_stop
        all_done = done_cubes >= self.n_cubes
        new_phase, new_steps = _go(released & ~all_done & ~stop_now, REACH, new_phase, new_steps)
        new_phase, new_steps = _go(released & (all_done | stop_now), IDLE, new_phase, new_steps)
        handled = ds.handled.at[ds.cube].set(ds.handled[ds.cube] | released)
        nxt = self._next_cube(obs, ds.replace(handled=handled))
        cube_next = jnp.where(released, nxt, ds.cube)
        return done_cubes, cube_next, handled, new_phase, new_steps, new_steps == 0

    def _stage(self, ds: DemoState, new_phase, done_cubes, released):
        """The stage the state shows (failure phases keep the last one)."""
        stage = new_phase + (done_cubes * UNLOAD_PHASES if self.unload else 0)
        stage = jnp.where(new_phase >= PUSH, ds.stage, stage)
        # A retreat undoes the approach (open jaw, high above), and a cube released for the last
        # time has finished its release.
        stage = jnp.where(new_phase == RETREAT, done_cubes * (UNLOAD_PHASES if self.unload else 0) + REACH, stage)
        if self.unload:
            stage = jnp.where(released & (new_phase == IDLE), done_cubes * UNLOAD_PHASES + REACH, stage)
        return jnp.minimum(stage, self.num_stages - 1)


def _go(cond, to, phase, steps):
    """A phase transition where `cond` holds: (phase `to`, 0 steps in it)."""
    return jnp.where(cond, to, phase), jnp.where(cond, 0, steps)


def _pause_and_tremor(ds: DemoState, kn: Knobs, paused, phase, k_pause, k_plen, k_noise):
    """(hesitation steps left, the operator's tremor on the IK target: an OU process)."""
    start_pause = ~paused & (jax.random.uniform(k_pause) < kn.pause_prob) & (phase != GRASP)
    pause_len = jax.random.randint(k_plen, (), kn.pause_lo, kn.pause_hi)
    pause_left = jnp.where(start_pause, pause_len, jnp.maximum(ds.pause_left - 1, 0))
    noise = 0.8 * ds.noise + 0.6 * kn.jitter * jax.random.normal(k_noise, (3,))
    return pause_left, noise
