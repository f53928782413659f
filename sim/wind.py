"""Wind in a scenario: a steady mean plus gusts, a first-order Gauss-Markov process per axis.

The scenario's ``wind:`` section (:class:`WindSettings`) gives the air's velocity in the paper's
inertial frame, the direction the air moves towards: +x north, +y west, +z up (an updraft),
m/s. ``mean_mps: [2, 0, 0]`` is a 2 m/s wind blowing towards the north (from the south).

Gusts (a Dryden-like turbulence, one first-order shaping filter per axis): each axis of the gust
g is an independent stationary Ornstein-Uhlenbeck process of standard deviation
``gust_sigma_mps`` sigma and correlation time ``gust_time_constant_s`` tau,

    dg = -g / tau dt + sigma sqrt(2 / tau) dW,    E[g(t) g(t + s)] = sigma^2 exp(-|s| / tau),

sampled on a grid of step h (the plant's sub-step, 1 / ``plant.rate_hz``) by its exact
discretisation, g[k+1] = a g[k] + sigma sqrt(1 - a^2) n[k], a = exp(-h / tau), n[k] standard
normal: the variance and correlation are exact at any step, not only for h << tau. g[0] is drawn
from the stationary distribution, so the process is stationary from t = 0. Between grid points
the wind is held (zero-order hold over each plant sub-step).

Seeded from the scenario's seed on its own stream (:func:`wind_rng`): the sensor noise draws from
``default_rng(seed)`` and is not touched, so adding a wind changes no noise sample. The wind is
a function of time alone (the same realisation however a plant is stepped or reset).

How the plants feel it: :mod:`sim.plants`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["WindSettings", "WindProcess", "wind_rng"]

WIND_STREAM = 0x57494E44  # "WIND": the wind's spawn key of the scenario seed
_BLOCK = 4096  # grid points drawn at a time (fixed: the realisation does not depend on how it is read)


@dataclass(frozen=True)
class WindSettings:
    """The scenario's ``wind:``: mean (m/s, inertial: +x north, +y west, +z up; where the air moves
    towards), gusts of standard deviation ``gust_sigma_mps`` (m/s, each axis) and correlation time
    ``gust_time_constant_s`` (s)."""

    mean_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_sigma_mps: float = 0.0
    gust_time_constant_s: float = 1.0

    def _check(self, err):
        for i, v in enumerate(self.mean_mps):
            if abs(v) > 30.0:
                raise err(f"mean_mps[{i}]", f"must be within +-30 m/s (a quadcopter of this size does not fly in more), got {v}")
        if not self.gust_sigma_mps >= 0.0:
            raise err("gust_sigma_mps", f"must be >= 0, got {self.gust_sigma_mps}")
        if not self.gust_sigma_mps <= 10.0:
            raise err("gust_sigma_mps", f"must be <= 10 m/s, got {self.gust_sigma_mps}")
        if not self.gust_time_constant_s > 0.0:
            raise err("gust_time_constant_s", f"must be > 0, got {self.gust_time_constant_s}")

    @property
    def calm(self) -> bool:
        """No mean and no gusts: no wind at all (a plant flies as without a ``wind:`` section)."""
        return not any(self.mean_mps) and self.gust_sigma_mps == 0.0


def wind_rng(seed: int) -> np.random.Generator:
    """The wind's random stream of a scenario seed, independent of the sensors' ``default_rng(seed)``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(WIND_STREAM,)))


class WindProcess:
    """The wind velocity (m/s, inertial) at any time t >= 0 (s): the mean plus the gusts held over steps of ``step_s``."""

    def __init__(self, settings: WindSettings, seed: int, step_s: float):
        if not step_s > 0:
            raise ValueError(f"step_s must be > 0, got {step_s}")
        self.settings = settings
        self.seed = int(seed)
        self.step_s = float(step_s)
        self.mean_mps = np.array(settings.mean_mps, dtype=float)
        self._a = math.exp(-self.step_s / settings.gust_time_constant_s)
        self._b = settings.gust_sigma_mps * math.sqrt(1.0 - self._a * self._a)
        self._restart()

    def _restart(self) -> None:
        self._blocks = self._draw()
        self._start = 0  # grid index of the first row of the current block
        self._block = next(self._blocks)

    def _draw(self):
        """The gust grid from the seed, block after block (each (_BLOCK, 3), m/s)."""
        rng = wind_rng(self.seed)
        last = self.settings.gust_sigma_mps * rng.standard_normal((1, 3))  # g[0], stationary
        block = np.vstack([last, self._after(rng, last, _BLOCK - 1)])
        while True:
            yield block
            block = self._after(rng, block[-1:], _BLOCK)

    def _after(self, rng, last, count) -> np.ndarray:
        """``count`` steps of g[k+1] = a g[k] + b n[k] after ``last`` (1, 3)."""
        from scipy.signal import lfilter  # here, not at the top: importing scipy.signal takes ~0.3 s

        n = rng.standard_normal((count, 3))
        return lfilter([self._b], [1.0, -self._a], n, axis=0, zi=self._a * last)[0]

    def gust_mps(self, time_s: float) -> np.ndarray:
        """The gust (3, m/s, inertial) at ``time_s``: its value at the grid point at or before it."""
        if self.settings.gust_sigma_mps == 0.0:
            return np.zeros(3)
        k = max(0, int(math.floor(time_s / self.step_s + 1e-6)))
        if k < self._start:  # asked for the past: draw the same realisation again from the seed
            self._restart()
        while k >= self._start + _BLOCK:
            self._block = next(self._blocks)
            self._start += _BLOCK
        return self._block[k - self._start].copy()

    def velocity_mps(self, time_s: float) -> np.ndarray:
        """The air's velocity (3, m/s, inertial: +x north, +y west, +z up) at ``time_s`` (s)."""
        return self.mean_mps + self.gust_mps(time_s)

    def samples_mps(self, count: int) -> np.ndarray:
        """The first ``count`` grid values of the wind (count, 3; m/s), as :meth:`velocity_mps` reads them."""
        if self.settings.gust_sigma_mps == 0.0:
            return np.tile(self.mean_mps, (count, 1))
        blocks, draw = [], self._draw()
        while len(blocks) * _BLOCK < count:
            blocks.append(next(draw))
        return self.mean_mps + np.vstack(blocks)[:count]
