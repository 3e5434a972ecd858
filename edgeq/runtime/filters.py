"""Smoothing a closed loop's targets: the One Euro filter, on positions and on grasp angles.

One Euro filter (Casiez, Roussel, Vogel, "1 Euro Filter: A Simple Speed-based Low-pass Filter
for Noisy Input in Interactive Systems", CHI 2012): an exponential low-pass whose cutoff rises
with the signal's speed, so jitter at rest is smoothed hard while a fast move (the target jumping
to another object) passes with little lag. For a sample ``x_i`` at time ``t_i``,
``Te = t_i - t_{i-1}``::

    alpha(fc) = 1 / (1 + tau / Te),  tau = 1 / (2 pi fc)
    dx_i      = (x_i - x_hat_{i-1}) / Te                     the raw speed
    dx_hat_i  = alpha(d_cutoff) dx_i + (1 - alpha(d_cutoff)) dx_hat_{i-1}
    fc_i      = min_cutoff + beta |dx_hat_i|
    x_hat_i   = alpha(fc_i) x_i + (1 - alpha(fc_i)) x_hat_{i-1}

The first sample passes unchanged (``dx_hat_0 = 0``). For a vector (a 3-D position) ``|.|`` is
the Euclidean norm of the filtered velocity: one cutoff for the point, whatever its direction.

Angles live on a circle. A parallel-jaw grasp at ``a`` and at ``a + 180`` deg is the same grasp,
so :class:`AngleFilter` works modulo a period (180 deg by default): each new angle is unwrapped to
the representative nearest the current estimate, filtered as a plain number, and reported in
``[0, period)``. A raw flip from 10 to 190 deg is then no motion at all, and 175 -> 5 deg is a
10-deg step, not a 170-deg one. Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from ..errors import EdgeqError
from .bounds import MAX_ANGLE_PERIOD, MAX_BETA, MAX_CUTOFF_HZ, finite

Number = Union[float, np.ndarray]


def smoothing_factor(cutoff_hz: float, dt: float) -> float:
    """The paper's ``alpha = 1 / (1 + tau / Te)`` with ``tau = 1 / (2 pi fc)``."""
    tau = 1.0 / (2.0 * math.pi * cutoff_hz)
    return 1.0 / (1.0 + tau / dt)


@dataclass(frozen=True)
class OneEuroParams:
    """Parameters of one One Euro filter.

    ``min_cutoff``: Hz, the cutoff at rest (lower: less jitter, more lag at slow speeds).
    ``beta``: Hz per unit of speed (per m/s for positions, per deg/s for angles): how fast the
    cutoff rises with speed (higher: less lag when moving). ``d_cutoff``: Hz, the fixed cutoff of
    the speed estimate (the paper uses 1 Hz).
    """

    min_cutoff: float = 1.0
    beta: float = 0.0
    d_cutoff: float = 1.0

    def __post_init__(self) -> None:
        for name in ("min_cutoff", "d_cutoff"):
            finite(f"One Euro {name}", getattr(self, name), 0.0, MAX_CUTOFF_HZ, lo_open=True, unit="Hz")
        finite("One Euro beta", self.beta, 0.0, MAX_BETA, unit="Hz per unit of speed")

    @classmethod
    def from_value(
        cls, value: Union[OneEuroParams, Mapping[str, Any], None], default: OneEuroParams
    ) -> OneEuroParams:
        """Params from an instance, a mapping of some fields (the rest from ``default``) or None."""
        if value is None:
            return default
        if isinstance(value, OneEuroParams):
            return value
        if not isinstance(value, Mapping):
            raise EdgeqError(
                f"One Euro parameters must be a mapping or OneEuroParams, got {type(value).__name__}"
            )
        unknown = sorted(set(value) - {"min_cutoff", "beta", "d_cutoff"})
        if unknown:
            raise EdgeqError(f"unknown One Euro parameter(s) {unknown}; valid: beta, d_cutoff, min_cutoff")
        d = asdict(default)
        d.update(value)
        return cls(**d)


class OneEuroFilter:
    """The One Euro filter on a scalar or a fixed-size vector, driven by sample time stamps."""

    def __init__(self, params: Optional[OneEuroParams] = None) -> None:
        self.params = params if params is not None else OneEuroParams()
        self.reset()

    def reset(self) -> None:
        """Forget the past: the next sample passes unchanged."""
        self._x: Optional[np.ndarray] = None
        self._dx: Optional[np.ndarray] = None
        self._t = 0.0
        self.cutoff = self.params.min_cutoff  # the last cutoff used, Hz (for logs and tests)

    @property
    def value(self) -> Optional[Number]:
        return None if self._x is None else _out(self._x)

    def __call__(self, x: Union[float, Sequence[float], np.ndarray], t: float) -> Number:
        """Filter sample ``x`` taken at time ``t`` (seconds); returns the estimate.

        A sample not later than the previous one (``t <= t_prev``) leaves the state unchanged. A
        non-finite time or sample is refused (it would freeze or poison the estimate for good).
        """
        t = finite("One Euro sample time", t, unit="seconds")
        v = np.asarray(x, dtype=np.float64)
        if not np.isfinite(v).all():
            raise EdgeqError(
                f"One Euro sample {v.tolist() if v.size <= 8 else v.shape} is not accepted; "
                "expected finite values"
            )
        if self._x is None:
            self._x, self._dx, self._t = v.copy(), np.zeros_like(v), float(t)
            return _out(self._x)
        if v.shape != self._x.shape:
            raise EdgeqError(
                f"One Euro sample shape {v.shape} differs from the first sample's {self._x.shape}"
            )
        dt = float(t) - self._t
        if not dt > 0:
            return _out(self._x)
        p = self.params
        a_d = smoothing_factor(p.d_cutoff, dt)
        self._dx = a_d * (v - self._x) / dt + (1.0 - a_d) * self._dx
        self.cutoff = p.min_cutoff + p.beta * float(np.sqrt(np.sum(self._dx * self._dx)))
        a = smoothing_factor(self.cutoff, dt)
        self._x = a * v + (1.0 - a) * self._x
        self._t = float(t)
        return _out(self._x)


def _out(x: np.ndarray) -> Number:
    return float(x) if x.ndim == 0 else x.copy()


def wrap(delta: float, period: float) -> float:
    """``delta`` moved into ``[-period/2, period/2)`` by whole periods."""
    return (delta + period / 2.0) % period - period / 2.0


class AngleFilter:
    """One Euro on an angle in degrees modulo ``period`` (180: parallel-jaw grasp symmetry)."""

    def __init__(self, params: Optional[OneEuroParams] = None, period: float = 180.0) -> None:
        self.period = finite(
            "angle period", period, 0.0, MAX_ANGLE_PERIOD, lo_open=True, unit="degrees (180 or 360)"
        )
        self._f = OneEuroFilter(params)

    @property
    def params(self) -> OneEuroParams:
        return self._f.params

    def reset(self) -> None:
        self._f.reset()

    def __call__(self, angle_deg: float, t: float) -> float:
        """Filtered angle in ``[0, period)`` after the sample ``angle_deg`` at time ``t``."""
        prev = self._f.value
        a = float(angle_deg)
        u = a % self.period if prev is None else float(prev) + wrap(a - float(prev), self.period)
        return float(self._f(u, t)) % self.period


# Defaults chosen on recorded raw targets of the shipped FCN 160-4L (INT8) following a block at
# 5 cm/s on the line, circle and hand paths (docs/closed_loop.md). Raw grasp targets are object
# centres (edgeq.runtime.target), not points of the policy's 3.4 cm output grid, so the filter
# need not damp jumps between grid points: what is left is lag, and position beta 20 follows a
# 5 cm/s block with little of it (offline replay of exact targets at 10.8 decisions/s, AMD EPYC,
# avx2: line 0.84 / 0.92 cm median / p95, hand 0.48 / 1.42 cm; beta 2: line 1.18 cm median).
# For the angle, beta trades jitter on a still block (the line: raw picks alternate between
# rotations) against lag while the block turns (the circle: 36 deg/s).
DEFAULT_POSITION = OneEuroParams(min_cutoff=1.0, beta=20.0, d_cutoff=1.0)  # beta: Hz per m/s
DEFAULT_ANGLE = OneEuroParams(min_cutoff=1.0, beta=0.002, d_cutoff=1.0)  # beta: Hz per deg/s


@dataclass(frozen=True)
class Smoothing:
    """How a closed loop smooths its targets: One Euro on position (m) and on angle (deg).

    ``angle_period``: 180 deg for grasps (the two jaw orders are one grasp); 360 keeps a push's
    direction. Read from the model spec (``spec.extra["closed_loop"]["smoothing"]``, a mapping
    with keys ``position``, ``angle`` (each a mapping of One Euro fields) and ``angle_period``),
    then overridden by what the call passes.
    """

    position: OneEuroParams = field(default_factory=lambda: DEFAULT_POSITION)
    angle: OneEuroParams = field(default_factory=lambda: DEFAULT_ANGLE)
    angle_period: float = 180.0

    @classmethod
    def resolve(cls, *layers: Union[Smoothing, Mapping[str, Any], None]) -> Smoothing:
        """Later layers override earlier ones; each a Smoothing, a partial mapping, or None."""
        out = cls()
        for layer in layers:
            if layer is None:
                continue
            if isinstance(layer, Smoothing):
                out = layer
                continue
            if not isinstance(layer, Mapping):
                raise EdgeqError(f"smoothing must be a mapping or Smoothing, got {type(layer).__name__}")
            unknown = sorted(set(layer) - {"position", "angle", "angle_period"})
            if unknown:
                raise EdgeqError(f"unknown smoothing key(s) {unknown}; valid: angle, angle_period, position")
            period = finite(
                "smoothing angle_period",
                layer.get("angle_period", out.angle_period),
                0.0,
                MAX_ANGLE_PERIOD,
                lo_open=True,
                unit="degrees (180 or 360)",
            )
            out = cls(
                OneEuroParams.from_value(layer.get("position"), out.position),
                OneEuroParams.from_value(layer.get("angle"), out.angle),
                float(period),
            )
        return out

    def to_dict(self) -> Dict[str, Any]:
        return {
            "position": asdict(self.position),
            "angle": asdict(self.angle),
            "angle_period": self.angle_period,
        }


class TargetFilter:
    """Position (One Euro on the 3-D point) and angle (One Euro modulo the period) together."""

    def __init__(self, smoothing: Optional[Smoothing] = None) -> None:
        self.smoothing = smoothing if smoothing is not None else Smoothing()
        self.position = OneEuroFilter(self.smoothing.position)
        self.angle = AngleFilter(self.smoothing.angle, self.smoothing.angle_period)

    def reset(self) -> None:
        self.position.reset()
        self.angle.reset()

    def __call__(
        self, position: Sequence[float], angle_deg: float, t: float
    ) -> Tuple[Tuple[float, float, float], float]:
        p = self.position(position, t)
        a = self.angle(angle_deg, t)
        return (float(p[0]), float(p[1]), float(p[2])), a  # type: ignore[index]
