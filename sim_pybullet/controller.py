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
from collections import deque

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
#: an explorer's turn whose best heading is within this of the present one is not made (rad)
KEEP_RAD = 0.4
#: where along its way to the nearest unvisited cell an explorer aims (m)
FRONTIER_AIM_M = 0.25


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


class Explorer(Wanderer):
    """The wanderer, whose turns head for the parts of the arena it has not been near yet.

    It drives as :class:`Wanderer` does (cruise, back off, follow, escape), and
    keeps a coarse memory (cells of ``cell_m``) of where it has been:
    ``see(pose, ir)`` before each call marks the cells within ``seen_m`` of the
    robot as visited, and the cell where each reading closer than ``block_m``
    (default: the wanderer's ``far_m``) ends as blocked. A turn, one the
    wanderer would have drawn at random (here every ``mean_turn_interval_s`` on
    average, where the wanderer's come every 6 s) or the one after a back-off,
    then goes to the heading, of ``headings`` around, whose ray up to
    ``horizon_m`` or the first blocked cell scores most: the ray is sampled every
    half cell, each sample in an unvisited cell adding ``1 / (1 + r / decay_m)``
    at its distance ``r``. With probability ``random_share`` a turn stays the
    wanderer's random one (so that no arena traps it in a loop); a random-time
    turn whose best heading is within ``keep_rad`` of the present one is not
    made, the robot drives on. When no ray scores, the turn heads along the way
    to the nearest unvisited cell (:meth:`_frontier_heading`); when there is
    none, it is random.

    It steers by ``pose``, the true pose the simulator gives it (the pose the
    grid maps with by default): odometry drifts by tens of centimetres within
    two minutes (docs/results.md, "Arenas 70 to 79"). The memory is centred on the
    start and spans ``extent_m`` each way (the robot is not told the arena's
    size); beyond it the turns are the wanderer's. A blocked cell stays
    blocked: another robot, or a rare noisy reading under ``block_m``, leaves a
    mark that rays stop at. The defaults were chosen on training arenas
    (``random_1`` to ``random_20``, docs/results.md, "Arenas 70 to 79").
    """

    def __init__(self, seed: int, mean_turn_interval_s: float = 3.0, robot: RobotDescription | None = None,
                 *, cell_m: float = 0.05, horizon_m: float = 0.8, extent_m: float = 4.0, headings: int = 24,
                 random_share: float = 0.2, keep_rad: float = KEEP_RAD, seen_m: float = 0.10,
                 block_m: float | None = None, decay_m: float = 0.3):
        if headings < 2:
            raise ValueError(f"Explorer: headings={headings}; give 2 or more headings to choose from")
        robot = robot or shipped_robot()
        super().__init__(seed, mean_turn_interval_s, robot)
        self.cell_m, self.horizon_m, self.random_share = cell_m, horizon_m, random_share
        self.seen_m = seen_m
        self.keep_rad = keep_rad
        self._ir_model = IRModel(robot.ir_lookup)
        self.block_m = robot.wanderer.far_m if block_m is None else block_m
        n = int(round(2 * extent_m / cell_m))
        self.visited = np.zeros((n, n), bool)
        self.blocked = np.zeros((n, n), bool)
        self._n, self._origin = n, None
        r = int(math.ceil(self.seen_m / cell_m))
        di, dj = np.mgrid[-r:r + 1, -r:r + 1]
        keep = np.hypot(di, dj) * cell_m <= self.seen_m
        self._disk = (di[keep], dj[keep])
        self._rel = 2 * math.pi * np.arange(headings) / headings
        steps = np.arange(cell_m, horizon_m, 0.5 * cell_m)
        self._steps, self._weights = steps, 1.0 / (1.0 + steps / decay_m)
        self._robot = robot
        self._last_cell: tuple[int, int] | None = None
        self.pose: tuple[float, float, float] | None = None

    def _cell(self, x: float, y: float) -> tuple[int, int]:
        ox, oy = self._origin
        return int(math.floor((x - ox) / self.cell_m)) + self._n // 2, int(math.floor((y - oy) / self.cell_m)) + self._n // 2

    def _cells(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_cell` of arrays of points."""
        ox, oy = self._origin
        return (np.floor((x - ox) / self.cell_m).astype(int) + self._n // 2,
                np.floor((y - oy) / self.cell_m).astype(int) + self._n // 2)

    def _inside(self, i, j):
        """Whether memory cells (i, j), numbers or arrays, lie in the memory."""
        return (i >= 0) & (i < self._n) & (j >= 0) & (j < self._n)

    def see(self, pose, ir) -> None:
        """Where the robot is now (x, y, yaw) and what it reads: remembered for the next turns."""
        x, y, yaw = (float(v) for v in pose)
        self.pose = (x, y, yaw)
        if self._origin is None:
            self._origin = (x, y)
        c = self._cell(x, y)
        if c != self._last_cell:
            self._last_cell = c
            i, j = self._disk[0] + c[0], self._disk[1] + c[1]
            ok = self._inside(i, j)
            self.visited[i[ok], j[ok]] = True
        d = self._ir_model.invert_mean(np.asarray(ir, float))
        close = d < self.block_m
        if close.any():
            xy, h = self._robot.sensor_poses(self.pose)
            d, h = d[close], h[close]
            i, j = self._cells(xy[close, 0] + d * np.cos(h), xy[close, 1] + d * np.sin(h))
            ok = self._inside(i, j)
            self.blocked[i[ok], j[ok]] = True

    def _novelty(self, rel: np.ndarray) -> np.ndarray:
        """For each heading ``rel`` (rad, from the present yaw), the weighted unvisited cells along its ray."""
        x, y, yaw = self.pose
        h = yaw + rel[:, None]
        i, j = self._cells(x + self._steps * np.cos(h), y + self._steps * np.sin(h))
        inside = self._inside(i, j)
        i, j = np.where(inside, i, 0), np.where(inside, j, 0)
        open_ = inside & ~self.blocked[i, j]
        open_ = np.cumprod(open_, axis=1).astype(bool)  # up to the first blocked cell
        return ((open_ & ~self.visited[i, j]) * self._weights).sum(axis=1)

    def _remembered(self) -> bool:
        """Whether the robot has been seen, inside its memory (beyond ``extent_m`` from the start it has none: its
        turns are the wanderer's)."""
        return self._last_cell is not None and bool(self._inside(*self._last_cell))

    def _frontier_heading(self) -> float | None:
        """The heading (rad) of the way, through cells not blocked, to the nearest unvisited cell: a breadth-first
        search within the box of what the memory holds and a cell around it, aimed at the way's cell
        ``FRONTIER_AIM_M`` along (or its end). None when every cell there is visited or walled off."""
        known = self.visited | self.blocked
        ii, jj = np.nonzero(known)
        i0, i1 = max(int(ii.min()) - 1, 0), min(int(ii.max()) + 2, self._n)
        j0, j1 = max(int(jj.min()) - 1, 0), min(int(jj.max()) + 2, self._n)
        blocked = self.blocked[i0:i1, j0:j1].tolist()
        visited = self.visited[i0:i1, j0:j1].tolist()
        ni, nj = i1 - i0, j1 - j0
        start = (self._last_cell[0] - i0, self._last_cell[1] - j0)
        parent = {start: None}
        queue = deque([start])
        goal = None
        while queue:
            c = queue.popleft()
            if not visited[c[0]][c[1]]:
                goal = c
                break
            for d in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                n = (c[0] + d[0], c[1] + d[1])
                if 0 <= n[0] < ni and 0 <= n[1] < nj and n not in parent and not blocked[n[0]][n[1]]:
                    parent[n] = c
                    queue.append(n)
        if goal is None:
            return None
        way = [goal]
        while parent[way[-1]] is not None:
            way.append(parent[way[-1]])
        way.reverse()  # start ... goal
        aim = way[min(len(way) - 1, max(1, int(round(FRONTIER_AIM_M / self.cell_m))))]
        return math.atan2(aim[1] - start[1], aim[0] - start[0])

    def _start_turn(self, t: float, side: float | None = None, state: str = "turn",
                    angles: tuple[float, float] = (0.4, math.pi)) -> None:
        if state != "turn" or not self._remembered() or float(self.rng.random()) < self.random_share:
            return super()._start_turn(t, side, state, angles)
        rel = (self._rel + float(self.rng.uniform(0, self._rel[1]))) % (2 * math.pi)
        rel = np.where(rel > math.pi, rel - 2 * math.pi, rel)  # (-pi, pi]: positive turns left
        if side is not None:
            rel = rel[(np.sign(rel) == side) & (np.abs(rel) >= angles[0])]
        score = self._novelty(rel)
        if score.size and score.max() > 0.0:
            best = float(rel[int(np.argmax(score))])
        else:  # nothing new along any ray: the way to the nearest unvisited cell, if there is one
            heading = self._frontier_heading()
            if heading is None:
                return super()._start_turn(t, side, state, angles)
            best = math.remainder(heading - self.pose[2], 2 * math.pi)
            if side is not None and (best * side < 0 or abs(best) < angles[0]):
                return super()._start_turn(t, side, state, angles)
        if side is None and abs(best) < self.keep_rad:
            self.next_turn = self._draw_turn_time(t)  # the way ahead is the best: drive on
            return
        self.state, self.turn_started = state, t
        self.side = 1.0 if best > 0 else -1.0
        self.until = t + abs(best) / self._spin_rate


#: the controllers a simulation drives with, by the name a manifest gives (``sim.controller``)
CONTROLLERS: dict[str, type[Wanderer]] = {"wander": Wanderer, "explore": Explorer}
#: what every drive used before the explorer, and what the shipped models were trained on
DEFAULT_CONTROLLER = "wander"
