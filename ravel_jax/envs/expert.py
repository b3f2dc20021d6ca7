"""Scripted expert: a jittable state machine that intercepts, grasps and picks or places objects.

Causal by design: it sees only the current observation and keeps its own memory of past ones.
Object velocity is an exponential moving average of finite differences of observed positions
(no simulator velocity, no future state). The interception point is the smallest lead time
tau in {0, dt, ..., 50 dt} with  |p_hat(tau) - e|_xy / v_plan + T_SETTLE <= tau  (else the tau
that comes closest), as in reference/dom-rtc-eval.md C.10. p_hat is the constant-velocity path
folded at the virtual rim, where table objects reflect, and a tau whose grasp window
[tau, tau + T_GRASP] holds a reflection is skipped (see `_intercept`). T_SETTLE equals the
DESCEND lead time, so while it tracks a moving object the hand settles above the lead point
p + v LEAD_TIME and matches the object's velocity (HOVER ends there) instead of running ahead.

Phases: HOVER (above the intercept point, open) -> DESCEND (track the lead point down) ->
CLOSE (6 ticks) -> LIFT (verify the object rose with the hand, else RESET) -> CARRY (pick:
to the retract pose; place: above the release point) -> LOWER -> RELEASE -> RISE -> next
target or FINISH. RESET opens, rises and returns to HOVER (automatic retry after a miss).
Grasp yaw: boxes square to their faces, capsules across their long axis. To pick a ball the
fingers close along its estimated heading, so finger friction stops its rolling (the contacts
cannot brake a spin about their own normal: a ball closed on across its heading goes on
spinning between the fingers and was often flung out during the long carry to the retract
pose). To place one they close across the heading, which measured better on the short carry
to the bin (catch_place 0.90 against 0.82, sequential_place 0.75 against 0.65, 100 test seeds,
measured before the env's spin damping was fixed; with it, across the heading gives 1.00 and
0.98, benchmarks/RESULTS.md).
Placing: an object set down on the table keeps being driven along its heading, so the release
point is offset from the bin centre along the heading last seen before the grasp (push_dir),
WALL_GAP short of the downstream wall: the object comes to rest against that wall at once
instead of rolling across the bin. The release height (rim + RELEASE_HEIGHT) is above the
hand clearance the place success test asks for, so success can start counting on release.

Diversity: the planning speed v_plan ~ U(0.6, 0.9) m/s per episode, and in 30% of episodes
Gaussian execution noise (sigma 1 cm on x, y, z) is added to the executed target while the
clean target is returned as the label (DART-style).

Inputs: the env observation dict (see env.py) and the env's `target` slot (privileged: the
expert is told which object the instruction names). Actions are env actions [5].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ravel_jax.envs.motion import RIM_X, RIM_Y
from ravel_jax.envs.scene import (
    BIN_CENTER, BIN_INNER_HALF, BIN_WALL_HEIGHT, CONTROL_DT, RETRACT_POS,
)

HOVER, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE, RISE, RESET, FINISH = range(10)
PHASES = ("hover", "descend", "close", "lift", "carry", "lower", "release", "rise", "reset",
          "finish")
N_LEAD = 51
T_SETTLE = 0.08
T_GRASP = 0.5
HOVER_HEIGHT = 0.09
EMA = 0.6
LEAD_TIME = 0.08
NOISE_PROB = 0.3
NOISE_SIGMA = 0.01
RELEASE_HEIGHT = 0.055
WALL_GAP = 0.01
MOVING_SPEED = 0.03


@struct.dataclass
class ExpertState:
    """Expert memory. prev_pos/vel: [O, 3]; handled: [O] bool (placed already).

    push_dir [2]: unit heading of the current object, last estimated while approaching it
    (HOVER or DESCEND) with speed above MOVING_SPEED; zero until then.
    """

    phase: jax.Array
    timer: jax.Array
    prev_pos: jax.Array
    vel: jax.Array
    seen: jax.Array
    resets: jax.Array
    current: jax.Array
    handled: jax.Array
    push_dir: jax.Array
    v_plan: jax.Array
    noisy: jax.Array
    rng: jax.Array


class Expert:
    """The scripted expert for one env (reads its task: goal, shapes, rest heights)."""

    def __init__(self, env):
        self.env = env
        task = env.task
        self.goal = task.goal
        self.all_targets = task.all_targets
        self.rest_z = np.asarray(env.rest_z, np.float32)
        shapes = [o.shape for o in task.scene.objects]
        self.yaw_symmetry = np.asarray([np.pi / 2 if s == "box" else np.pi for s in shapes],
                                       np.float32)
        ball_offset = np.pi / 2 if self.goal == "place" else 0.0
        offsets = {"box": 0.0, "capsule": np.pi / 2, "sphere": ball_offset}
        self.yaw_offset = np.asarray([offsets[s] for s in shapes], np.float32)
        self.follows_velocity = np.asarray([s == "sphere" for s in shapes])

    def init(self, rng: jax.Array, obs: dict, target: jax.Array) -> ExpertState:
        """Expert memory at the first observation of an episode."""
        k_plan, k_noise, rng = jax.random.split(rng, 3)
        pos = obs["privileged/object_pos"]
        n = pos.shape[0]
        return ExpertState(
            phase=jnp.int32(HOVER),
            timer=jnp.int32(0),
            prev_pos=pos,
            vel=jnp.zeros_like(pos),
            seen=jnp.bool_(False),
            resets=jnp.int32(0),
            current=jnp.asarray(target, jnp.int32),
            handled=jnp.zeros(n, bool),
            push_dir=jnp.zeros(2),
            v_plan=jax.random.uniform(k_plan, (), minval=0.6, maxval=0.9),
            noisy=jax.random.bernoulli(k_noise, NOISE_PROB),
            rng=rng,
        )

    def _intercept(self, p, v, e, v_plan):
        """Intercept point xy [2] from object p, v [2] and gripper e [2] (world frame, m, m/s).

        The constant-velocity path is folded at the virtual rim (objects on the table reflect
        there), and a lead time tau is usable ("safe") only if no reflection falls inside the
        grasp window [tau, tau + T_GRASP]: an object touched by the hand is not driven, so one
        grasped while reflecting rolls on towards the table edge. Choice: the smallest feasible
        safe tau, else the safe tau that comes closest, else the tau that comes closest.
        """
        rim = jnp.array([RIM_X, RIM_Y])
        tau = jnp.arange(N_LEAD, dtype=jnp.float32) * CONTROL_DT

        def unfolded(t):
            return p[None] + v[None] * t[:, None]

        def fold(u):
            return jnp.where(jnp.abs(u) > rim, jnp.sign(u) * (2 * rim - jnp.abs(u)), u)

        pred = jnp.clip(fold(unfolded(tau)), -rim, rim)
        crossed = jnp.abs(unfolded(tau)) > rim
        safe = jnp.all(crossed == (jnp.abs(unfolded(tau + T_GRASP)) > rim), axis=-1)
        t_req = jnp.linalg.norm(pred - e[None], axis=-1) / v_plan + T_SETTLE
        feasible = (t_req <= tau) & safe
        slack = jnp.where(safe, t_req - tau, jnp.inf)
        j = jnp.where(jnp.any(feasible), jnp.argmax(feasible),
                      jnp.where(jnp.any(safe), jnp.argmin(slack), jnp.argmin(t_req - tau)))
        return pred[j]

    def _grasp_yaw(self, c, obj_yaw, v, gripper_yaw):
        """Gripper yaw [] for object slot c: obj_yaw [O], velocity v [3], current yaw [] (rad).

        The nearest yaw, modulo the grasp's symmetry, to the object's yaw (a ball: its heading)
        plus the shape's offset; a still ball keeps the current yaw.
        """
        heading = jnp.arctan2(v[1], v[0])
        moving = jnp.linalg.norm(v) > MOVING_SPEED
        base = jnp.where(jnp.asarray(self.follows_velocity)[c],
                         jnp.where(moving, heading, gripper_yaw - jnp.asarray(self.yaw_offset)[c]),
                         obj_yaw[c])
        want = base + jnp.asarray(self.yaw_offset)[c]
        sym = jnp.asarray(self.yaw_symmetry)[c]
        return gripper_yaw + jnp.mod(want - gripper_yaw + sym / 2, sym) - sym / 2

    def act(self, state: ExpertState, obs: dict):
        """One tick: returns (label action [5], executed action [5], new ExpertState)."""
        pos = obs["privileged/object_pos"]
        g = obs["state"]
        grip_xyz, grip_yaw = g[:3], g[3]
        vel = jnp.where(state.seen, EMA * (pos - state.prev_pos) / CONTROL_DT
                        + (1 - EMA) * state.vel, 0.0)
        c = state.current
        p, v = pos[c], vel[c]
        rest = jnp.asarray(self.rest_z)[c]
        grasp_z = jnp.maximum(rest, 0.026)
        lift_ok = (p[2] - rest > 0.035) & (jnp.linalg.norm(p - grip_xyz) < 0.05)
        held = jnp.linalg.norm(p - grip_xyz) < 0.06
        intercept = self._intercept(p[:2], v[:2], grip_xyz[:2], state.v_plan)
        lead = p[:2] + v[:2] * LEAD_TIME
        xy_err = jnp.linalg.norm(grip_xyz[:2] - lead)
        centre_err = jnp.linalg.norm(grip_xyz[:2] - p[:2])
        yaw = self._grasp_yaw(c, obs["privileged/object_yaw"], v, grip_yaw)
        approaching = (state.phase == HOVER) | (state.phase == DESCEND)
        speed_now = jnp.linalg.norm(v[:2])
        push_dir = jnp.where(approaching & (speed_now > MOVING_SPEED),
                             v[:2] / jnp.maximum(speed_now, 1e-6), state.push_dir)
        reach = BIN_INNER_HALF - rest - WALL_GAP
        place_xy = jnp.asarray(BIN_CENTER) + jnp.clip(push_dir * reach, -reach, reach)
        bin_xy = jnp.asarray(BIN_CENTER)
        retract = jnp.asarray(RETRACT_POS)
        timer = state.timer + 1
        phase = state.phase

        def go(xy, z, grip, yaw_=grip_yaw):
            return jnp.concatenate([xy, jnp.stack([z, yaw_, grip])])

        open_, closed = 1.0, -1.0
        targets = [
            go(intercept, rest + HOVER_HEIGHT, open_, yaw),  # HOVER
            go(lead, grasp_z, open_, yaw),  # DESCEND
            go(p[:2] + v[:2] * 0.08, grasp_z, closed),  # CLOSE
            go(grip_xyz[:2], 0.2, closed),  # LIFT
            jnp.where(self.goal == "pick", go(retract[:2], retract[2], closed),
                      go(place_xy, BIN_WALL_HEIGHT + 0.1, closed)),  # CARRY
            go(place_xy, BIN_WALL_HEIGHT + RELEASE_HEIGHT, closed),  # LOWER
            go(place_xy, BIN_WALL_HEIGHT + RELEASE_HEIGHT, open_),  # RELEASE
            go(bin_xy, BIN_WALL_HEIGHT + 0.15, open_),  # RISE
            go(grip_xyz[:2], rest + HOVER_HEIGHT + 0.03, open_),  # RESET
            go(bin_xy, BIN_WALL_HEIGHT + 0.15, open_),  # FINISH
        ]
        action = jnp.stack(targets)[phase]

        at_z = jnp.abs(grip_xyz[2] - grasp_z) < 0.012
        remaining = ~state.handled & ~(jnp.arange(pos.shape[0]) == c)
        speed = jnp.linalg.norm(vel[:, :2], axis=-1)
        next_target = jnp.argmax(jnp.where(remaining, speed + 1.0, 0.0)).astype(jnp.int32)
        bin_err = jnp.linalg.norm(grip_xyz[:2] - place_xy)
        at_release = jnp.abs(grip_xyz[2] - BIN_WALL_HEIGHT - RELEASE_HEIGHT) < 0.01
        hover_ready = (xy_err < 0.025) & (jnp.abs(grip_xyz[2] - rest - HOVER_HEIGHT) < 0.03)
        transitions = [
            (phase == HOVER) & hover_ready, DESCEND,
            (phase == DESCEND) & at_z & (centre_err < 0.012), CLOSE,
            (phase == DESCEND) & (timer > 25), RESET,
            (phase == CLOSE) & (timer >= 6), LIFT,
            (phase == LIFT) & (timer >= 8) & lift_ok, CARRY,
            (phase == LIFT) & (timer >= 8) & ~lift_ok, RESET,
            (phase == CARRY) & ~held, RESET,
            (phase == CARRY) & (self.goal == "place") & (bin_err < 0.015), LOWER,
            (phase == LOWER) & at_release, RELEASE,
            (phase == RELEASE) & (timer >= 6), RISE,
            (phase == RISE) & (timer >= 8) & jnp.any(remaining) & self.all_targets, HOVER,
            (phase == RISE) & (timer >= 8), FINISH,
            (phase == RESET) & (timer >= 6), HOVER,
        ]
        conds = jnp.stack(transitions[0::2])
        dests = jnp.asarray(transitions[1::2], jnp.int32)
        fire = jnp.any(conds)
        new_phase = jnp.where(fire, dests[jnp.argmax(conds)], phase)
        finished_one = (phase == RISE) & (new_phase != RISE)
        handled = state.handled | (finished_one & (jnp.arange(pos.shape[0]) == c))
        current = jnp.where(finished_one & jnp.any(remaining) & self.all_targets, next_target, c)

        rng, k = jax.random.split(state.rng)
        noise = jax.random.normal(k, (3,)) * NOISE_SIGMA * state.noisy
        executed = action.at[:3].add(noise)
        new_state = state.replace(
            phase=new_phase,
            timer=jnp.where(new_phase != phase, 0, timer),
            prev_pos=pos,
            vel=vel,
            seen=jnp.bool_(True),
            resets=state.resets + ((new_phase == RESET) & (phase != RESET)),
            current=current,
            handled=handled,
            push_dir=push_dir,
            rng=rng,
        )
        return action, executed, new_state
