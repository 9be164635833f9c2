"""Domain-safe elementary functions.

``jnp.where`` evaluates both branches, so a NaN or Inf in the branch that is not selected
still reaches the gradient (docs/stability.md). Every function here keeps the
dangerous operation away from its singular point: its argument is itself replaced by a
harmless value wherever the result is not used (``safe_div``, the atan2 forms), or the
derivative is written out (``safe_sqrt``'s custom JVP).

Convention at points where the true derivative is infinite (``sqrt`` at 0, ``asin`` at
+-1): the derivative returned is 0, i.e. the derivative of the constant continuation of the
function outside its domain. This is finite and documented in ``docs/conventions.md``.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

PI = 3.141592653589793
TWO_PI = 2.0 * PI
_TAN_PI_8 = 0.41421356237309503  # tan(pi/8): the reduced argument of atan lies in [-tan(pi/8), tan(pi/8)]


# Both functions below end in their expensive operation (sqrt, divide), with any select
# before it (docs/performance.md, Performance invariants: "expensive op last").


@jax.custom_jvp
def safe_sqrt(x):
    """sqrt(max(x, 0)) with a finite (zero) derivative at and below 0."""
    return jnp.sqrt(jnp.maximum(x, 0.0))


@safe_sqrt.defjvp
def _safe_sqrt_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    y = safe_sqrt(x)
    positive = x > 0
    # d sqrt(x) = dx / (2 sqrt(x)) for x > 0, and 0 at and below 0 (module doc).
    return y, jnp.where(positive, 0.5 / jnp.where(positive, y, 1.0), 0.0) * dx


def safe_div(a, b):
    """a / b, and 0 where b == 0 (with finite gradients there): (a or 0) / (b or 1)."""
    nonzero = b != 0
    return jnp.where(nonzero, a, 0.0) / jnp.where(nonzero, b, 1.0)


def _divisor_floor(b):
    return float(np.sqrt(np.finfo(jnp.result_type(b)).tiny))


@jax.custom_jvp
def div_by_nonnegative(a, b):
    """a / b for b that is 0 or at least sqrt(finfo.tiny), and 0 where b = 0 (finite gradients).

    The divisor is guarded by max(b, sqrt(tiny)), exact on that domain, rather than by
    :func:`safe_div`'s select (docs/performance.md, Performance invariants: "expensive op
    last"). The derivative is written
    out and masked where b = 0: autodiff of the max form would carry a cotangent times
    1 / sqrt(tiny)^2 (an overflow in float32) into a product with 0 there.
    """
    return jnp.where(b > 0, a, 0.0) / jnp.maximum(b, _divisor_floor(b))


@div_by_nonnegative.defjvp
def _div_by_nonnegative_jvp(primals, tangents):
    (a, b), (da, db) = primals, tangents
    q = div_by_nonnegative(a, b)
    return q, jnp.where(b > 0, da - q * db, 0.0) / jnp.maximum(b, _divisor_floor(b))


@functools.lru_cache(maxsize=None)
def _atan_coefficients(degree: int):
    """Coefficients c_k of atan(u) / u ~ sum_k c_k z^k, z = u^2, on |u| <= tan(pi/8).

    A least-squares fit at Chebyshev nodes, made once with NumPy in float64. The degree is
    chosen per dtype (see :func:`atan2`) so that the error stays within a few ulp: against
    NumPy's arctan2 on 2e5 random points, max |error| 1.3e-15 in float64 (degree 9) and
    2.4e-7 in float32 (degree 4), i.e. about one ulp of pi.
    """
    z_max = _TAN_PI_8**2
    k = np.arange(4 * (degree + 1))
    z = 0.5 * z_max * (1.0 - np.cos(np.pi * (k + 0.5) / k.size))
    u = np.sqrt(z)
    f = np.where(u > 0, np.arctan(u) / np.where(u > 0, u, 1.0), 1.0)
    t = z / z_max  # fit in t in [0, 1] for conditioning, then rescale
    c = np.polynomial.polynomial.polyfit(t, f, degree)
    return tuple(float(ck / z_max**i) for i, ck in enumerate(c))


def _scale_to_unit_binade(a, b, big):
    """a and b times 2^-e, with 2^e the power of two of ``big`` (>= 0): big lands in [1, 2).

    Integer operations on the exponent bits (cheap for XLA, unlike a divide); big = 0 or a
    subnormal big gives a scale of at most 2^(bias), harmless there.
    """
    dtype = jnp.result_type(a, b)
    info = jnp.finfo(dtype)
    int_t = jnp.int64 if dtype == jnp.float64 else jnp.int32
    mant = info.nmant
    bias = info.maxexp - 1
    exponent = (jax.lax.bitcast_convert_type(big, int_t) >> mant) & (2 * bias + 1)
    scale = jax.lax.bitcast_convert_type(((2 * bias - exponent).astype(int_t)) << mant, dtype)
    return a * scale, b * scale


def _atan2(y, x, single_use_divide):
    """atan2(y, x) in (-pi, pi], 0 at the origin; see :func:`atan2` and :func:`atan2_single_use`."""
    ax, ay = jnp.abs(x), jnp.abs(y)
    big, small = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    # u = n / d in [-tan(pi/8), tan(pi/8)]: t = small / big, or (t - 1) / (t + 1) above tan(pi/8).
    reduce = small > _TAN_PI_8 * big
    n = jnp.where(reduce, small - big, small)
    d = jnp.where(reduce, small + big, big)
    degree = 9 if jnp.result_type(y, x) == jnp.float64 else 4
    coefficients = _atan_coefficients(degree)
    if single_use_divide:
        # u P(u^2) = n H(n^2, d^2) / d^(2K+1), H the homogeneous form of P, after scaling n and
        # d by a power of two (exact) so that d^(2K+1) cannot underflow.
        n, d = _scale_to_unit_binade(n, d, big)
        a, b = n * n, d * d
        poly, b_power = coefficients[-1], 1.0
        for c in reversed(coefficients[:-1]):
            b_power = b_power * b
            poly = poly * a + c * b_power
        den = d * b_power
        u_poly = n * poly / jnp.where(den > 0, den, 1.0)
    else:
        u = n / jnp.where(d > 0, d, 1.0)
        z = u * u
        poly = 0.0
        for c in reversed(coefficients):
            poly = poly * z + c
        u_poly = u * poly
    a = u_poly + jnp.where(reduce, 0.25 * PI, 0.0)
    a = jnp.where(ay > ax, 0.5 * PI - a, a)
    a = jnp.where(x < 0, PI - a, a)
    return jnp.where(y < 0, -a, a)


@jax.custom_jvp
def atan2(y, x):
    """atan2(y, x) in (-pi, pi], as vector arithmetic (no libm call), 0 at the origin.

    Written as vector arithmetic because XLA on CPU turns ``jnp.arctan2`` into one scalar
    libm call per element (docs/performance.md). Octant reduction to t = min/max in [0, 1],
    then t > tan(pi/8) is mapped by atan(t) = pi/4 + atan((t - 1) / (t + 1)), and atan on
    the reduced range is a polynomial in u^2 (:func:`_atan_coefficients`), with u formed by
    one divide. Its derivative is the exact (x dy - y dx) / (x^2 + y^2), 0 at the origin.
    """
    return _atan2(y, x, False)


@jax.custom_jvp
def atan2_single_use(y, x):
    """:func:`atan2` for a result with one consumer: the same angle to about one ulp of pi,
    with the polynomial written homogeneously, n H(n^2, d^2) / d^(2K+1), so that its one
    divide comes last and is fused into that consumer. Where the angle has several consumers
    (gamma_t in every lobe) the whole chain would be recomputed in each of them, so
    :func:`atan2` is the default (docs/performance.md, Performance invariants: "single-use
    atan2")."""
    return _atan2(y, x, True)


def _atan2_jvp(fn):
    def jvp(primals, tangents):
        y, x = primals
        dy, dx = tangents
        r2 = x * x + y * y
        nonzero = r2 > 0
        return fn(y, x), jnp.where(nonzero, (x * dy - y * dx) / jnp.where(nonzero, r2, 1.0), 0.0)

    return jvp


atan2.defjvp(_atan2_jvp(atan2))
atan2_single_use.defjvp(_atan2_jvp(atan2_single_use))


def safe_asin(x):
    """asin of x clamped to [-1, 1], as atan2(x, sqrt(1 - x^2)): derivative 0 at |x| = 1."""
    x = jnp.clip(x, -1.0, 1.0)
    return atan2(x, safe_sqrt(1.0 - x * x))


# atan2 is already safe at the origin (value and derivative 0 there: a direction along the
# fiber axis has no azimuth); the name states that contract where callers rely on it.
safe_atan2 = atan2


def wrap_angle(x):
    """Wrap an angle to [-pi, pi] with ``round`` (vectorises on CPU, unlike ``mod``)."""
    return x - TWO_PI * jnp.round(x * (1.0 / TWO_PI))
