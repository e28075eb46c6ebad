"""``irmap calibrate``: the paper's section III-B (range model of the IR sensor) in the simulator.

    irmap calibrate --out out/calibration --seed 0 --samples 10000

A white plate faces the front sensor ds3 at 0, 1, ..., 30 cm; ``samples``
readings are taken at each distance; then the paper's equations (1) to (5)
turn the readings into mu(v) and sigma(v), the distance's mean and standard
deviation given a raw value v, and mu(v) is fitted. Writes range_model.json
(schema: :mod:`framework.mapping.range_model`) and the paper's Figures 3 and 4.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from irmap.framework.errors import ManifestError
from irmap.framework.paths import shipped
from irmap.framework.mapping.robot import RobotDescription, shipped_robot
from irmap.framework.mapping.range_model import (ExponentialFit, Measurements, PolynomialFit, RangeModel, WindowTable,
                                      WorldRef, save_range_model)
from irmap.framework.mapping.world import Shape, World, load_world

#: Plate distances (m): "every 1 cm ... for distances of 0 to 30 cm" (the paper, section III-B).
DISTANCES = np.arange(31) / 100.0
#: Window centres of equation (3), v in {0, 50, ..., 4000}, and its width w.
VALUE_CENTRES = np.arange(0.0, 4001.0, 50.0)
WINDOW = 40.0
#: Figure 3 is the histogram at 2 cm.
HISTOGRAM_DISTANCE = 0.02
#: Degree of the polynomial in ln(v + w): the lowest that reaches the paper's
#: R^2 (measured 0.9890 to 0.9899 over seeds 0-5; degree 4 adds about 0.0005).
POLY_DEGREE = 3
#: The paper's R^2 of its polynomial fit (section III-B).
PAPER_R2 = 0.9888
#: The ray must report the plate within this of where it was put (m); Bullet
#: reports 0 for a ray that starts less than 1 mm from a face, so only d = 0 is that close.
RAY_TOLERANCE = 1e-6
DEFAULT_WORLD = shipped("worlds/calibration.yaml")
DEFAULT_OUT = Path("out/calibration")


@dataclass(frozen=True)
class Readings:
    sensor: str
    red: float
    distance: np.ndarray  # float64[D], where the plate was put
    ray_distance: np.ndarray  # float64[D], what the ray cast returned
    values: np.ndarray  # float32[D, S]


def _nearest_shape(world: World, xy: np.ndarray) -> Shape:
    from irmap.framework.mapping.geometry import disc_polygon_distance

    def gap(sh: Shape) -> float:
        if sh.polygon is not None:
            return disc_polygon_distance(xy, sh.polygon)
        c, r = sh.circle
        return abs(float(np.hypot(*(xy - c))) - r)

    return min(world.footprints(), key=gap)


def measure(world: World, sensor: str, samples: int, seed: int, distances=DISTANCES, progress: bool = True,
            robot: RobotDescription | None = None) -> Readings:
    """Readings of ``sensor`` facing the surface it sees from the world's start pose, at each distance.

    The robot is placed (``Robot.reset``) so that the sensor looks straight at
    that surface from each distance, and the sensor's ray is cast in PyBullet.
    The hit distance of a static scene does not change from one reading to the
    next, so one ray per distance is cast and its ``samples`` readings draw
    IRModel's noise from the seeded generator.
    """
    import pybullet as p
    from tqdm import tqdm

    from irmap.sim_pybullet.robot import GROUP_OBSTACLE
    from irmap.sim_pybullet.sensors import IRModel
    from irmap.sim_pybullet.simulation import Simulation

    robot = robot or shipped_robot()
    if sensor not in robot.ir_names:
        raise ManifestError(f"the {robot.name} has no IR sensor {sensor!r}", [f"its sensors: {', '.join(robot.ir_names)}"])
    k = robot.ir_names.index(sensor)
    ir_xy, ir_heading, ray_length = robot.ir_xy, robot.ir_heading, robot.ir_ray_length
    model = IRModel(robot.ir_lookup)
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[0])
    sim = Simulation(world, seed, robot=robot)
    try:
        def cast(pose):
            x, y, yaw = pose
            c, s = math.cos(yaw), math.sin(yaw)
            sx, sy = ir_xy[k]
            start = np.array([x + c * sx - s * sy, y + s * sx + c * sy, robot.ir_height])
            h = yaw + ir_heading[k]
            end = start + ray_length * np.array([math.cos(h), math.sin(h), 0.0])
            body, _link, frac, pos, normal = p.rayTestBatch([start.tolist()], [end.tolist()],
                                                            collisionFilterMask=GROUP_OBSTACLE,
                                                            physicsClientId=sim.client)[0]
            return (frac * ray_length if body >= 0 else math.inf), np.array(pos), np.array(normal)

        d0, hit, normal = cast(sim.robot.pose())
        if not math.isfinite(d0):
            raise ManifestError(f"world {world.name!r}: {sensor} sees no surface from the start pose",
                                ["put a plate in front of it (deploy/worlds/calibration.yaml does)"])
        red = _nearest_shape(world, hit[:2]).red
        heading = math.atan2(-normal[1], -normal[0])  # straight at the face
        yaw = heading - ir_heading[k]
        c, s = math.cos(yaw), math.sin(yaw)
        offset = np.array([c * ir_xy[k, 0] - s * ir_xy[k, 1], s * ir_xy[k, 0] + c * ir_xy[k, 1]])
        values = np.empty((len(distances), samples), np.float32)
        ray = np.empty(len(distances))
        for i, d in enumerate(tqdm(distances, desc=f"calibrate {sensor}", unit="distance", disable=not progress)):
            sensor_xy = hit[:2] + normal[:2] * d
            sim.robot.reset((*(sensor_xy - offset), yaw))
            ray[i], _, _ = cast(sim.robot.pose())
            if not abs(ray[i] - d) <= RAY_TOLERANCE:
                raise ManifestError(f"world {world.name!r}: {sensor}'s ray at {d:.2f} m from the plate "
                                    f"hits at {ray[i]:.4f} m", ["the plate must be flat, wide and unobstructed"])
            values[i] = model.sample(np.full(samples, ray[i]), np.full(samples, red), rng)
    finally:
        sim.close()
    return Readings(sensor, float(red), np.asarray(distances, float), ray, values)


def ensemble(distance, mu, sigma, samples: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Equation (1): Omega = union over i of {(v_j, d_i) | v_j ~ N(mu_i, sigma_i)}, ``samples`` per i."""
    mu, sigma = np.asarray(mu, float), np.asarray(sigma, float)
    v = mu[:, None] + sigma[:, None] * rng.standard_normal((len(mu), samples))
    return v.ravel(), np.repeat(np.asarray(distance, float), samples)


def rect(t) -> np.ndarray:
    """Equation (2), the rectangular function; the paper leaves |t| = 1/2 open, we take 1/2 there."""
    a = np.abs(np.asarray(t, float))
    return np.where(a < 0.5, 1.0, np.where(a == 0.5, 0.5, 0.0))


def window_stats(v_j, d_j, centres, w: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Equations (3), (4), (5): N(v), mu(v), sigma(v) at each centre v; mu and sigma are NaN where N = 0."""
    v_j, d_j = np.asarray(v_j, float), np.asarray(d_j, float)
    order = np.argsort(v_j, kind="stable")
    v_j, d_j = v_j[order], d_j[order]
    n, mu, sigma = (np.full(len(centres), np.nan) for _ in range(3))
    for c, v in enumerate(np.asarray(centres, float)):
        # only points with |v_j - v| <= w/2 have Pi != 0: a slice of the sorted values
        lo, hi = np.searchsorted(v_j, v - w / 2, "left"), np.searchsorted(v_j, v + w / 2, "right")
        pi, d = rect((v_j[lo:hi] - v) / w), d_j[lo:hi]
        n[c] = pi.sum()
        if n[c] > 0:
            mu[c] = (d * pi).sum() / n[c]
            sigma[c] = math.sqrt(((d - mu[c]) ** 2 * pi).sum() / n[c])
    return n, mu, sigma


def r_squared(y, f) -> float:
    y, f = np.asarray(y, float), np.asarray(f, float)
    return float(1.0 - ((y - f) ** 2).sum() / ((y - y.mean()) ** 2).sum())


def fit_polynomial(v, mu, degree: int, offset: float) -> tuple[np.ndarray, float]:
    """Least squares polynomial in u = ln(v + offset); coefficients in increasing powers of u, and R^2."""
    u = np.log(np.asarray(v, float) + offset)
    coef = np.polynomial.Polynomial.fit(u, mu, degree).convert().coef
    return coef, r_squared(mu, np.polynomial.polynomial.polyval(u, coef))


def fit_exponential(v, mu) -> tuple[float, float, float, float]:
    """Least squares d = a exp(-b v) + c: (a, c) are linear given b, so search b alone (a, b, c, R^2)."""
    v, mu = np.asarray(v, float), np.asarray(mu, float)

    def solve(b: float) -> tuple[float, np.ndarray]:
        a_mat = np.column_stack([np.exp(-b * v), np.ones_like(v)])
        coef = np.linalg.lstsq(a_mat, mu, rcond=None)[0]
        return float(((a_mat @ coef - mu) ** 2).sum()), coef

    # a coarse scan in log b, then golden sections in the best bracket
    logs = np.linspace(math.log(1e-6), math.log(1.0), 241)
    k = int(np.argmin([solve(math.exp(x))[0] for x in logs]))
    lo, hi = logs[max(k - 1, 0)], logs[min(k + 1, len(logs) - 1)]
    g = (math.sqrt(5) - 1) / 2
    for _ in range(80):
        x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
        if solve(math.exp(x1))[0] <= solve(math.exp(x2))[0]:
            hi = x2
        else:
            lo = x1
    b = math.exp((lo + hi) / 2)
    _, (a, c) = solve(b)
    return float(a), b, float(c), r_squared(mu, a * np.exp(-b * v) + c)


def build_model(readings: Readings, world: World, world_sha: str, seed: int,
                degree: int = POLY_DEGREE, robot: RobotDescription | None = None
                ) -> tuple[RangeModel, tuple[np.ndarray, np.ndarray]]:
    """Equations (1) to (5) and the fits; returns the model and the ensemble (for Figure 4)."""
    samples = readings.values.shape[1]
    values = readings.values.astype(np.float64)
    mu_i, sigma_i = values.mean(axis=1), values.std(axis=1)
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[1])
    omega = ensemble(readings.distance, mu_i, sigma_i, samples, rng)
    n, mu, sigma = window_stats(*omega, VALUE_CENTRES, WINDOW)
    keep = n > 0  # values no point of Omega falls near are skipped
    v, mu_v = VALUE_CENTRES[keep], mu[keep]
    coef, r2 = fit_polynomial(v, mu_v, degree, WINDOW)
    a, b, c, r2_exp = fit_exponential(v, mu_v)
    plain = np.polynomial.Polynomial.fit(v, mu_v, degree)
    robot = robot or shipped_robot()
    model = RangeModel(
        robot=robot.name, sensor=readings.sensor, seed=seed, samples=samples,
        world=WorldRef(name=world.name, sha256=world_sha), surface_red=readings.red, window=WINDOW,
        measurements=Measurements(distance_m=readings.distance.tolist(), ray_distance_m=readings.ray_distance.tolist(),
                                  mean=mu_i.tolist(), std=sigma_i.tolist()),
        table=WindowTable(v=v.tolist(), n=n[keep].tolist(), mu_m=mu_v.tolist(), sigma_m=sigma[keep].tolist()),
        polynomial=PolynomialFit(offset=WINDOW, degree=degree, coef=coef.tolist(),
                                 domain=(float(v[0]), float(v[-1])), r2=r2),
        exponential=ExponentialFit(a=a, b=b, c=c, r2=r2_exp),
        polynomial_in_v_r2=r_squared(mu_v, plain(v)),
        range_clip_m=(0.0, robot.ir_max_range),
    )
    return model, omega


def plot_histogram(readings: Readings, path: Path) -> None:
    """Figure 3: the readings at 2 cm, with the maximum-likelihood Gaussian."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    i = int(np.argmin(np.abs(readings.distance - HISTOGRAM_DISTANCE)))
    x = readings.values[i].astype(np.float64)
    m, s = x.mean(), x.std()
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    counts, edges, _ = ax.hist(x, bins=60, color="0.6", edgecolor="0.4", label=f"{len(x)} readings")
    t = np.linspace(edges[0], edges[-1], 400)
    pdf = np.exp(-0.5 * ((t - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))
    ax.plot(t, len(x) * (edges[1] - edges[0]) * pdf, "r-", lw=2, label=f"Gaussian fit: mu = {m:.0f}, sigma = {s:.0f}")
    ax.set(xlabel="raw value", ylabel="count",
           title=f"{readings.sensor}, white plate at {readings.distance[i] * 100:.0f} cm")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_range_model(model: RangeModel, omega, path: Path) -> None:
    """Figure 4: the ensemble in grey, mu(v) with sigma(v) error bars, both fits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = model.table
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
    ax.plot(omega[0], omega[1], ".", ms=1.5, color="0.6", alpha=0.15, rasterized=True)
    ax.plot([], [], "s", color="0.6", ms=4, label="ensemble $\\Omega$, eq. (1)")
    ax.errorbar(t.v, t.mu_m, yerr=t.sigma_m, fmt="o", ms=3, color="k", ecolor="0.3", capsize=2,
                label="$\\mu(v) \\pm \\sigma(v)$, eqs. (2)-(5)")
    v = np.linspace(*model.polynomial.domain, 800)
    ax.plot(v, model.range(v), "r-", lw=1.8,
            label=f"polynomial, degree {model.polynomial.degree} in ln(v + {model.polynomial.offset:g}): "
                  f"$R^2$ = {model.polynomial.r2:.4f}")
    e = model.exponential
    ax.plot(v, e.a * np.exp(-e.b * v) + e.c, "b--", lw=1.5, label=f"a exp(-b v) + c: $R^2$ = {e.r2:.4f}")
    ax.set(xlabel="raw value v", ylabel="distance (m)", xlim=(-150, 4150), ylim=(-0.01, 0.32),
           title=f"Range model of {model.sensor} ({model.samples} readings per distance)")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run(world_path: Path, out: Path, seed: int, samples: int, sensor: str = "ds3",
        progress: bool = True, robot: RobotDescription | None = None) -> RangeModel:
    """The whole command: measure, model, write the JSON and both figures into ``out``."""
    world = load_world(world_path)
    readings = measure(world, sensor, samples, seed, progress=progress, robot=robot)
    model, omega = build_model(readings, world, hashlib.sha256(Path(world_path).read_bytes()).hexdigest(), seed,
                               robot=robot)
    out.mkdir(parents=True, exist_ok=True)
    save_range_model(model, out / "range_model.json")
    plot_histogram(readings, out / "calibration_histogram.png")
    plot_range_model(model, omega, out / "calibration_range_model.png")
    return model


def cmd_calibrate(args: argparse.Namespace) -> int:
    from irmap.framework.progress import enabled

    t0 = time.perf_counter()
    m = run(args.world, args.out, args.seed, args.samples, args.sensor, progress=enabled(args.quiet))
    p, e = m.polynomial, m.exponential
    print(f"{m.sensor}: {len(m.measurements.distance_m)} distances x {m.samples} readings, seed {m.seed}, "
          f"{len(m.table.v)} of {len(VALUE_CENTRES)} window centres with N > 0")
    print(f"  polynomial, degree {p.degree} in ln(v + {p.offset:g}), v in [{p.domain[0]:g}, {p.domain[1]:g}]: "
          f"R^2 = {p.r2:.4f} (paper: {PAPER_R2}; in v itself: {m.polynomial_in_v_r2:.4f})")
    print(f"  exponential a exp(-b v) + c: a = {e.a:.4g}, b = {e.b:.4g}, c = {e.c:.4g}: R^2 = {e.r2:.4f}")
    print(f"  wrote {args.out}/range_model.json, calibration_histogram.png, calibration_range_model.png "
          f"in {time.perf_counter() - t0:.1f} s")
    return 0


def _positive(text: str) -> int:
    n = int(text)
    if n < 2:
        raise argparse.ArgumentTypeError("need at least 2 readings per distance")
    return n


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="the IR range model of the paper's section III-B, from the simulator",
                       description="Measure the IR range model of the paper's section III-B in the simulator: a\n"
                                   "white plate faces the sensor at 0, 1, ..., 30 cm, N readings are taken at\n"
                                   "each distance, the paper's equations (1) to (5) turn them into mu(v) and\n"
                                   "sigma(v), the distance's mean and standard deviation given a raw value v,\n"
                                   "and mu(v) is fitted (a polynomial and an exponential). Writes\n"
                                   "range_model.json and the paper's Figures 3 and 4. See docs/calibration.md.",
                       epilog="example:\n  irmap calibrate --out out/calibration --seed 0 --samples 10000\n\n"
                              "A progress bar is drawn on a terminal only.",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    p.add_argument("--seed", type=int, default=0, help="the same seed gives the same files (default 0)")
    p.add_argument("--samples", type=_positive, default=10_000, help="readings per distance (default 10000)")
    p.add_argument("--world", type=Path, default=DEFAULT_WORLD,
                   help=f"world whose start pose shows the sensor a plate (default {DEFAULT_WORLD})")
    p.add_argument("--sensor", choices=shipped_robot().ir_names, default="ds3", help="which IR sensor (default ds3, front left)")
    p.set_defaults(func=cmd_calibrate)
