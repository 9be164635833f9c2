"""Fresnel reflectance computed in the projected plane (docs/theory.md §3).

Perpendicular (s) polarisation uses the Bravais index eta', parallel (p) polarisation the
anti-Bravais index eta'' = eta^2 cos(theta) / sqrt(eta^2 - sin^2 theta), both with the angle
gamma_t that Snell's law gives with eta':

    r_s = ((cos g_i - eta' cos g_t) / (cos g_i + eta' cos g_t))^2
    r_p = ((eta'' cos g_i - cos g_t) / (eta'' cos g_i + cos g_t))^2

Multiplying each fraction through by cos(theta) (s) or sqrt(eta^2 - sin^2 theta) (p) gives
forms without eta' in a denominator, finite at |theta| = pi/2. The unpolarised F and the
transmittance 1 - F that the lobes use are each formed as one fraction (:func:`unpolarised`),
1 - F from the transmittances 4ab / (a + b)^2 rather than by subtraction, so that it keeps
full relative precision near grazing incidence, where the residual lobe divides by it.
"""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ._custom_types import Angle, Offset, PerSample, Scalar
from ._projection import ProjectedRay, project
from ._safe import safe_div
from ._validate import check_eta, check_h, check_theta


class Fresnel(NamedTuple):
    """Power reflectances for s and p polarisation."""

    r_s: jnp.ndarray
    r_p: jnp.ndarray


def _reflectance(a, b):
    """((a - b) / (a + b))^2, 0 when a = b = 0."""
    return jnp.square(safe_div(a - b, a + b))


def fresnel_projected(ray: ProjectedRay, cos_theta, eta) -> Fresnel:
    """Per-polarisation Fresnel reflectances of the entry interface of ``ray`` (docs/theory.md §3).

    a_s = cos(theta) cos(g_i) [= eta' cos(theta) * cos(g_i) / eta'], b_s = eta' cos(theta) cos(g_t);
    a_p = eta'' sqrt(eta^2 - sin^2 theta) cos(g_i) = eta^2 cos(theta) cos(g_i), b_p = b_s.
    """
    a_s = cos_theta * ray.cos_gamma_i
    b = ray.eta_cos_theta_t * ray.cos_gamma_t
    return Fresnel(_reflectance(a_s, b), _reflectance(eta * eta * a_s, b))


def unpolarised(ray: ProjectedRay, cos_theta, eta):
    """Unpolarised (F, 1 - F) = ((r_s + r_p) / 2, (t_s + t_p) / 2) of the entry interface of ``ray``.

    With a_s, a_p and b as in :func:`fresnel_projected`, over the common denominator
    D = (a_s + b)^2 (a_p + b)^2:

        F     = ((a_s - b)^2 (a_p + b)^2 + (a_p - b)^2 (a_s + b)^2) / (2 D)
        1 - F = 2 b (a_s (a_p + b)^2 + a_p (a_s + b)^2) / D

    Both numerators are sums of non-negative terms, so 1 - F keeps its relative precision
    near grazing incidence, as t does. Each ends in its one divide (docs/performance.md,
    Performance invariants: "expensive op last").

    F is homogeneous of degree 0 in (a_s, a_p, b), so all three are taken divided by eta
    (a scalar): they are then at most 1, eta and 1, and D stays within float32 for eta up to
    ~1e18. D is tiny only where a_s, a_p and b all are, which takes eta = 1 (float32; eta - 1 <
    1e-10 in general) at grazing incidence. There, below sqrt of the smallest normal number
    (so that the quotient rule's D^2 cannot underflow in a derivative), the eta = 1 limit
    F = 0, 1 - F = 1 is taken.
    """
    return unpolarised_from(cos_theta * ray.cos_gamma_i, ray.eta_cos_theta_t, ray.cos_gamma_t, eta)


def unpolarised_from(a, eta_cos_theta_t, cos_gamma_t, eta):
    """:func:`unpolarised` of an interface given by a = cos(theta) cos(gamma_outside),
    eta cos(theta_t) and cos(gamma_inside) (Snell's pair of projected angles, docs/theory.md §3).

    The same F for light going in or out (reciprocity), so an interface met from inside uses
    the angle outside that Snell's law pairs with it; a = 0 (total internal reflection, or
    grazing) gives F = 1, 1 - F = 0.
    """
    inv_eta = 1.0 / eta
    a_s, a_p = a * inv_eta, a * eta
    b = (eta_cos_theta_t * inv_eta) * cos_gamma_t
    u_s, u_p = jnp.square(a_s + b), jnp.square(a_p + b)
    d = u_s * u_p
    nonzero = d > np.sqrt(jnp.finfo(jnp.result_type(d)).tiny)
    d = jnp.where(nonzero, d, 1.0)
    f = (jnp.square(a_s - b) * u_p + jnp.square(a_p - b) * u_s) / (2.0 * d)
    one_minus_f = jnp.where(nonzero, 2.0 * b * (a_s * u_p + a_p * u_s), 1.0) / d
    return f, one_minus_f


def _validated_ray(h, theta, eta):
    """(ray, cos(theta), eta) of the public functions' checked (h, theta, eta)."""
    h, theta, eta = check_h(h), check_theta(theta), check_eta(eta)
    cos_theta = jnp.cos(theta)
    return project(h, jnp.sin(theta), cos_theta, eta), cos_theta, eta


def fresnel_components(h: Offset, theta: Angle, eta: Scalar) -> tuple[PerSample, PerSample]:
    """Power reflectances (r_s, r_p) of a ray hitting a fiber, computed in the projected plane.

    Args:
      h: offset across the fiber, h = sin(gamma_i), in [-1, 1].
      theta: inclination of the ray to the normal plane, radians, in [-pi/2, pi/2].
      eta: refractive index, >= 1.

    Returns (r_s, r_p), perpendicular and parallel, equal to the 3D Fresnel reflectances at
    the true incidence angle cos(theta_3d) = cos(theta) cos(gamma_i) (docs/theory.md §3).
    """
    fr = fresnel_projected(*_validated_ray(h, theta, eta))
    return fr.r_s, fr.r_p


def fresnel(h: Offset, theta: Angle, eta: Scalar) -> PerSample:
    """Unpolarised reflectance F = (r_s + r_p) / 2; arguments as :func:`fresnel_components`."""
    return unpolarised(*_validated_ray(h, theta, eta))[0]
