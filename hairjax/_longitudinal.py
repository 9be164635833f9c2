"""Longitudinal lobes M_p(theta_i, theta_o) (docs/theory.md §6; the peers' variants: docs/models.md).

All lobes take sines and cosines of the two inclinations (both directions pointing away from
the fiber, so the specular cone is theta_i = -theta_o) and a variance ``v``.

- ``"exact"``: d'Eon et al. 2011,
  M(v) = csch(1/v) / (2v) exp(-sin t_i sin t_o / v) I0(cos t_i cos t_o / v), normalised so that
  the integral of M cos(t_i) d t_i is 1. Evaluated in log space:
  log M = -log v - log1p(-e^{-2/v}) - (1 - cos(t_i + t_o)) / v + log i0e(cos t_i cos t_o / v),
  with 1 - cos(t_i + t_o) computed without cancellation. Finite for v down to 1e-6 in
  float32 (I0 and sinh alone overflow below v ~ 0.011).
- ``"pbrt"``: pbrt-v3's Mp: a 10-term power series for I0 and, for x > 12, its asymptotic
  log I0 whose 1/(8x) correction is halved; direct form for v > 0.1. Up to 2 % off.
- ``"mitsuba"``: Mitsuba 3's mp, the same with an 11-term series.
- ``"gaussian"``: Marschner 2003, a Gaussian of width sqrt(v) in theta_h = (t_i + t_o) / 2
  (see :func:`gaussian_mp` for its normalisation).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import i0e, i1e

from ._safe import PI, safe_sqrt

BESSEL_MODES = ("exact", "pbrt", "mitsuba")
LONGITUDINAL = BESSEL_MODES + ("gaussian",)


def longitudinal_variance(beta_m):
    """pbrt/Chiang's map from longitudinal roughness beta_m in (0, 1] to the variance v_0.

    v_0 = (0.726 beta_m + 0.812 beta_m^2 + 3.7 beta_m^20)^2 (Chiang et al. 2016, eq. 7);
    the TT lobe uses v_0 / 4 and TRT and beyond 4 v_0.
    """
    b2 = beta_m * beta_m
    b4 = b2 * b2
    b20 = b4 * b4 * b4 * b4 * b4
    return jnp.square(0.726 * beta_m + 0.812 * b2 + 3.7 * b20)


def lobe_variance_factor(p: int) -> float:
    """v_p / v_0: 1 for R, 1/4 for TT, 4 for TRT and every higher path (pbrt)."""
    return (1.0, 0.25)[p] if p < 2 else 4.0


TILT_MULTIPLE = (-2, 1, 4)  # theta_o rotation per lobe, in units of alpha (pbrt / Mitsuba)


def tilted_with_derivative(p: int, sin_theta, cos_theta, alpha):
    """sin and |cos| of theta + k_p alpha (k = (-2, 1, 4) for R, TT, TRT), and their alpha-derivatives.

    d sin / d alpha = k cos (signed), d |cos| / d alpha = -k sign(cos) sin. Lobes beyond TRT
    are not tilted: (sin, cos, None, None).
    """
    if p >= len(TILT_MULTIPLE):
        return sin_theta, cos_theta, None, None
    k = TILT_MULTIPLE[p]
    sin_ka, cos_ka = jnp.sin(k * alpha), jnp.cos(k * alpha)
    sin_t = sin_theta * cos_ka + cos_theta * sin_ka
    cos_t = cos_theta * cos_ka - sin_theta * sin_ka
    return sin_t, jnp.abs(cos_t), k * cos_t, -k * jnp.sign(cos_t) * sin_t


def tilted(p: int, sin_theta, cos_theta, alpha):
    """sin and |cos| of theta + k_p alpha, k = (-2, 1, 4) for R, TT, TRT, 0 beyond (pbrt)."""
    return tilted_with_derivative(p, sin_theta, cos_theta, alpha)[:2]


def one_minus_cos_sum(sin_theta_i, cos_theta_i, sin_theta_o, cos_theta_o):
    """1 - cos(t_i + t_o) = 2 sin^2((t_i + t_o) / 2), without cancellation near 0."""
    c = cos_theta_i * cos_theta_o - sin_theta_i * sin_theta_o
    s = sin_theta_i * cos_theta_o + cos_theta_i * sin_theta_o
    return jnp.where(c > 0, s * s / (1.0 + jnp.maximum(c, 0.0)), 1.0 - c)


_LOG_I0E_SPLIT = 3.0  # the two float32 pieces of log_i0e meet here


def _log_i0e_reference(x):
    """log(e^{-x} I0(x)) in float64 NumPy (Cephes' I0 below 700, the asymptotic series above)."""
    x = np.asarray(x, dtype=np.float64)
    small = x <= 700.0
    xs = np.where(small, x, 1.0)
    xl = np.where(small, 700.0, x)
    t = 1.0 / xl
    # log(1 + sum_k ((2k-1)!!)^2 / (k! 8^k) t^k): ten terms are exact to 1e-30 for x > 700.
    series, term = 1.0, 1.0
    for k in range(1, 11):
        term = term * (2 * k - 1) ** 2 / (8.0 * k) * t
        series = series + term
    return np.where(small, np.log(np.i0(xs)) - xs, -0.5 * np.log(2.0 * np.pi * xl) + np.log(series))


@functools.lru_cache(maxsize=None)
def _log_i0e_coefficients(degree: int = 10):
    """Monomial coefficients of the two pieces of the float32 :func:`log_i0e`.

    Below the split, log I0(x) as a polynomial in y = x^2 / 4 on [0, split^2 / 4]; above it,
    log i0e(x) + log(2 pi x) / 2 as a polynomial in t = 1 / x on [0, 1 / split]. Least-squares
    fits at Chebyshev nodes, made once in float64 NumPy (as :func:`hairjax._safe.atan2`'s).
    The fits are good to 6e-8; evaluated in float32 the max |error| against scipy is 5e-7
    (jax's float32 i0e: 4e-7), the rounding of log(2 pi x) (tests/test_bcsdf.py).
    """

    def fit(lo, hi, fn):
        k = np.arange(8 * (degree + 1))
        z = lo + 0.5 * (hi - lo) * (1.0 - np.cos(np.pi * (k + 0.5) / k.size))
        c = np.polynomial.polynomial.polyfit(z / hi, fn(z), degree)  # fit on [0, 1], rescale
        return tuple(float(ck / hi**i) for i, ck in enumerate(c))

    y_max, t_max = 0.25 * _LOG_I0E_SPLIT**2, 1.0 / _LOG_I0E_SPLIT
    small = fit(0.0, y_max, lambda y: _log_i0e_reference(2.0 * np.sqrt(y)) + 2.0 * np.sqrt(y))
    large = fit(
        0.0,
        t_max,
        lambda t: (
            _log_i0e_reference(1.0 / np.maximum(t, 1e-300))
            + 0.5 * np.log(2.0 * np.pi / np.maximum(t, 1e-300))
        ),
    )
    return small, large


def _horner(coefficients, z):
    """sum_k c_k z^k and its derivative sum_k k c_k z^(k-1), in one pass."""
    value, slope = 0.0, 0.0
    for c in reversed(coefficients):
        slope = slope * z + value
        value = value * z + c
    return value, slope


def _log_i0e_and_slope(x):
    """log i0e(x) and d/dx log i0e(x) = I1(x) / I0(x) - 1, for x >= 0."""
    if jnp.result_type(x) == jnp.float64:
        i0 = i0e(x)
        return jnp.log(i0), i1e(x) / i0 - 1.0
    small, large = _log_i0e_coefficients()
    xs = jnp.minimum(x, _LOG_I0E_SPLIT)
    xl = jnp.maximum(x, _LOG_I0E_SPLIT)
    p_s, dp_s = _horner(small, 0.25 * xs * xs)
    t = 1.0 / xl
    p_l, dp_l = _horner(large, t)
    use_small = x <= _LOG_I0E_SPLIT
    value = jnp.where(use_small, p_s - xs, p_l - 0.5 * jnp.log((2.0 * PI) * xl))
    slope = jnp.where(use_small, 0.5 * xs * dp_s - 1.0, -t * (t * dp_l + 0.5))
    return value, slope


@jax.custom_jvp
def log_i0e(x):
    """log(e^{-x} I0(x)) for x >= 0, finite with finite derivatives for every x >= 0.

    float64: jax.scipy's i0e (Cephes' Chebyshev series, 30 + 25 terms, both evaluated under
    ``where``) and i1e for the derivative. float32: two degree-10 polynomials
    (:func:`_log_i0e_coefficients`), about a third of the arithmetic. The derivative is
    written out (custom JVP) so that reverse mode keeps one array per lobe rather than every
    Horner partial sum.
    """
    return _log_i0e_and_slope(x)[0]


@log_i0e.defjvp
def _log_i0e_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    value, slope = _log_i0e_and_slope(x)
    return value, slope * dx


def _log_mp_exact_parts(v, sin_theta_i, cos_theta_i, sin_theta_o, cos_theta_o):
    """log M and the pieces of its derivative: (log M, d log M / dv, I1(x) / I0(x) / v)."""
    inv_v = 1.0 / v
    x = cos_theta_i * cos_theta_o * inv_v
    u = one_minus_cos_sum(sin_theta_i, cos_theta_i, sin_theta_o, cos_theta_o)
    log_i0, slope = _log_i0e_and_slope(x)
    e = jnp.exp(-2.0 * inv_v)
    value = -jnp.log(v) - jnp.log1p(-e) - u * inv_v + log_i0
    # d/dv: -1/v + (2/v^2) e / (1 - e) + u / v^2 - L'(x) x / v, with e = exp(-2/v).
    d_v = inv_v * (-1.0 + 2.0 * inv_v * e / -jnp.expm1(-2.0 * inv_v) + u * inv_v - slope * x)
    return value, d_v, (1.0 + slope) * inv_v


@jax.custom_jvp
def log_mp_exact(v, sin_theta_i, cos_theta_i, sin_theta_o, cos_theta_o):
    """log M_p of d'Eon et al. 2011 with the exact Bessel function, in log space.

    log M = -log v - log1p(-e^{-2/v}) - (1 - cos(t_i + t_o)) / v + L(x), x = cos t_i cos t_o / v,
    L = log i0e. Its derivative is written out (custom JVP):
    d log M = (d/dv) dv + (1 + L'(x)) (cos t_o dcos t_i + cos t_i dcos t_o) / v
              - (sin t_o dsin t_i + sin t_i dsin t_o) / v,
    so reverse mode keeps three arrays per lobe instead of every intermediate of the
    cancellation-free 1 - cos and of the Bessel function.
    """
    return _log_mp_exact_parts(v, sin_theta_i, cos_theta_i, sin_theta_o, cos_theta_o)[0]


@log_mp_exact.defjvp
def _log_mp_exact_jvp(primals, tangents):
    v, sin_i, cos_i, sin_o, cos_o = primals
    dv, dsin_i, dcos_i, dsin_o, dcos_o = tangents
    value, d_v, d_cos = _log_mp_exact_parts(*primals)
    inv_v = 1.0 / v
    tangent = d_v * dv + d_cos * (cos_o * dcos_i + cos_i * dcos_o) - inv_v * (sin_o * dsin_i + sin_i * dsin_o)
    return value, tangent


def _i0_series(x, terms: int):
    """I0(x) = sum_k (x^2 / 4)^k / (k!)^2, truncated after ``terms`` terms as pbrt/Mitsuba do."""
    val = 0.0
    x2i = 1.0
    ifact = 1
    i4 = 1
    for i in range(terms):
        if i > 1:
            ifact *= i
        val = val + x2i / float(i4 * ifact * ifact)
        x2i = x2i * x * x
        i4 *= 4
    return val


def _log_i0_compat(x, terms: int):
    """pbrt's LogI0: x + 0.5 (-log(2 pi) + log(1/x) + 1/(8x)) for x > 12, else log of the series."""
    big = x > 12.0
    xb = jnp.where(big, x, 13.0)
    xs = jnp.where(big, 0.0, x)
    asym = xb + 0.5 * (-jnp.log(2.0 * PI) + jnp.log(1.0 / xb) + 1.0 / (8.0 * xb))
    return jnp.where(big, asym, jnp.log(_i0_series(xs, terms)))


def mp_compat(v, sin_theta_i, cos_theta_i, sin_theta_o, cos_theta_o, *, terms: int):
    """pbrt-v3 / Mitsuba 3 Mp, branch for branch (docs/models.md).

    v <= 0.1: exp(LogI0(a) - b - 1/v + 0.6931 + log(1 / (2v))); else exp(-b) I0(a) / (2 v sinh(1/v)),
    a = cos t_i cos t_o / v, b = sin t_i sin t_o / v.
    """
    small = v <= 0.1
    vs = jnp.where(small, v, 1.0)
    vl = jnp.where(small, 1.0, v)
    a_s = cos_theta_i * cos_theta_o / vs
    b_s = sin_theta_i * sin_theta_o / vs
    m_small = jnp.exp(_log_i0_compat(a_s, terms) - b_s - 1.0 / vs + 0.6931 + jnp.log(1.0 / (2.0 * vs)))
    a_l = cos_theta_i * cos_theta_o / vl
    b_l = sin_theta_i * sin_theta_o / vl
    m_large = jnp.exp(-b_l) * _i0_series(a_l, terms) / (jnp.sinh(1.0 / vl) * 2.0 * vl)
    return jnp.where(small, m_small, m_large)


def mp(v, sin_theta_i, cos_theta_i, sin_theta_o, cos_theta_o, *, bessel: str = "exact"):
    """M_p for variance v, with the Bessel function chosen by ``bessel`` (see module doc)."""
    if bessel == "exact":
        return jnp.exp(log_mp_exact(v, sin_theta_i, cos_theta_i, sin_theta_o, cos_theta_o))
    if bessel == "pbrt":
        return mp_compat(v, sin_theta_i, cos_theta_i, sin_theta_o, cos_theta_o, terms=10)
    if bessel == "mitsuba":
        return mp_compat(v, sin_theta_i, cos_theta_i, sin_theta_o, cos_theta_o, terms=11)
    raise ValueError(f"bessel must be one of {BESSEL_MODES}, got {bessel!r}")


def gaussian_mp(v, sin_theta_i, cos_theta_i, sin_theta_o, cos_theta_o):
    """Marschner 2003's longitudinal lobe in the cosine-weighted bracket of :func:`hairjax.bcsdf`.

    Marschner's S = M(theta_h) N / cos^2(theta_d) with M a unit-area Gaussian of width
    beta = sqrt(v) in theta_h = (t_i + t_o) / 2 (zero on the specular cone). The bracket is
    S cos(t_i), so this returns g(beta; theta_h) cos(t_i) / cos^2(theta_d) with
    theta_d = (t_o - t_i) / 2. Tilt shifts enter through the rotated theta_o as in the other
    lobes. Not energy conserving (d'Eon et al. 2011): kept for comparison.
    """
    theta_i = jnp.arctan2(sin_theta_i, cos_theta_i)
    theta_o = jnp.arctan2(sin_theta_o, cos_theta_o)
    theta_h = 0.5 * (theta_i + theta_o)
    cos_theta_d = jnp.cos(0.5 * (theta_o - theta_i))
    g = jnp.exp(-0.5 * theta_h * theta_h / v) / jnp.sqrt(2.0 * PI * v)
    return g * cos_theta_i / (cos_theta_d * cos_theta_d)


def sample_cos_theta(v, u):
    """Sample cos of the angle to the cone axis for d'Eon's M (pbrt-v3/v4 Sample_f).

    cos = 1 + v log(u + (1 - u) e^{-2/v}), u clamped to >= 1e-5 as pbrt does; exact for the
    exact-Bessel lobe (its marginal in theta_i is M_p itself).
    """
    u = jnp.maximum(u, 1e-5)
    return 1.0 + v * jnp.log(u + (1.0 - u) * jnp.exp(-2.0 / v))


def cos_from_sin(sin_x):
    """cos x >= 0 from sin x (inclinations lie in [-pi/2, pi/2])."""
    return safe_sqrt(1.0 - sin_x * sin_x)


def longitudinal_terms(
    beta_m, alpha, sin_theta_o, cos_theta_o, sin_theta_i, cos_theta_i, *, p_max: int, longitudinal: str
):
    """[M_0, ..., M_{p_max-1}, M_residual], each of the samples' shape (no channel axis).

    Lobe p < p_max has the variance v_0 lobe_variance_factor(p) and theta_o tilted by
    k_p alpha (:func:`tilted`); the residual lobe has the variance of TRT and no tilt (pbrt).
    ``longitudinal``: one of :data:`LONGITUDINAL` (a Bessel mode of :func:`mp`, or
    "gaussian" for :func:`gaussian_mp`).
    """
    v0 = longitudinal_variance(beta_m)
    lobes = []
    for p in range(p_max + 1):
        v = v0 * lobe_variance_factor(p)
        if p < p_max:
            sin_o, cos_o = tilted(p, sin_theta_o, cos_theta_o, alpha)
        else:
            sin_o, cos_o = sin_theta_o, cos_theta_o
        if longitudinal == "gaussian":
            lobes.append(gaussian_mp(v, sin_theta_i, cos_theta_i, sin_o, cos_o))
        else:
            lobes.append(mp(v, sin_theta_i, cos_theta_i, sin_o, cos_o, bessel=longitudinal))
    return lobes
