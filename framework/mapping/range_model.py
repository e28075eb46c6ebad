"""The IR range model file (``range_model.json``): written by ``irmap calibrate``, read by the classic ISM.

Pure (numpy + pydantic, no PyBullet), so that the mapping side can import it.
The file holds the paper's section III-B range model: mu(v) and sigma(v), the
mean and standard deviation of the distance given a raw value v (its
equations 1 to 5), and the fits of mu(v). The schema is documented in
docs/calibration.md; this module is its one definition.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Literal

import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict

from irmap.framework.errors import ManifestError
from irmap.framework.paths import ValidFile
from irmap.framework.mapping.robot import DEFAULT_ROBOT, shipped_robot

VERSION = 1
#: Readings this many standard deviations below their mean still count as
#: seen when the clear range is computed (the classic ISM's rule).
CLEAR_SIGMAS = 3.0


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Measurements(_Model):
    """The readings at each plate distance d_i: their mean mu_i and standard deviation sigma_i."""

    distance_m: list[float]
    #: the distance PyBullet's ray cast returned (the readings are sampled there)
    ray_distance_m: list[float]
    mean: list[float]
    std: list[float]


class WindowTable(_Model):
    """Equations (3) to (5) at each window centre v with N(v) > 0."""

    v: list[float]
    n: list[float]
    mu_m: list[float]
    sigma_m: list[float]


class PolynomialFit(_Model):
    """mu(v) = sum_k coef[k] * u**k with u = ln(v + offset), for v in domain (clamped outside)."""

    basis: Literal["ln(v + offset)"] = "ln(v + offset)"
    offset: float
    degree: int
    coef: list[float]  # increasing powers of u
    domain: tuple[float, float]
    r2: float


class ExponentialFit(_Model):
    """mu(v) = a * exp(-b * v) + c."""

    form: Literal["a*exp(-b*v)+c"] = "a*exp(-b*v)+c"
    a: float
    b: float
    c: float
    r2: float


class WorldRef(_Model):
    name: str
    sha256: str


class RangeModel(_Model):
    version: Literal[1] = VERSION
    #: the robot description's ``name`` it was calibrated on (a file without one: the Khepera III's)
    robot: str = DEFAULT_ROBOT
    sensor: str
    seed: int
    samples: int  # readings per distance, and S of equation (1)
    world: WorldRef
    surface_red: float
    window: float  # w of equation (3)
    measurements: Measurements
    table: WindowTable
    polynomial: PolynomialFit
    exponential: ExponentialFit
    #: the polynomial's R^2 had it been fitted in v itself, for comparison with the paper's
    polynomial_in_v_r2: float
    range_clip_m: tuple[float, float] = pydantic.Field(default_factory=lambda: (0.0, shipped_robot().ir_max_range))

    # -- evaluation ------------------------------------------------------------------

    def range(self, v) -> np.ndarray:
        """Distance (m) for raw values: the polynomial, v clamped to its domain, clipped to range_clip_m."""
        p = self.polynomial
        u = np.log(np.clip(np.asarray(v, dtype=np.float64), *p.domain) + p.offset)
        return np.clip(np.polynomial.polynomial.polyval(u, p.coef), *self.range_clip_m)

    def sigma(self, v) -> np.ndarray:
        """sigma(v) of equation (5), linear between window centres, end values held."""
        return np.interp(np.asarray(v, dtype=np.float64), self.table.v, self.table.sigma_m)

    def is_monotone(self, points: int = 4001) -> bool:
        """Whether the polynomial does not increase anywhere on its domain (sampled finely)."""
        v = np.linspace(*self.polynomial.domain, points)
        return bool(np.all(np.diff(self.range(v)) <= 1e-12))

    def informative_value(self, max_sigma: float) -> float:
        """Lowest value above which sigma(v) stays below ``max_sigma``, interpolated between centres.

        Raises ValueError when even the highest value is not that certain.
        """
        v, s = np.asarray(self.table.v), np.asarray(self.table.sigma_m)
        bad = np.flatnonzero(s >= max_sigma)
        if not len(bad):
            return float(v[0])
        k = int(bad[-1])
        if k == len(v) - 1:
            raise ValueError(f"sigma(v) is at least {max_sigma} m at the highest value {v[-1]:g}")
        # sigma crosses max_sigma between centres k (above) and k + 1 (below)
        t = (s[k] - max_sigma) / (s[k] - s[k + 1])
        return float(v[k] + t * (v[k + 1] - v[k]))

    def clear_range(self, informative_value: float, sigmas: float = CLEAR_SIGMAS) -> float:
        """Farthest distance up to which a plate reads above ``informative_value`` at
        ``sigmas`` standard deviations below its mean (measured rows, linear between them)."""
        m = self.measurements
        d = np.linspace(m.distance_m[0], m.distance_m[-1], 3001)
        low = np.interp(d, m.distance_m, m.mean) - sigmas * np.interp(d, m.distance_m, m.std)
        seen = low > informative_value
        if not seen[0]:
            raise ValueError(f"a plate at {d[0]} m does not surely read above {informative_value:g}")
        return float(d[-1]) if seen.all() else float(d[int(np.argmin(seen)) - 1])


def content_hash(path: str | Path) -> str:
    """sha256 of the file's bytes: what a model hash built on this file must change with."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_range_model(path: str | Path) -> RangeModel:
    """Read and validate a range model; a broken file raises ``ManifestError`` naming it and the fields."""
    path = Path(path)
    try:
        return RangeModel.model_validate_json(path.read_bytes())
    except OSError as exc:
        raise ManifestError(f"cannot read range model {path}: {exc.strerror}") from None
    except pydantic.ValidationError as exc:
        problems = [f"{'.'.join(str(x) for x in e['loc']) or '(file)'}: {e['msg']}" for e in exc.errors()]
        raise ManifestError(f"{path}: not a valid range model (see docs/calibration.md)", problems) from None


def save_range_model(model: RangeModel, path: str | Path) -> None:
    Path(path).write_text(model.model_dump_json(indent=1) + "\n")


def _monotone_range_model(path: Path) -> RangeModel:
    model = load_range_model(path)
    if not model.is_monotone():
        raise ManifestError(f"range model {path}: its polynomial increases somewhere on its domain",
                            [f"{path}: its polynomial increases somewhere on its domain: calibrate again"])
    return model


#: A config field naming a range model file: it must exist and be valid (a monotone polynomial).
RangeModelFile = ValidFile(_monotone_range_model, "range model")
