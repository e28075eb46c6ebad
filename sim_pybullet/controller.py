"""A wandering controller that covers the arena, from the nine IR readings alone.

Pure (no PyBullet): ``Wanderer(seed)(ir, t) -> (left, right)`` wheel speeds in
rad/s. Four behaviours, switched by a small state machine:

- cruise: Braitenberg-style avoidance (an obstacle seen on one side slows the
  wheel on the other side, as the Webots Khepera III demo does);
- back off: when something is very close ahead, reverse while turning away,
  then spin a random angle;
- follow: keep a wall at a few centimetres on one side for a random time, so
  edges and corners get seen from close by;
- turn: a spin in place by a random angle at random times (exponential
  intervals), so the path does not settle into a loop.

All randomness comes from the controller's own seeded generator, drawn only
from its inputs, so a run is reproducible.
"""

from __future__ import annotations

import math

import numpy as np

from irmap.framework.mapping import khepera3 as k3
from irmap.sim_pybullet.sensors import IRModel

_IR = IRModel()
#: Readings mapped to a proximity in [0, 1] on a log scale, which is roughly
#: linear in distance: 0 at 12 cm and beyond, 1 at 2 cm (the table, khepera3.md).
_FAR, _NEAR = float(_IR.mean(0.12)), float(_IR.mean(0.02))
#: Something this close ahead (about 3.5 cm) makes the robot back off.
_BACKOFF = 0.77
#: Wheel acceleration limit (rad/s^2). Not a Khepera figure: it keeps a
#: reversal from tipping the robot over its single front caster (the centre of
#: mass is 32 mm high and only 11 mm ahead of the axle, khepera3.md).
MAX_WHEEL_ACCEL = 60.0
CRUISE = 0.55 * k3.MAX_WHEEL_SPEED
#: Sensor weights of the Braitenberg turn (left side positive): ds1..ds6.
_SIDE_W = np.array([0.0, 0.5, 1.0, 1.6, -1.6, -1.0, -0.5, 0.0, 0.0])
_FRONT = [2, 3, 4, 5]


def proximity(ir: np.ndarray) -> np.ndarray:
    ir = np.maximum(np.asarray(ir, float), 1.0)
    return np.clip(np.log(ir / _FAR) / math.log(_NEAR / _FAR), 0.0, 1.0)


class Wanderer:
    """Callable controller: ``(ir: float[9], t: float) -> (left, right)`` in rad/s."""

    def __init__(self, seed: int, mean_turn_interval_s: float = 6.0):
        self.rng = np.random.default_rng(seed)
        self.mean_turn_interval = mean_turn_interval_s
        self.state, self.until, self.side = "cruise", 0.0, 1.0
        self.next_turn = self._draw_turn_time(0.0)
        self.next_follow = float(self.rng.uniform(2.0, 6.0))
        self.last_t: float | None = None
        self.cmd = [0.0, 0.0]

    def _draw_turn_time(self, t: float) -> float:
        return t + float(self.rng.exponential(self.mean_turn_interval)) + 1.0

    def _start_turn(self, t: float, side: float | None = None) -> None:
        self.state = "turn"
        self.side = side if side is not None else float(self.rng.choice([-1.0, 1.0]))
        angle = float(self.rng.uniform(0.4, math.pi))
        rate = 2 * 0.5 * k3.MAX_WHEEL_SPEED * k3.WHEEL_RADIUS / k3.AXLE_LENGTH  # yaw rate of the spin
        self.until = t + angle / rate

    def _wheels(self, a: np.ndarray, t: float) -> tuple[float, float]:
        front = float(a[_FRONT].max())
        if self.state != "back" and front > _BACKOFF:
            self.state = "back"
            # Turn away from the nearer side; a head-on obstacle gets a random side.
            bias = float(a[[1, 2, 3]].sum() - a[[4, 5, 6]].sum())
            self.side = -math.copysign(1.0, bias) if abs(bias) > 0.1 else float(self.rng.choice([-1.0, 1.0]))
            self.until = t + float(self.rng.uniform(0.3, 0.7))
        if self.state != "cruise" and t >= self.until:
            if self.state == "back":
                self._start_turn(t, self.side)
            else:
                self.state = "cruise"
                self.next_turn = self._draw_turn_time(t)
        if self.state == "back":
            v = -0.4 * k3.MAX_WHEEL_SPEED
            u = self.side * 0.25 * k3.MAX_WHEEL_SPEED
            return v - u, v + u
        if self.state == "turn":
            u = self.side * 0.5 * k3.MAX_WHEEL_SPEED
            return -u, u
        if self.state == "follow":
            return self._follow(a)
        # cruise
        if t >= self.next_turn:
            self._start_turn(t)
            return 0.0, 0.0
        seen_side = max(a[1] + a[2], a[5] + a[6])
        if t >= self.next_follow and seen_side > 0.3:
            self.state = "follow"
            self.side = 1.0 if a[1] + a[2] >= a[5] + a[6] else -1.0
            self.until = t + float(self.rng.uniform(3.0, 10.0))
            self.next_follow = self.until + float(self.rng.uniform(3.0, 12.0))
            return self._follow(a)
        # Braitenberg: an obstacle on the left (positive weights) turns the robot right.
        u = -float(_SIDE_W @ a) * 0.6 * k3.MAX_WHEEL_SPEED
        v = CRUISE * (1.0 - 0.7 * front)
        return v - u, v + u

    def _follow(self, a: np.ndarray) -> tuple[float, float]:
        s = self.side
        near, diag, ahead = (a[1], a[2], a[3]) if s > 0 else (a[6], a[5], a[4])
        front = float(a[_FRONT].max())
        v = CRUISE * (1.0 - 0.6 * front)
        if near + diag < 0.05:
            u = s * 0.35 * v  # wall lost: curve towards its side to find it again
        else:
            err = near + 0.7 * diag + 1.2 * ahead - 0.55  # about 5 cm from the wall
            u = -s * 0.9 * k3.MAX_WHEEL_SPEED * err
        return v - u, v + u

    def __call__(self, ir, t: float) -> tuple[float, float]:
        dt = k3.STEP_S if self.last_t is None else max(t - self.last_t, 0.0)
        self.last_t = t
        # plain floats: np.clip on two-element arrays was a third of this call's time
        vmax, step = k3.MAX_WHEEL_SPEED, MAX_WHEEL_ACCEL * dt
        out = []
        for target, cmd in zip(self._wheels(proximity(ir), t), self.cmd):
            target = min(max(float(target), -vmax), vmax)
            out.append(cmd + min(max(target - cmd, -step), step))
        self.cmd = out
        return out[0], out[1]
