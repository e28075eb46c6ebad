"""A wandering controller that covers the arena, from the IR readings alone.

Pure (no PyBullet): ``Wanderer(seed, robot)(ir, t) -> (left, right)`` wheel speeds in
rad/s. Which sensors look ahead and to each side, and how a reading maps to a
proximity, come from the robot's description (its ``wanderer`` section). Five behaviours, switched by a small state machine:

- cruise: Braitenberg-style avoidance (an obstacle seen on one side slows the
  wheel on the other side, as the Webots Khepera III demo does);
- back off: when something is very close ahead, reverse while turning away,
  then spin a random angle;
- follow: keep a wall at a few centimetres on one side for a random time, so
  edges and corners get seen from close by;
- turn: a spin in place by a random angle at random times (exponential
  intervals), so the path does not settle into a loop;
- escape: when something ahead cuts ``PINNED_CUTS`` turns in a row short at
  their first step (something behind too: backing off moves nothing), or
  ``LOOSE_PINNED_CUTS`` in a row within ``LOOSE_CUT_S`` of their start (the
  front clears for two or three steps of each turn), a spin by a random
  90 to 180 degrees that no reading interrupts. Without it such a robot
  backed off and turned one step for ever (docs/results.md, "The robot gets
  pinned"). A drive that is never pinned draws nothing for it, so it is the
  same as before bit for bit.

All randomness comes from the controller's own seeded generator, drawn only
from its inputs, so a run is reproducible.
"""

from __future__ import annotations

import math

import numpy as np

from irmap.framework.mapping.robot import STEP_S, RobotDescription, shipped_robot
from irmap.sim_pybullet.sensors import IRModel

#: Something this close ahead (proximity; about 3.5 cm for the Khepera III) makes the robot back off.
_BACKOFF = 0.77
#: back-offs in a row that each cut a turn short at its first step: the robot is pinned, and escapes
PINNED_CUTS = 6
#: ... or back-offs in a row that each cut a turn short within LOOSE_CUT_S of its start (a looser pin:
#: the front clears for two or three steps of each turn, then cuts it)
LOOSE_PINNED_CUTS = 12
LOOSE_CUT_S = 0.1


class Wanderer:
    """Callable controller: ``(ir: float[n], t: float) -> (left, right)`` in rad/s."""

    def __init__(self, seed: int, mean_turn_interval_s: float = 6.0, robot: RobotDescription | None = None):
        robot = robot or shipped_robot()
        w = robot.wanderer
        model = IRModel(robot.ir_lookup)
        self._far, self._near = float(model.mean(w.far_m)), float(model.mean(w.near_m))
        self._side_w = np.array(w.side_weights)
        self._front, self._left, self._right = list(w.front), list(w.left), list(w.right)
        #: wheel acceleration limit (rad/s^2): not a Khepera figure, it keeps a reversal from
        #: tipping the robot over its caster (the Khepera's centre of mass is 32 mm high and
        #: only 11 mm ahead of the axle, khepera3.md)
        self.max_wheel_accel = w.max_wheel_accel
        self.vmax = robot.wheels.max_speed
        self.cruise = 0.55 * self.vmax
        self._spin_rate = 2 * 0.5 * self.vmax * robot.wheels.radius / robot.axle_length  # yaw rate of a spin
        self.rng = np.random.default_rng(seed)
        self.mean_turn_interval = mean_turn_interval_s
        self.state, self.until, self.side = "cruise", 0.0, 1.0
        self.next_turn = self._draw_turn_time(0.0)
        self.next_follow = float(self.rng.uniform(2.0, 6.0))
        self.cuts = 0  # back-offs in a row that cut a turn short at its first step
        self.loose_cuts = 0  # back-offs in a row that cut a turn short within LOOSE_CUT_S
        self.turn_started = -math.inf
        self.last_t: float | None = None
        self.cmd = [0.0, 0.0]

    def _proximity(self, ir) -> np.ndarray:
        ir = np.maximum(np.asarray(ir, float), 1.0)
        return np.clip(np.log(ir / self._far) / math.log(self._near / self._far), 0.0, 1.0)

    def _draw_turn_time(self, t: float) -> float:
        return t + float(self.rng.exponential(self.mean_turn_interval)) + 1.0

    def _start_turn(self, t: float, side: float | None = None, state: str = "turn",
                    angles: tuple[float, float] = (0.4, math.pi)) -> None:
        """A spin in place by a random angle in ``angles`` (rad); ``escape`` is one no reading interrupts."""
        self.state, self.turn_started = state, t
        self.side = side if side is not None else float(self.rng.choice([-1.0, 1.0]))
        angle = float(self.rng.uniform(*angles))
        self.until = t + angle / self._spin_rate

    def _wheels(self, a: np.ndarray, t: float) -> tuple[float, float]:
        front = float(a[self._front].max())
        if self.state not in ("back", "escape") and front > _BACKOFF:
            # a turn cut short at its first step: the front did not clear at all since the back-off began
            turned = t - self.turn_started if self.state == "turn" else math.inf
            self.cuts = self.cuts + 1 if turned < 1.5 * STEP_S else 0
            self.loose_cuts = self.loose_cuts + 1 if turned < LOOSE_CUT_S else 0
            if self.cuts >= PINNED_CUTS or self.loose_cuts >= LOOSE_PINNED_CUTS:
                # pinned: backing off moves nothing, so spin clear of it whatever is read
                self.cuts = self.loose_cuts = 0
                self._start_turn(t, state="escape", angles=(0.5 * math.pi, math.pi))
            else:
                self.state = "back"
                # Turn away from the nearer side; a head-on obstacle gets a random side.
                bias = float(a[self._left].sum() - a[self._right].sum())
                self.side = -math.copysign(1.0, bias) if abs(bias) > 0.1 else float(self.rng.choice([-1.0, 1.0]))
                self.until = t + float(self.rng.uniform(0.3, 0.7))
        if self.state != "cruise" and t >= self.until:
            if self.state == "back":
                self._start_turn(t, self.side)
            else:
                self.state = "cruise"
                self.next_turn = self._draw_turn_time(t)
        if self.state == "back":
            v = -0.4 * self.vmax
            u = self.side * 0.25 * self.vmax
            return v - u, v + u
        if self.state in ("turn", "escape"):
            u = self.side * 0.5 * self.vmax
            return -u, u
        if self.state == "follow":
            return self._follow(a)
        # cruise
        if t >= self.next_turn:
            self._start_turn(t)
            return 0.0, 0.0
        (ln, ld, _), (rn, rd, _) = self._left, self._right
        seen_side = max(a[ln] + a[ld], a[rn] + a[rd])
        if t >= self.next_follow and seen_side > 0.3:
            self.state = "follow"
            self.side = 1.0 if a[ln] + a[ld] >= a[rn] + a[rd] else -1.0
            self.until = t + float(self.rng.uniform(3.0, 10.0))
            self.next_follow = self.until + float(self.rng.uniform(3.0, 12.0))
            return self._follow(a)
        # Braitenberg: an obstacle on the left (positive weights) turns the robot right.
        u = -float(self._side_w @ a) * 0.6 * self.vmax
        v = self.cruise * (1.0 - 0.7 * front)
        return v - u, v + u

    def _follow(self, a: np.ndarray) -> tuple[float, float]:
        s = self.side
        near, diag, ahead = a[self._left] if s > 0 else a[self._right]
        front = float(a[self._front].max())
        v = self.cruise * (1.0 - 0.6 * front)
        if near + diag < 0.05:
            u = s * 0.35 * v  # wall lost: curve towards its side to find it again
        else:
            err = near + 0.7 * diag + 1.2 * ahead - 0.55  # about 5 cm from the wall
            u = -s * 0.9 * self.vmax * err
        return v - u, v + u

    def __call__(self, ir, t: float) -> tuple[float, float]:
        dt = STEP_S if self.last_t is None else max(t - self.last_t, 0.0)
        self.last_t = t
        # plain floats: np.clip on two-element arrays was a third of this call's time
        vmax, step = self.vmax, self.max_wheel_accel * dt
        out = []
        for target, cmd in zip(self._wheels(self._proximity(ir), t), self.cmd):
            target = min(max(float(target), -vmax), vmax)
            out.append(cmd + min(max(target - cmd, -step), step))
        self.cmd = out
        return out[0], out[1]
