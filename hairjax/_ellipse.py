"""The exact 2D trace of an elliptical cross-section (docs/cross_sections.md §2-§3).

A ray of inclination theta meets an extruded fiber, and every ray it becomes inside stays on
one cone (docs/theory.md §1). The trace is therefore done in the cross-section plane, in the
ellipse's own axes, (y / a)^2 + (z / b)^2 = 1:

- the entry point follows from the offset h (normalised by the half-width H of the shadow),
  in closed form through the affine map (y, z) -> (y / a, z / b) to the unit circle;
- every interface refracts with the Bravais index eta' and weighs the perpendicular Fresnel
  term with eta' and the parallel one with eta'' (docs/theory.md §2-§3), at the true local
  normal (y / a^2, z / b^2) / |.|;
- each chord is the second intersection of a line with the ellipse, again in closed form
  through the affine map;
- a chord of 2D length l has the 3D length l / cos(theta_t) (absorption along the 3D path).

Directions are pairs (y, z) written as complex numbers; ``i n`` is n turned by +90 degrees.
A direction d at an interface with outward normal n is d = cos n + sin (i n), and its signed
angle to n is atan2(sin, cos). No angle is taken in the kernel: Snell's law scales the
tangential component, reflection flips the normal one, and the lobes need only the exit
direction relative to the incident one (an unnormalised complex number).

The inclination enters only through cos(theta) and eta cos(theta_t) = sqrt(eta^2 - sin^2 theta),
so that nothing divides by cos(theta): at an interface reached from inside, with sin_in the
sine of the angle to the normal, the outside angle has cos(theta) sin(gamma_out) =
eta cos(theta_t) sin_in and cos(theta) cos(gamma_out) = sqrt(cos^2 theta - (that)^2), which is 0
under total internal reflection (then F = 1 and nothing leaves).
"""

from typing import NamedTuple

import jax.numpy as jnp

from ._fresnel import unpolarised_from
from ._safe import PI, div_by_nonnegative, safe_atan2, safe_sqrt


class Vec(NamedTuple):
    """A 2D vector (y, z) of the cross-section plane, or the complex number y + i z."""

    y: jnp.ndarray
    z: jnp.ndarray


def _dot(u: Vec, v: Vec):
    return u.y * v.y + u.z * v.z


def _cross(u: Vec, v: Vec):
    """u x v = Im(conj(u) v): the sine of the angle from u to v (both unit) times their lengths."""
    return u.y * v.z - u.z * v.y


def _turn(n: Vec) -> Vec:
    """i n: n turned by +90 degrees."""
    return Vec(-n.z, n.y)


def _combine(c, u: Vec, s, v: Vec) -> Vec:
    """c u + s v."""
    return Vec(c * u.y + s * v.y, c * u.z + s * v.z)


def relative_to(d: Vec, w: Vec) -> Vec:
    """d conj(w): d in the frame whose first axis is the unit vector w (its angle minus w's)."""
    return Vec(d.y * w.y + d.z * w.z, d.z * w.y - d.y * w.z)


def _normal(point: Vec, inv_a2, inv_b2) -> Vec:
    """Outward unit normal of the ellipse at a boundary point: (y / a^2, z / b^2) normalised."""
    g = Vec(point.y * inv_a2, point.z * inv_b2)
    inv = 1.0 / jnp.sqrt(_dot(g, g))
    return Vec(g.y * inv, g.z * inv)


def _chord(point: Vec, d: Vec, inv_a2, inv_b2):
    """2D length to the next boundary point along the unit direction d from a boundary point.

    In the scaled frame the ellipse is the unit circle, and a line from a point q' on it with
    direction d' meets it again at q' + s d', s = -2 q'.d' / |d'|^2 (d' = (d_y / a, d_z / b);
    s is the length along the unit d as well, since q + s d maps to q' + s d').
    """
    num = point.y * d.y * inv_a2 + point.z * d.z * inv_b2
    den = d.y * d.y * inv_a2 + d.z * d.z * inv_b2
    return jnp.maximum(-2.0 * num / den, 0.0)


class Interface(NamedTuple):
    """A ray meeting the boundary from inside, and what leaves and what is reflected.

    Fields: the outward normal ``n``; ``cos_in``, ``sin_in``: the incident direction
    d = cos_in n + sin_in (i n); ``a`` = cos(theta) cos(gamma_out) and ``k`` =
    cos(theta) sin(gamma_out) of the refracted-out direction (a = 0 under total internal
    reflection); ``f``, ``one_minus_f``: the unpolarised Fresnel reflectance and transmittance.
    """

    n: Vec
    cos_in: jnp.ndarray
    sin_in: jnp.ndarray
    a: jnp.ndarray
    k: jnp.ndarray
    f: jnp.ndarray
    one_minus_f: jnp.ndarray

    def exit_direction(self) -> Vec:
        """The refracted-out direction times cos(theta) (its angle is all the lobes need)."""
        return _combine(self.a, self.n, self.k, _turn(self.n))

    def reflected(self) -> Vec:
        """The internally reflected direction: the normal component flipped."""
        return _combine(-self.cos_in, self.n, self.sin_in, _turn(self.n))

    def deflection_out(self):
        """Signed turn of the direction on refracting out, gamma_out - gamma_in."""
        return safe_atan2(self.k, self.a) - safe_atan2(self.sin_in, self.cos_in)

    def deflection_reflected(self):
        """Signed turn of the direction on reflecting, pi - 2 gamma_in."""
        return PI - 2.0 * safe_atan2(self.sin_in, self.cos_in)


def _interface(d: Vec, n: Vec, cos_theta, eta_cos_theta_t, eta) -> Interface:
    cos_in = _dot(d, n)
    sin_in = _cross(n, d)
    # Snell with eta' from inside (index 1 / eta'): cos(theta) sin(gamma_out) = eta cos(theta_t) sin_in.
    k = eta_cos_theta_t * sin_in
    radicand = cos_theta * cos_theta - k * k
    a = safe_sqrt(radicand)
    f, one_minus_f = unpolarised_from(a, eta_cos_theta_t, cos_in, eta)
    # Total internal reflection: F = 1 also where the inside ray is tangent (cos_in = 0), which
    # the Fresnel fraction, 0 / 0 there, would take as its eta = 1 limit.
    reflects = radicand <= 0.0
    f, one_minus_f = jnp.where(reflects, 1.0, f), jnp.where(reflects, 0.0, one_minus_f)
    return Interface(n, cos_in, sin_in, a, k, f, one_minus_f)


class Entry(NamedTuple):
    """The incident ray at the entry point (interface 0).

    ``point``, ``n``: the entry point and its outward normal; ``cos_gamma_i``, ``sin_gamma_i``:
    the incident travel direction -w = cos_gamma_i (-n) + sin_gamma_i (i (-n)) (for the unit
    circle sin(gamma_i) = h); ``sin_gamma_t``, ``cos_gamma_t``: the refracted direction, with
    sin(gamma_t) = sin(gamma_i) / eta'; ``f``, ``one_minus_f``: Fresnel at entry.
    """

    point: Vec
    n: Vec
    cos_gamma_i: jnp.ndarray
    sin_gamma_i: jnp.ndarray
    sin_gamma_t: jnp.ndarray
    cos_gamma_t: jnp.ndarray
    f: jnp.ndarray
    one_minus_f: jnp.ndarray

    def reflected(self) -> Vec:
        """The R direction: -w with its normal component flipped."""
        return _combine(self.cos_gamma_i, self.n, -self.sin_gamma_i, _turn(self.n))

    def refracted(self) -> Vec:
        """The direction inside after entry, -(cos_gamma_t n + sin_gamma_t (i n))."""
        return _combine(-self.cos_gamma_t, self.n, -self.sin_gamma_t, _turn(self.n))


def half_width(a, b, w: Vec):
    """H = sqrt(a^2 w_z^2 + b^2 w_y^2): half-width of the shadow of a ray along the unit w."""
    return jnp.sqrt(a * a * w.z * w.z + b * b * w.y * w.y)


def entry(h, w: Vec, a, b, cos_theta, eta_cos_theta_t, eta) -> Entry:
    """Where the ray with offset h toward the unit w (the light's side) meets the ellipse.

    The ray is the line q = t w - h H (i w). In the scaled frame it lies at distance |h| from
    the centre, so the far root is t = (h w_y w_z (a^2 - b^2) + a b sqrt(1 - h^2)) / H, and the
    unnormalised normal g = (q_y / a^2, q_z / b^2) has g.w = H sqrt(1 - h^2) / (a b) (the
    cosine of incidence without cancellation at grazing h) and -g.(i w) = (h H K^2 - t w_y w_z
    (a^2 - b^2)) / (a^2 b^2), K^2 = a^2 w_y^2 + b^2 w_z^2. For a = b = 1 this is the circle's
    q = cos(gamma_i) w - h (i w), cos(gamma_i) = sqrt(1 - h^2).
    """
    a2, b2 = a * a, b * b
    big_h = half_width(a, b, w)
    cos_circle = safe_sqrt(1.0 - h * h)
    skew = w.y * w.z * (a2 - b2)
    t = (h * skew + a * b * cos_circle) / big_h
    hh = h * big_h
    point = Vec(t * w.y + hh * w.z, t * w.z - hh * w.y)
    ab = a * b
    g_along = big_h * cos_circle / ab
    g_across = (hh * (a2 * w.y * w.y + b2 * w.z * w.z) - t * skew) / (a2 * b2)
    inv_g = 1.0 / jnp.sqrt(g_along * g_along + g_across * g_across)
    cos_gamma_i, sin_gamma_i = g_along * inv_g, g_across * inv_g
    # n = cos(gamma_i) w - sin(gamma_i) (i w)
    n = Vec(cos_gamma_i * w.y + sin_gamma_i * w.z, cos_gamma_i * w.z - sin_gamma_i * w.y)
    sin_gamma_t = div_by_nonnegative(sin_gamma_i * cos_theta, eta_cos_theta_t)
    cos_gamma_t = safe_sqrt(1.0 - sin_gamma_t * sin_gamma_t)
    f, one_minus_f = unpolarised_from(cos_theta * cos_gamma_i, eta_cos_theta_t, cos_gamma_t, eta)
    return Entry(point, n, cos_gamma_i, sin_gamma_i, sin_gamma_t, cos_gamma_t, f, one_minus_f)


class Paths(NamedTuple):
    """Everything A_p and Phi(p) depend on, for p < p_max, and the residual p >= p_max.

    Per explicit path p: ``weight[p]`` (the Fresnel product: A_p = weight exp(-sigma_a
    ``length[p]``)), ``length[p]`` (3D length inside, 0 for R) and ``exit[p]`` (the exit
    direction relative to w, unnormalised: Phi(p) is its angle, wrapped). For the residual:
    ``inside`` (the power still inside after the reflection at interface p_max - 1, before
    absorption), ``inside_length`` (the 3D length travelled so far) and the next interface's
    Fresnel factors ``next_f``, ``next_one_minus_f`` and chord ``next_length``.
    """

    weight: tuple
    length: tuple
    exit: tuple
    inside: jnp.ndarray
    inside_length: jnp.ndarray
    next_f: jnp.ndarray
    next_one_minus_f: jnp.ndarray
    next_length: jnp.ndarray


def trace(p_max: int, h, w: Vec, a, b, cos_theta, eta):
    """Trace interfaces 0 .. p_max: the entry, p_max - 1 internal reflections, and the next hit.

    Returns ``(entry, interfaces)``: the :class:`Entry` and a list of ``(chord_3d, Interface)``
    for interfaces 1 .. p_max. ``w``: unit projected direction toward the light in the
    ellipse's axes; ``cos_theta``: of the incident inclination; h, a, b, eta as in
    :func:`entry`.
    """
    eta_cos_theta_t = safe_sqrt((eta - 1.0) * (eta + 1.0) + cos_theta * cos_theta)
    inv_a2, inv_b2 = 1.0 / (a * a), 1.0 / (b * b)
    first = entry(h, w, a, b, cos_theta, eta_cos_theta_t, eta)
    point, d = first.point, first.refracted()
    hits = []
    for k in range(1, p_max + 1):
        length = _chord(point, d, inv_a2, inv_b2)
        point = _combine(1.0, point, length, d)
        hit = _interface(d, _normal(point, inv_a2, inv_b2), cos_theta, eta_cos_theta_t, eta)
        # 3D length = 2D length / cos(theta_t) (infinite only at eta = 1 along the axis: 0 there).
        hits.append((div_by_nonnegative(eta * length, eta_cos_theta_t), hit))
        if k < p_max:
            d = hit.reflected()
    return first, hits


def paths(p_max: int, h, w: Vec, a, b, cos_theta, eta) -> Paths:
    """The :class:`Paths` of a ray (``p_max >= 1``): weights, lengths and exit directions."""
    first, hits = trace(p_max, h, w, a, b, cos_theta, eta)
    weights, lengths, exits = [first.f], [jnp.zeros_like(first.f)], [relative_to(first.reflected(), w)]
    inside, travelled = first.one_minus_f, 0.0
    for k, (length, hit) in enumerate(hits[:-1], start=1):
        travelled = travelled + length
        weights.append(inside * hit.one_minus_f)
        lengths.append(travelled)
        exits.append(relative_to(hit.exit_direction(), w))
        inside = inside * hit.f
    next_length, last = hits[-1]
    return Paths(
        tuple(weights),
        tuple(lengths),
        tuple(exits),
        inside,
        travelled + jnp.zeros_like(inside),
        last.f,
        last.one_minus_f,
        next_length,
    )


def exit_azimuth(p: int, h, w: Vec, a, b, cos_theta, eta):
    """Phi(p), unwrapped: the sum of the signed turns of the direction along the path.

    Phi(0) = -2 gamma_i; for p >= 1, Phi(p) = pi + (gamma_t - gamma_i) + sum over the p - 1
    internal reflections of (pi - 2 gamma_k) + (gamma_out - gamma_p), the pi for measuring
    from w rather than from the travel direction -w. On the circle every term is the
    same and this is 2 p gamma_t - 2 gamma_i + p pi (docs/theory.md §5).
    """
    first, hits = trace(max(p, 1), h, w, a, b, cos_theta, eta)
    gamma_i = safe_atan2(first.sin_gamma_i, first.cos_gamma_i)
    if p == 0:
        return -2.0 * gamma_i
    total = PI + safe_atan2(first.sin_gamma_t, first.cos_gamma_t) - gamma_i
    for _, hit in hits[:-1]:
        total = total + hit.deflection_reflected()
    return total + hits[-1][1].deflection_out()
