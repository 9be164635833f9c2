"""Azimuthal detectors and lobes N_p(phi) (docs/theory.md §7; the peers' detectors: docs/models.md).

``phi`` is always phi_i - phi_o, the azimuth of the scattered direction relative to the
incident one, and a path p sends the ray at offset h to Phi(p, h) (``_attenuation``).

- Near field (one h): N_p = D(phi - Phi(p, h)), D a detector normalised on [-pi, pi].
- Far field: N_p(phi) = 1/2 int_{-1}^{1} A_p(h) D(phi - Phi(p, h)) dh, integrated over
  gamma_i = asin h (dh = cos gamma_i d gamma_i), where the integrand is smooth
  (:mod:`hairjax._farfield`).
- Marschner 2003: the detector-free limit, a sum over the roots of Phi(p, h) = phi
  (``_marschner.py``).

Detectors, both parameterised by Chiang's logistic scale s:
- ``"logistic"``: trimmed logistic of scale s on [-pi, pi] (Chiang 2016, pbrt, Mitsuba);
  its normaliser is written as tanh(pi / (2 s)), which cannot overflow (Mitsuba's
  1 / (1 + e^{pi/s}) form overflows float32 below beta_n ~ 0.14).
- ``"gaussian"``: a Gaussian wrapped onto the circle, with the logistic's variance
  sigma^2 = pi^2 s^2 / 3 (d'Eon 2011 uses a wrapped Gaussian).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._projection import project
from ._safe import PI, TWO_PI, atan2_single_use, safe_atan2, wrap_angle

DETECTORS = ("logistic", "gaussian")
SQRT_PI_OVER_8 = 0.6266570686577501


def azimuthal_scale(beta_n):
    """s = sqrt(pi/8) (0.265 beta_n + 1.194 beta_n^2 + 5.372 beta_n^22) (Chiang et al. 2016, eq. 8)."""
    b2 = beta_n * beta_n
    b4 = b2 * b2
    b8 = b4 * b4
    b22 = b8 * b8 * b4 * b2
    return SQRT_PI_OVER_8 * (0.265 * beta_n + 1.194 * b2 + 5.372 * b22)


def _trimmed_logistic(x, s, weight):
    """weight * D(x), with the weight multiplied in before the last operation, the division,
    so that W_p = M_p N_p is formed as one expression (docs/performance.md, Performance
    invariants: "weighted detector")."""
    # 1/s and the normaliser are scalars when beta_n is: one per-element divide remains.
    inv_s = 1.0 / s
    e = jnp.exp(-jnp.abs(x) * inv_s)
    return (weight * e) * (inv_s / jnp.tanh((0.5 * PI) * inv_s)) / jnp.square(1.0 + e)


@jax.custom_jvp
def trimmed_logistic(x, s):
    """Logistic density of scale s, renormalised to [-pi, pi]: e^{-|x|/s} / (s (1 + e^{-|x|/s})^2) / tanh(pi/(2s)).

    Derivatives written out (custom JVP, so that reverse mode keeps only D and one more array
    per lobe):
    d log D / dx = -sign(x) tanh(|x| / 2s) / s,
    d log D / ds = |x| tanh(|x| / 2s) / s^2 - 1/s + (pi / s^2) / sinh(pi / s).
    """
    return _trimmed_logistic(x, s, 1.0)


@jax.custom_jvp
def weighted_trimmed_logistic(weight, x, s):
    """weight * :func:`trimmed_logistic` (x, s) in one expression (:func:`_trimmed_logistic`:
    why the weight goes inside), with the same written-out derivatives."""
    return _trimmed_logistic(x, s, weight)


def trimmed_logistic_log_partials(x, s):
    """(d log D / dx, d log D / ds) of :func:`trimmed_logistic` (formulas in its docstring)."""
    inv_s = 1.0 / s
    # tanh(|x| / 2s) = (1 - e) / (1 + e), e = e^{-|x|/s} (the exponential the value also takes),
    # with 1 - e from expm1 so that it keeps its relative precision as x -> 0.
    a = jnp.abs(x) * inv_s
    g = -jnp.expm1(-a) / (1.0 + jnp.exp(-a))
    # (pi / s^2) / sinh(pi / s) = (2 pi / s^2) e^{-pi/s} / (1 - e^{-2 pi/s}): no overflow as s -> 0.
    y = PI * inv_s
    d_norm = inv_s * (-1.0 + 2.0 * y * jnp.exp(-y) / -jnp.expm1(-2.0 * y))
    return -jnp.sign(x) * g * inv_s, g * jnp.abs(x) * inv_s * inv_s + d_norm


@trimmed_logistic.defjvp
def _trimmed_logistic_jvp(primals, tangents):
    x, s = primals
    dx, ds = tangents
    value = trimmed_logistic(x, s)
    d_x, d_s = trimmed_logistic_log_partials(x, s)
    return value, value * (d_x * dx + d_s * ds)


@weighted_trimmed_logistic.defjvp
def _weighted_trimmed_logistic_jvp(primals, tangents):
    weight, x, s = primals
    d_weight, dx, ds = tangents
    density = trimmed_logistic(x, s)
    value = weight * density
    d_x, d_s = trimmed_logistic_log_partials(x, s)
    return value, value * (d_x * dx + d_s * ds) + density * d_weight


def wrapped_gaussian(x, s, *, terms: int = 2):
    """Gaussian of variance pi^2 s^2 / 3 wrapped onto [-pi, pi] (2 terms each side suffice for s <= 1)."""
    var = (PI * PI / 3.0) * s * s
    norm = 1.0 / jnp.sqrt(2.0 * PI * var)
    total = 0.0
    for k in range(-terms, terms + 1):
        y = x + TWO_PI * k
        total = total + jnp.exp(-0.5 * y * y / var)
    return norm * total


def detector_density(x, s, kind: str = "logistic", weight=None):
    """The normalised azimuthal detector D(x) of scale s, x already wrapped to [-pi, pi];
    ``weight * D(x)`` if ``weight`` is given (for the logistic, formed as in :func:`_trimmed_logistic`)."""
    if kind == "logistic":
        return trimmed_logistic(x, s) if weight is None else weighted_trimmed_logistic(weight, x, s)
    if kind == "gaussian":
        d = wrapped_gaussian(x, s)
        return d if weight is None else weight * d
    raise ValueError(f"detector must be one of {DETECTORS}, got {kind!r}")


# The far field's panel rule (hairjax._farfield) integrates a detector exactly over a panel on
# which the exit azimuth is linear, through the detector's CDF F and its integral S.


@jax.custom_jvp
def scaled_softplus(y, s):
    """s log(1 + e^{y/s}), written max(y, 0) + s log(1 + e^{-|y|/s}) (no overflow as s -> 0).

    Derivatives written out, because autodiff of that form is wrong at y = 0 (the max and the
    |y| there) and cancels in d/ds for large |y|/s:
    d/dy = sigmoid(y/s),  d/ds = log(1 + e^{-|u|}) + |u| e^{-|u|} / (1 + e^{-|u|}), u = y/s.
    """
    return jnp.maximum(y, 0.0) + s * jnp.log1p(jnp.exp(-jnp.abs(y) / s))


@scaled_softplus.defjvp
def _scaled_softplus_jvp(primals, tangents):
    y, s = primals
    dy, ds = tangents
    a = jnp.abs(y) / s
    e = jnp.exp(-a)
    d_s = jnp.log1p(e) + a * e / (1.0 + e)
    return scaled_softplus(y, s), jax.nn.sigmoid(y / s) * dy + d_s * ds


def _logistic_period(y, s):
    """(F, S, M) of the trimmed logistic on one period: F(y) = int_{-pi}^{y} D, S(y) = int_{-pi}^{y} F,
    M = F(pi) = 1. With c = 1 / (1 + e^{pi/s}) and Z = tanh(pi / 2s) = 1 - 2c:
    F = (sigmoid(y/s) - c) / Z,  S = (s [softplus(y/s) - softplus(-pi/s)] - c (y + pi)) / Z."""
    inv_s = 1.0 / s
    c = jax.nn.sigmoid(-PI * inv_s)
    inv_z = 1.0 / jnp.tanh((0.5 * PI) * inv_s)
    f = (jax.nn.sigmoid(y * inv_s) - c) * inv_z
    big_s = scaled_softplus(y, s) - scaled_softplus(-PI, s) - c * (y + PI)
    return f, big_s * inv_z, 1.0


def _gaussian_period(y, s, terms: int = 2):
    """(F, S, M) of :func:`wrapped_gaussian` (its images k = -terms..terms) on one period, as in
    :func:`_logistic_period`; M = erf((2 terms + 1) pi / (sigma sqrt 2)) (the images' sum telescopes).
    With Phi the normal CDF and Psi(u) = u Phi(u / sigma) + sigma phi(u / sigma), its integral:
    F = sum_k Phi((y + 2 pi k) / sigma) - Phi((2 pi k - pi) / sigma),
    S = sum_k Psi(y + 2 pi k) - Psi(2 pi k - pi) - (y + pi) Phi((2 pi k - pi) / sigma)."""
    sigma = (PI / np.sqrt(3.0)) * s
    cdf = lambda u: jax.scipy.special.ndtr(u / sigma)  # noqa: E731
    psi = lambda u: u * cdf(u) + sigma * (1.0 / np.sqrt(TWO_PI)) * jnp.exp(-0.5 * jnp.square(u / sigma))  # noqa: E731
    f = big_s = 0.0
    for k in range(-terms, terms + 1):
        lo = TWO_PI * k - PI
        f = f + cdf(y + TWO_PI * k) - cdf(lo)
        big_s = big_s + psi(y + TWO_PI * k) - psi(lo) - (y + PI) * cdf(lo)
    return f, big_s, jax.scipy.special.erf((2 * terms + 1) * PI / (sigma * np.sqrt(2.0)))


class NodeDetector(NamedTuple):
    """The detector's quantities at the lobe offsets x = phi - Phi_k of a panel rule's nodes,
    x wrapped to [-pi, pi]: F(x), S(x) (:func:`node_detector`), D(x) and D'(x), and the
    period's mass M = F(pi). Each panel reads those of its two end nodes."""

    x: jnp.ndarray
    f: jnp.ndarray
    big_s: jnp.ndarray
    density: jnp.ndarray
    slope: jnp.ndarray
    mass: jnp.ndarray

    def take(self, nodes: slice) -> "NodeDetector":
        """The same quantities at a subset of the nodes (the last axis); M is per detector."""
        at = lambda v: v[..., nodes]  # noqa: E731
        return NodeDetector(
            at(self.x), at(self.f), at(self.big_s), at(self.density), at(self.slope), self.mass
        )


def node_detector(x, s, kind: str = "logistic") -> NodeDetector:
    """:class:`NodeDetector` at offsets ``x`` in [-pi, pi]: F(x) = int_{-pi}^{x} D and
    S(x) = int_{-pi}^{x} F of the detector on one period, D, and D' (the logistic's
    D' = -tanh(x / 2s) D / s in closed form, since autodiff through |x| is wrong at x = 0;
    the wrapped Gaussian's by a JVP)."""
    if kind == "logistic":
        f, big_s, mass = _logistic_period(x, s)
        density = trimmed_logistic(x, s)
        slope = -jnp.tanh(0.5 * x / s) * density / s
    else:
        f, big_s, mass = _gaussian_period(x, s)
        density, slope = jax.jvp(lambda z: wrapped_gaussian(z, s), (x,), (jnp.ones_like(x),))
    return NodeDetector(x, f, big_s, density, slope, jnp.asarray(mass))


PANEL_TAYLOR = 0.05  # |Delta Phi| / s below which a panel takes the end-point form (panel_moments)


def panel_moments(a: NodeDetector, b: NodeDetector, d_phi, s):
    """(W0, W1) = (int_0^1 D(x_a - t dPhi) dt, int_0^1 t D(x_a - t dPhi) dt): the detector over
    one panel from node a to node b, on which the lobe offset runs linearly from x_a by -dPhi
    (``d_phi`` the unwrapped Phi_b - Phi_a).

    The far end x_1 = x_a - dPhi is x_b + 2 pi m, so with the periodic continuation
    F(x_1) = F(x_b) + m M and S(x_1) = S(x_b) + M m (pi m + x_b + pi):
        W0 = (F(x_a) - F(x_1)) / dPhi,   W1 = (S(x_a) - S(x_1) - dPhi F(x_1)) / dPhi^2.
    Both are divided differences that cancel as dPhi -> 0 (a stationary exit azimuth, the
    caustics): below |dPhi| = PANEL_TAYLOR s they take the Euler-Maclaurin forms from the two
    ends, W0 = (D_a + D_b) / 2 + dPhi (D'_b - D'_a) / 12 and
    W1 = D_b / 2 - (D_b - D_a - dPhi D'_b) / 12, whose errors are of order (dPhi / s)^4 / 720
    and (dPhi / s)^3 / 180 of D (below 1e-8 and 7e-7).
    """
    m = jnp.round((a.x - d_phi - b.x) * (1.0 / TWO_PI))
    f1 = b.f + m * b.mass
    s1 = b.big_s + b.mass * m * (PI * m + b.x + PI)
    small = jnp.abs(d_phi) < PANEL_TAYLOR * s
    d = jnp.where(small, 1.0, d_phi)  # the double where: no 0/0 in the branch not taken
    inv_d = 1.0 / d
    w0 = (a.f - f1) * inv_d
    w1 = (a.big_s - s1 - d * f1) * (inv_d * inv_d)
    d_t = jnp.where(small, d_phi, 0.0)
    t0 = 0.5 * (a.density + b.density) + (1.0 / 12.0) * d_t * (b.slope - a.slope)
    t1 = 0.5 * b.density - (1.0 / 12.0) * (b.density - a.density - d_t * b.slope)
    return jnp.where(small, t0, w0), jnp.where(small, t1, w1)


class Azimuth(NamedTuple):
    """e^{i phi}, phi = phi_i - phi_o, as an unnormalised complex number: (cos phi, sin phi)
    times any positive factor (angles taken of it are scale-free)."""

    re: jnp.ndarray
    im: jnp.ndarray

    @property
    def angle(self):
        """phi in [-pi, pi]."""
        return safe_atan2(self.im, self.re)


def as_azimuth(phi) -> Azimuth:
    """``phi`` as an :class:`Azimuth`: returned as is, or converted from the angle with cos and sin."""
    return phi if isinstance(phi, Azimuth) else Azimuth(jnp.cos(phi), jnp.sin(phi))


def incidence_rotation(azimuth: Azimuth, sin_gamma_i, cos_gamma_i, *, materialize: bool = True) -> Azimuth:
    """z = e^{i phi} e^{2 i gamma_i}, the part of every lobe offset that does not depend on p.

    e^{2 i gamma_i} = (cos^2 - sin^2, 2 sin cos) of gamma_i. With ``materialize``, the two
    parts are stacked into one (..., 2) array behind an optimisation barrier, so that the
    compiled program computes z once for all the lobes that read it rather than from wo, wi
    and h again in each (docs/performance.md, Performance invariants: "materialized incidence
    rotation").
    """
    re = cos_gamma_i * cos_gamma_i - sin_gamma_i * sin_gamma_i
    im = 2.0 * sin_gamma_i * cos_gamma_i
    re, im = azimuth.re * re - azimuth.im * im, azimuth.re * im + azimuth.im * re
    if not materialize:
        return Azimuth(re, im)
    shape = jnp.broadcast_shapes(jnp.shape(re), jnp.shape(im))
    z = jax.lax.optimization_barrier(
        jnp.stack([jnp.broadcast_to(re, shape), jnp.broadcast_to(im, shape)], -1)
    )
    return Azimuth(z[..., 0], z[..., 1])


def lobe_offset(p: int, rotation: Azimuth, sin_gamma_t, cos_gamma_t):
    """x_p = phi - Phi(p, h) wrapped to [-pi, pi], Phi = 2 p gamma_t - 2 gamma_i + p pi.

    Formed as the angle of z (e^{-i gamma_t})^{2p} (-1)^p, z = e^{i phi} e^{2 i gamma_i}
    (:func:`incidence_rotation`), one atan2 of products of unit complex numbers, rather than
    from the angles gamma_i = asin h and gamma_t: the same angle up to rounding, without
    cancellation of large angles, and with no inverse sine per lobe (docs/performance.md,
    Performance invariants: "lobe offsets from complex products").
    """
    re, im = rotation.re, rotation.im
    if p > 0:
        # e^{-2 i gamma_t}, raised to the p-th power by repeated multiplication (p is small).
        t_re = cos_gamma_t * cos_gamma_t - sin_gamma_t * sin_gamma_t
        t_im = -2.0 * sin_gamma_t * cos_gamma_t
        for _ in range(p):
            re, im = re * t_re - im * t_im, re * t_im + im * t_re
    if p % 2:
        re, im = -re, -im
    return atan2_single_use(im, re)  # its one consumer is the detector


def exit_offset(azimuth: Azimuth, exit_y, exit_z):
    """x_p = phi - Phi_p wrapped to [-pi, pi], from the exit direction (exit_y, exit_z) of path p
    relative to the incident one (unnormalised: Phi_p is its angle): the angle of
    e^{i phi} conj(e^{i Phi_p}), one atan2 of a product (the traced sections'
    :func:`lobe_offset`)."""
    re = azimuth.re * exit_y + azimuth.im * exit_z
    im = azimuth.im * exit_y - azimuth.re * exit_z
    return atan2_single_use(im, re)


def detector_around_exit(phi, phi_p, s, kind: str = "logistic"):
    """D(phi - Phi_p) with the difference wrapped to [-pi, pi]: the lobe around exit azimuth Phi_p."""
    return detector_density(wrap_angle(phi - phi_p), s, kind)


def near_field_terms(
    eta,
    beta_n,
    sin_theta_o,
    cos_theta_o,
    azimuth,
    h,
    *,
    p_max,
    detector: str,
    materialize_rotation=True,
    weights=None,
):
    """[N_p(phi; h) for p < p_max], per sample (no channel axis); [weights[p] N_p] if
    ``weights`` is given (the near field's M_p, formed as in :func:`detector`).

    ``azimuth``: e^{i phi} as an :class:`Azimuth`, or the angle phi itself (converted with cos
    and sin). ``materialize_rotation``: as ``materialize`` of :func:`incidence_rotation`.
    """
    azimuth = as_azimuth(azimuth)
    s = azimuthal_scale(beta_n)
    ray = project(h, sin_theta_o, cos_theta_o, eta)
    rotation = incidence_rotation(azimuth, h, ray.cos_gamma_i, materialize=materialize_rotation)
    offsets = [lobe_offset(p, rotation, ray.sin_gamma_t, ray.cos_gamma_t) for p in range(p_max)]
    weights = [None] * p_max if weights is None else weights
    return [detector_density(x, s, detector, weight=w) for x, w in zip(offsets, weights)]


def sample_trimmed_logistic(u, s):
    """Inverse CDF of the trimmed logistic on [-pi, pi] (pbrt's SampleTrimmedLogistic).

    x = -s log(1/y - 1), y = u k + c_a, k = cdf(pi) - cdf(-pi), c_a = cdf(-pi); clamped to
    [-pi, pi]. pbrt's own expression is kept so that float32 samples round as pbrt's do
    (tests/test_compat.py). Its derivative holds 1/y^2, which overflows for tiny y (small
    beta_n): y is kept >= sqrt(finfo.tiny) (1e-19 in float32), which changes only samples
    with u below that, already in the far tail. c_a = 1 / (1 + e^{pi/s}) is formed as
    e^{-pi/s} / (1 + e^{-pi/s}), which cannot overflow.
    """
    e = jnp.exp(-PI / s)
    c_a = e / (1.0 + e)
    k = 1.0 - 2.0 * c_a
    y = u * k + c_a
    y = jnp.maximum(y, float(np.sqrt(np.finfo(jnp.result_type(y)).tiny)))
    return jnp.clip(-s * jnp.log(1.0 / y - 1.0), -PI, PI)
