"""Sensor parameters integrated out analytically before nested sampling, then drawn back.

A sensor model's reading is ``N(d_B + (d_W - d_B) f, sigma)`` (:mod:`ground.science.sensor`).
Two of its parameters enter the likelihood so simply that their integral over a uniform prior is
a closed form, and nested sampling (:func:`ground.science.nested.run_nested`) is given that
*collapsed* likelihood, one dimension fewer, with the same evidence:

* a level (:class:`LevelCollapsed`): the prediction is linear in ``d_W`` (and in ``d_B``),
  ``mu_j = a_j + x g_j`` with ``x = d_W``, ``a_j = d_B (1 - f_j)``, ``g_j = f_j`` (for ``x =
  d_B``: ``a_j = d_W f_j``, ``g_j = 1 - f_j``), so for the other parameters fixed the likelihood
  is a Gaussian in ``x`` of mean ``m = sum e g / sum g^2`` and sd ``s = sigma / sqrt(sum g^2)``
  (``e_j = d_j - a_j``), and its integral over the prior ``[lo, hi]`` is

      (2 pi)^(-n/2) sigma^-n exp(-S_min / (2 sigma^2)) sqrt(2 pi) s [Phi((hi - m)/s) -
      Phi((lo - m)/s)] / (hi - lo),     S_min = sum e^2 - (sum e g)^2 / sum g^2

  (``sum g^2 = 0``, no reading sees the level: the integrand does not depend on ``x`` and the
  integral is the likelihood itself).  This removes the funnel a free white level makes with the
  shape: a contrast ``d_W - d_B`` near 0 lets any shape fit, and such a cone is what the
  sampler's ellipsoids cover worst (measured on 20 readings of a calibrating mission: 0.3-0.4
  million likelihood calls for nested sampling with 400 live points, against 0.6-2.4 million
  with ``d_W`` sampled);
* the noise sd (:class:`NoiseCollapsed`), when no level is inferred: the likelihood depends on
  ``sigma`` only through the residual sum of squares ``S``; with ``k = (n - 1)/2`` and ``u =
  S / (2 sigma^2)`` its integral over ``[a, b]`` is ``(2 pi)^(-n/2) Gamma(k) (S/2)^(-k)
  [P(k, S/(2a^2)) - P(k, S/(2b^2))] / (2 (b - a))`` (``P`` the regularized lower incomplete
  gamma function; ``n = 1``: ``E1(S/(2b^2)) - E1(S/(2a^2))``, the exponential integral).

After the run, every weighted point is completed with a draw of the collapsed parameter from its
exact conditional posterior (:meth:`Collapsed.complete`: a truncated normal for a level, a
truncated gamma in ``u`` for the noise sd), so the weighted points are exact posterior samples of
every parameter.

Both likelihoods come from additive per-reading statistics (``screen_stats``), and the
statistics of part of the readings bound ``ln L`` from above (each unseen reading contributes at
most ``-ln(sigma sqrt(2 pi))``), which nested sampling uses to reject proposals on a few readings
(``log_likelihood_from_stats``).  ``n`` above is the number of readings.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import log_ndtr, ndtr, ndtri

from ground.science.models import Data, Model

__all__ = ["Collapsed", "LevelCollapsed", "LevelNoiseCollapsed", "NoiseCollapsed", "collapsed"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_CHUNK = 1 << 18  # hypotheses x readings at once


def collapsed(model: Model) -> Collapsed | None:
    """The collapsed likelihood nested sampling should use for ``model``: its white level
    integrated out if inferred, else its black level, else its noise sd; None when the model
    has no inferred level or noise sd (no sensor model, or only a footprint inferred)."""
    s = model.sensor
    if s is None or type(model).log_likelihood is not Model.log_likelihood:
        return None
    inferred = set(s.inferred)
    for name in ("d_white", "d_black"):
        if name in inferred:
            if "sigma" in inferred:
                return LevelNoiseCollapsed(model, name)
            return LevelCollapsed(model, name)
    if "sigma" in inferred:
        return NoiseCollapsed(model)
    return None


class Collapsed:
    """A model's likelihood with parameter ``name`` integrated over its uniform prior.

    The :class:`ground.science.nested.Likelihood` interface over the model's other
    parameters (``ndim``, ``names``, ``from_unit``, ``log_likelihood``), the staged-screening
    one (``screen_stats``, ``log_likelihood_from_stats``, ``residuals2``) and :meth:`complete`.
    """

    screens_by_stats = True

    def __init__(self, model: Model, name: str) -> None:
        self.model = model
        self.name = name
        self.index = model.names.index(name)
        prior = model.params[self.index]
        self.lo, self.hi = float(prior.low), float(prior.high)

    @property
    def ndim(self) -> int:
        return self.model.ndim - 1

    @property
    def names(self) -> list[str]:
        return [n for i, n in enumerate(self.model.names) if i != self.index]

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """The prior transform of the model's other parameters, (n, ndim)."""
        u = np.atleast_2d(np.asarray(u, dtype=float))
        return np.delete(self.model.from_unit(np.insert(u, self.index, 0.5, axis=1)),
                         self.index, axis=1)

    def full(self, theta: np.ndarray, value: np.ndarray | float) -> np.ndarray:
        """``theta`` (n, ndim) with the collapsed parameter set to ``value``: (n, ndim + 1)."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        return np.insert(theta, self.index, value, axis=1)

    def residuals2(self, theta: np.ndarray, data: Data) -> np.ndarray:
        """The model's squared residuals (n, m) with the collapsed parameter at its prior's
        middle (used only to rank readings for screening)."""
        return self.model.residuals2(self.full(theta, 0.5 * (self.lo + self.hi)), data)

    def screen_stats(self, theta: np.ndarray, data: Data) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def log_likelihood_from_stats(self, theta: np.ndarray, stats: np.ndarray, m: int,
                                  bound: bool = False) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def log_likelihood(self, theta: np.ndarray, data: Data) -> np.ndarray:
        """The collapsed ``ln L`` (nats), shape (n,)."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        if len(data) == 0:
            return np.zeros(len(theta))
        return self.log_likelihood_from_stats(theta, self.screen_stats(theta, data), len(data))

    def complete(self, theta: np.ndarray, data: Data, rng: np.random.Generator
                 ) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


class LevelCollapsed(Collapsed):
    """The white (or black) level integrated out: a truncated Gaussian integral (module doc)."""

    def _linear(self, full: np.ndarray, data: Data) -> tuple[np.ndarray, np.ndarray]:
        """(e, g), each (n, m): readings minus the part not multiplied by the level, and the
        level's coefficient per reading; ``full``: the model's parameters (n, ndim + 1), the
        level's own column ignored."""
        f = self.model.white_fraction(full, data.x, data.y, data.known_f)
        dw, db, _, _ = self.model.sensor_values(full)
        if self.name == "d_white":
            e = data.value - db * (1.0 - f)
            return e, f
        e = data.value - dw * f
        f = 1.0 - f
        return e, f

    def screen_stats(self, theta: np.ndarray, data: Data) -> np.ndarray:
        """``(sum g^2, sum e g, sum e^2)`` per hypothesis, (n, 3)."""
        return self.stats_of_full(self.full(theta, 0.0), data)

    def stats_of_full(self, full: np.ndarray, data: Data) -> np.ndarray:
        """:meth:`screen_stats` of the model's parameter vectors ``full`` (n, ndim + 1), the
        level's column ignored (so that a caller holding them skips a copy)."""
        out = np.empty((len(full), 3))
        step = max(1, _CHUNK // max(len(data), 1))
        for i in range(0, len(full), step):
            e, g = self._linear(full[i : i + step], data)
            out[i : i + step, 0] = np.einsum("ij,ij->i", g, g)
            out[i : i + step, 1] = np.einsum("ij,ij->i", e, g)
            out[i : i + step, 2] = np.einsum("ij,ij->i", e, e)
        return out

    def _sigma(self, theta: np.ndarray) -> np.ndarray:
        sig = self.model.sensor_values(self.full(theta, 0.0))[2]
        return np.broadcast_to(np.asarray(sig, dtype=float).reshape(-1) if np.ndim(sig)
                               else np.asarray(sig, dtype=float), (len(theta),))

    def _gaussian(self, stats: np.ndarray, sig: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(mean, sd, S_min, flat) of the level's Gaussian factor; ``flat``: no reading sees
        the level (its sd is beyond 1e6 prior widths)."""
        gg, eg, ee = stats[:, 0], stats[:, 1], stats[:, 2]
        flat = gg * (1e6 * (self.hi - self.lo)) ** 2 <= sig * sig
        gs = np.where(flat, 1.0, gg)
        mean = eg / gs
        s_min = np.where(flat, ee, np.maximum(ee - eg * mean, 0.0))
        return mean, sig / np.sqrt(gs), s_min, flat

    def log_likelihood_from_stats(self, theta: np.ndarray, stats: np.ndarray, m: int,
                                  bound: bool = False) -> np.ndarray:
        """The collapsed ``ln L`` (n,) of ``m`` readings from their statistics; ``bound``: a
        cheap upper bound, valid for the statistics of any part of the readings."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        stats = np.atleast_2d(np.asarray(stats, dtype=float))
        sig = self._sigma(theta)
        mean, sd, s_min, flat = self._gaussian(stats, sig)
        ll = -m * (np.log(sig) + _LOG_SQRT_2PI) - 0.5 * s_min / (sig * sig)
        if bound:
            # the cheap bound: the level's Gaussian factor integrates to at most
            # min(hi - lo, sqrt(2 pi) sd) over the prior
            cap = np.minimum(_LOG_SQRT_2PI + np.log(sd) - math.log(self.hi - self.lo), 0.0)
            return ll + np.where(flat, 0.0, cap)
        a = (self.lo - mean) / sd
        b = (self.hi - mean) / sd
        upper = a > 0  # both ends above the mean: the difference of the upper tails is stable
        big = np.where(upper, log_ndtr(-a), log_ndtr(b))
        small = np.where(upper, log_ndtr(-b), log_ndtr(a))
        with np.errstate(divide="ignore"):
            log_mass = big + np.log1p(-np.exp(np.minimum(small - big, 0.0)))
            level = _LOG_SQRT_2PI + np.log(sd) + log_mass - math.log(self.hi - self.lo)
        return ll + np.where(flat, 0.0, level)

    def complete(self, theta: np.ndarray, data: Data, rng: np.random.Generator) -> np.ndarray:
        """``theta`` (n, ndim) completed with one draw each of the level from its conditional
        posterior, the Gaussian factor truncated to the prior (uniform where flat)."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        p = rng.random(len(theta))
        if len(data) == 0:
            return self.full(theta, self.lo + p * (self.hi - self.lo))
        mean, sd, _, flat = self._gaussian(self.screen_stats(theta, data), self._sigma(theta))
        a = (self.lo - mean) / sd
        b = (self.hi - mean) / sd
        upper = a > 0
        # invert the CDF on the side of the mean where the mass is (no cancellation)
        sa, sb = np.where(upper, -b, a), np.where(upper, -a, b)
        pa, pb = ndtr(sa), ndtr(sb)
        ok = pb > 1e-300
        z = ndtri(np.clip(pa + p * (pb - pa), 1e-300, 1.0))
        x = np.where(upper, mean - sd * z, mean + sd * z)
        # both ends more than 37 sd from the mean: the mass hugs the nearer end, exponentially
        tail = ~ok
        if tail.any():
            near = np.where(upper, self.lo, self.hi)[tail]
            rate = np.abs(near - mean[tail]) / sd[tail] ** 2
            x[tail] = near + np.where(upper[tail], 1.0, -1.0) * (-np.log1p(-p[tail]) / rate)
        x = np.where(flat, self.lo + p * (self.hi - self.lo), x)
        return self.full(theta, np.clip(x, self.lo, self.hi))


class NoiseCollapsed(Collapsed):
    """The noise sd integrated out: an incomplete gamma function (module doc)."""

    def __init__(self, model: Model) -> None:
        super().__init__(model, "sigma")

    def screen_stats(self, theta: np.ndarray, data: Data) -> np.ndarray:
        """The residual sum of squares per hypothesis, (n, 1) (the noise sd does not enter)."""
        return self.model.residual_ss(self.full(theta, 1.0), data)[:, None]

    def residuals2(self, theta: np.ndarray, data: Data) -> np.ndarray:
        return self.model.residuals2(self.full(theta, 1.0), data)

    def _terms(self, s: np.ndarray, m: int) -> tuple[float, np.ndarray, np.ndarray]:
        s = np.maximum(s, 1e-300)
        return 0.5 * (m - 1), s / (2.0 * self.lo * self.lo), s / (2.0 * self.hi * self.hi)

    def log_likelihood_from_stats(self, theta: np.ndarray, stats: np.ndarray, m: int,
                                  bound: bool = False) -> np.ndarray:
        """The collapsed ``ln L`` (n,) of ``m`` readings from their residual sum of squares;
        ``bound``: for the sum over any part of them, the cheaper upper bound with the
        noise-sd integral over all of ``(0, inf)``, ``(2 pi)^(-m/2) Gamma(k) (S/2)^(-k) /
        (2 (b - a))`` (the integrand decreases with S)."""
        from scipy.special import exp1, gammainc, gammaincc, gammaln

        s = np.asarray(stats, dtype=float)[:, 0]
        k, ua, ub = self._terms(s, m)
        const = -m * _LOG_SQRT_2PI - math.log(2.0 * (self.hi - self.lo))
        with np.errstate(divide="ignore"):
            if m == 1:
                return const + np.log(np.maximum(exp1(ub) - exp1(ua), 0.0))
            log_s = np.log(0.5 * np.maximum(s, 1e-300))
            if bound:
                return const + gammaln(k) - k * log_s
            upper = ub > k  # both ends in the upper tail: difference of the upper functions
            q_b = gammaincc(k, ub)
            diff = np.where(upper, q_b - gammaincc(k, ua), gammainc(k, ua) - gammainc(k, ub))
            log_diff = np.log(np.maximum(diff, 0.0))
            # far in the tail Q(k, u_b) underflows: its asymptotic series (u_a >> u_b there)
            tiny = upper & (q_b < 1e-290)
            if tiny.any():
                x = ub[tiny]
                log_diff[tiny] = ((k - 1.0) * np.log(x) - x - gammaln(k)
                                  + np.log1p((k - 1.0) / x + (k - 1.0) * (k - 2.0) / (x * x)))
            return const - k * log_s + gammaln(k) + log_diff

    def complete(self, theta: np.ndarray, data: Data, rng: np.random.Generator) -> np.ndarray:
        """``theta`` (n, ndim) completed with one draw each of ``sigma`` from its conditional:
        ``u = S / (2 sigma^2) ~ Gamma(k, 1)`` truncated to ``[S/(2b^2), S/(2a^2)]``."""
        from scipy.special import gammainc, gammaincc, gammainccinv, gammaincinv

        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        m = len(data)
        p = rng.random(len(theta))
        if m == 0:
            return self.full(theta, self.lo + p * (self.hi - self.lo))
        s = self.model.residual_ss(self.full(theta, 1.0), data)
        if m == 1:  # u-density ~ exp(-u) / u: invert its CDF in log sigma numerically
            grid = np.linspace(math.log(self.lo), math.log(self.hi), 513)
            sg = np.exp(grid)[None, :]
            logd = -0.5 * s[:, None] / (sg * sg)  # density in log sigma, up to a constant
            cdf = np.cumsum(np.exp(logd - logd.max(axis=1, keepdims=True)), axis=1)
            cdf /= cdf[:, -1:]
            j = (cdf < p[:, None]).sum(axis=1)
            return self.full(theta, np.exp(grid[np.minimum(j, len(grid) - 1)]))
        k, ua, ub = self._terms(s, m)
        upper = ub > k
        u = np.empty(len(theta))
        qa, qb = gammaincc(k, ua[upper]), gammaincc(k, ub[upper])
        ok = qb > 1e-290
        uu = np.empty(int(upper.sum()))
        uu[ok] = gammainccinv(k, qa[ok] + p[upper][ok] * (qb[ok] - qa[ok]))
        # an underflowed tail is exponential beyond u_b to first order
        uu[~ok] = ub[upper][~ok] - np.log1p(-p[upper][~ok])
        u[upper] = uu
        lo, hi = gammainc(k, ub[~upper]), gammainc(k, ua[~upper])
        u[~upper] = gammaincinv(k, lo + p[~upper] * (hi - lo))
        u = np.clip(u, ub, ua)
        return self.full(theta, np.sqrt(s / (2.0 * u)))


_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(24)
_WIDTHS = 9.0


class LevelNoiseCollapsed(Collapsed):
    """A level and the noise sd both integrated out (the calibrating sensor's case).

    For fixed other parameters the level's integral is the truncated Gaussian of
    :class:`LevelCollapsed`, whose bracket ``Phi((hi - m)/s) - Phi((lo - m)/s)`` depends on
    ``sigma`` (``s = sigma / sqrt(sum g^2)``), so the noise-sd integral that remains,

        (2 pi)^(-n/2) sqrt(2 pi) / (sqrt(sum g^2) (hi - lo) (b - a))
            int_a^b sigma^-(n-1) exp(-S_min / (2 sigma^2)) [Phi(..) - Phi(..)] dsigma,

    is done by 24-point Gauss-Legendre quadrature in ``ln sigma`` over the window where the
    integrand lives: 9 of its widths ``1/sqrt(2(n - 2))`` around its peak ``sigma^2 = S_min /
    (n - 2)``, or from the prior bound the peak lies beyond, clipped to ``[a, b]`` (the
    integrand is smooth there, so the rule's error is far below 1e-8 relative).  Where no reading
    sees the level the bracket is replaced by the prior width and the integrand is
    ``sigma^-n exp(-sum e^2 / (2 sigma^2))``.  :meth:`complete` draws ``sigma`` from its
    marginal by rejection (proposal: the truncated gamma without the bracket, accepted with
    probability the bracket, which is at most 1), then the level from its truncated normal.
    """

    def __init__(self, model: Model, level: str) -> None:
        super().__init__(model, level)
        self.level = LevelCollapsed(model, level)
        self.noise = NoiseCollapsed(model)
        self.sigma_index = model.names.index("sigma")
        self.a, self.b = self.noise.lo, self.noise.hi
        self.keep = [i for i in range(model.ndim) if i not in (self.index, self.sigma_index)]
        self._uniform = None  # (low, width) of the other parameters under the uniform prior
        if type(model).from_unit is Model.from_unit:
            self._uniform = (model.low[self.keep], (model.high - model.low)[self.keep])

    @property
    def ndim(self) -> int:
        return self.model.ndim - 2

    @property
    def names(self) -> list[str]:
        return [self.model.names[i] for i in self.keep]

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        u = np.atleast_2d(np.asarray(u, dtype=float))
        if self._uniform is not None:  # Model.from_unit's own arithmetic, on these columns
            low, width = self._uniform
            return low + u * width
        full = np.full((len(u), self.model.ndim), 0.5)
        full[:, self.keep] = u
        return self.model.from_unit(full)[:, self.keep]

    def full2(self, theta: np.ndarray, level: np.ndarray | float, sigma: np.ndarray | float
              ) -> np.ndarray:
        """``theta`` (n, ndim) with the level and the noise sd inserted: the model's."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        full = np.empty((len(theta), self.model.ndim))
        full[:, self.keep] = theta
        full[:, self.index] = level
        full[:, self.sigma_index] = sigma
        return full

    def residuals2(self, theta: np.ndarray, data: Data) -> np.ndarray:
        return self.model.residuals2(self.full2(theta, 0.5 * (self.lo + self.hi), 1.0), data)

    def screen_stats(self, theta: np.ndarray, data: Data) -> np.ndarray:
        """``(sum g^2, sum e g, sum e^2)`` per hypothesis, (n, 3) (see :class:`LevelCollapsed`)."""
        return self.level.stats_of_full(self.full2(theta, 0.0, 1.0), data)

    def _shape(self, stats: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(sum g^2 with flat rows set to 1, mean of the level, S_min) and flat rows."""
        gg, eg, ee = stats[:, 0], stats[:, 1], stats[:, 2]
        flat = gg * (1e6 * (self.hi - self.lo)) ** 2 <= self.a * self.a
        gs = np.where(flat, 1.0, gg)
        mean = eg / gs
        s_min = np.where(flat, ee, np.maximum(ee - eg * mean, 0.0))
        return np.stack([gs, mean, s_min]), flat  # type: ignore[return-value]

    def _bracket(self, sigma: np.ndarray, gs: np.ndarray, mean: np.ndarray) -> np.ndarray:
        """ln[Phi((hi - m)/s) - Phi((lo - m)/s)], ``s = sigma / sqrt(gs)``, elementwise."""
        root = np.sqrt(gs) / sigma
        a = (self.lo - mean) * root
        b = (self.hi - mean) * root
        upper = a > 0  # both ends above the mean: the upper tails, without cancellation
        # Phi(b) - Phi(a) = Phi(-a) - Phi(-b): with both ends above the mean, the mirrored ends
        lo_end = np.where(upper, -b, a)
        hi_end = np.where(upper, -a, b)
        diff = ndtr(hi_end) - ndtr(lo_end)
        with np.errstate(divide="ignore"):
            out = np.log(diff)
        tiny = diff < 1e-250  # far out in a tail: in logs
        if tiny.any():
            big = log_ndtr(hi_end[tiny])
            small = log_ndtr(lo_end[tiny])
            with np.errstate(divide="ignore"):
                out[tiny] = big + np.log1p(-np.exp(np.minimum(small - big, 0.0)))
        return out

    def _window(self, s: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[lo, hi] in ln sigma where ``exp(-p t - s e^{-2t} / 2)`` lives, within the prior."""
        la, lb = math.log(self.a), math.log(self.b)
        pp = np.maximum(p, 1e-9)
        peak = 0.5 * np.log(np.maximum(s, 1e-300) / pp)
        width = _WIDTHS / np.sqrt(2.0 * pp)
        # beyond a bound the integrand falls away from it at the rate of its slope there
        slope_b = np.maximum(s / self.b**2 - p, 1e-12)
        slope_a = np.maximum(p - s / self.a**2, 1e-12)
        lo = np.where(peak >= lb, lb - width - 40.0 / slope_b,
                      np.where(peak <= la, la, peak - width))
        hi = np.where(peak >= lb, lb, np.where(peak <= la, la + width + 40.0 / slope_a,
                                               peak + width))
        lo = np.clip(lo, la, lb)
        hi = np.clip(hi, la, lb)
        return lo, np.maximum(hi, lo + 1e-12)

    def log_likelihood_from_stats(self, theta: np.ndarray, stats: np.ndarray, m: int,
                                  bound: bool = False) -> np.ndarray:
        """The collapsed ``ln L`` (n,) of ``m`` readings from their statistics (quadrature);
        ``bound``: for the statistics of any part of them, the upper bound with the bracket at
        1 and the noise-sd integral over ``(0, inf)``."""
        from scipy.special import gammaln

        stats = np.atleast_2d(np.asarray(stats, dtype=float))
        (gs, mean, s_min), flat = self._shape(stats)
        const = -m * _LOG_SQRT_2PI - math.log(self.b - self.a)
        if bound and m >= 2:
            k = 0.5 * (m - 1)
            return (const - math.log(2.0) + gammaln(k)
                    - k * np.log(0.5 * np.maximum(s_min, 1e-300)))
        p = np.where(flat, m - 1.0, m - 2.0)
        lo, hi = self._window(s_min, p)
        half = 0.5 * (hi - lo)
        t = (0.5 * (hi + lo))[:, None] + half[:, None] * _GL_NODES[None, :]  # ln sigma
        log_f = -p[:, None] * t - 0.5 * s_min[:, None] * np.exp(-2.0 * t)
        # the bracket only matters where the level's Gaussian reaches a prior bound within
        # 7.5 sds at the window's largest sigma (it is 1 to 1e-13 elsewhere)
        reach = np.minimum(mean - self.lo, self.hi - mean) * np.sqrt(gs) / np.exp(hi)
        nf = ~flat & (reach < 7.5)
        if nf.any():
            log_f[nf] += self._bracket(np.exp(t[nf]), gs[nf, None], mean[nf, None])
        top = log_f.max(axis=1, keepdims=True)
        top = np.where(np.isfinite(top), top, 0.0)
        with np.errstate(divide="ignore"):
            log_int = (top[:, 0] + np.log(half)
                       + np.log(np.exp(log_f - top) @ _GL_WEIGHTS))
        level = np.where(flat, 0.0, _LOG_SQRT_2PI - 0.5 * np.log(gs)
                         - math.log(self.hi - self.lo))
        return const + level + log_int

    def complete(self, theta: np.ndarray, data: Data, rng: np.random.Generator) -> np.ndarray:
        """``theta`` (n, ndim) completed with draws of the noise sd (its marginal, by
        rejection: at most 64 rounds, then the proposal itself for the few left, whose bracket
        is then below 1/64 on average) and of the level (its truncated normal given that sd)."""
        from scipy.special import gammainc, gammaincinv

        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        n, m = len(theta), len(data)
        if m == 0:
            p = rng.random((2, n))
            return self.full2(theta, self.lo + p[0] * (self.hi - self.lo),
                              self.a + p[1] * (self.b - self.a))
        (gs, mean, s_min), flat = self._shape(self.screen_stats(theta, data))
        s_min = np.maximum(s_min, 1e-300)
        kk = 0.5 * np.where(flat, m - 1.0, m - 2.0)  # the proposal: u ~ Gamma(kk) truncated
        sigma = np.empty(n)
        todo = np.arange(n)
        for _ in range(64):
            if not len(todo):
                break
            s, k = s_min[todo], kk[todo]
            ua, ub = s / (2.0 * self.a**2), s / (2.0 * self.b**2)
            lo_p, hi_p = gammainc(np.maximum(k, 1e-9), ub), gammainc(np.maximum(k, 1e-9), ua)
            u = gammaincinv(np.maximum(k, 1e-9),
                            lo_p + rng.random(len(todo)) * (hi_p - lo_p))
            cand = np.sqrt(s / (2.0 * np.clip(u, ub, ua)))
            bad = ~np.isfinite(cand) | (hi_p - lo_p <= 0)
            cand[bad] = self.a + rng.random(int(bad.sum())) * (self.b - self.a)
            accept = np.ones(len(todo), bool)
            nf = ~flat[todo]
            if nf.any():
                log_acc = self._bracket(cand[nf], gs[todo][nf], mean[todo][nf])
                accept[nf] = np.log(rng.random(int(nf.sum()))) < log_acc
            sigma[todo[accept]] = cand[accept]
            left = todo[~accept]
            sigma[left] = cand[~accept]  # kept if the rounds run out
            todo = left
        sd = sigma / np.sqrt(gs)
        level = np.clip(self._normal(mean, sd, rng), self.lo, self.hi)
        level = np.where(flat, self.lo + rng.random(n) * (self.hi - self.lo), level)
        return self.full2(theta, level, np.clip(sigma, self.a, self.b))

    def _normal(self, mean: np.ndarray, sd: np.ndarray, rng: np.random.Generator
                ) -> np.ndarray:
        """One draw each from N(mean, sd) truncated to the level's prior."""
        p = rng.random(len(mean))
        a = (self.lo - mean) / sd
        b = (self.hi - mean) / sd
        upper = a > 0
        sa, sb = np.where(upper, -b, a), np.where(upper, -a, b)
        pa, pb = ndtr(sa), ndtr(sb)
        z = ndtri(np.clip(pa + p * (pb - pa), 1e-300, 1.0))
        x = np.where(upper, mean - sd * z, mean + sd * z)
        tail = pb <= 1e-300
        if tail.any():
            near = np.where(upper, self.lo, self.hi)[tail]
            rate = np.abs(near - mean[tail]) / sd[tail] ** 2
            x[tail] = near + np.where(upper[tail], 1.0, -1.0) * (-np.log1p(-p[tail]) / rate)
        return x
