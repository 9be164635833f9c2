"""Fresnel reflectance computed in the projected plane (seed, section 3).

Perpendicular (s) polarisation uses the Bravais index eta', parallel (p) polarisation the
anti-Bravais index eta'' = eta^2 cos(theta) / sqrt(eta^2 - sin^2 theta), both with the angle
gamma_t that Snell's law gives with eta':

    r_s = ((cos g_i - eta' cos g_t) / (cos g_i + eta' cos g_t))^2
    r_p = ((eta'' cos g_i - cos g_t) / (eta'' cos g_i + cos g_t))^2

Multiplying each fraction through by cos(theta) (s) or sqrt(eta^2 - sin^2 theta) (p) gives
forms without eta' in a denominator, finite at |theta| = pi/2. Transmittances 1 - r are
computed as 4ab / (a + b)^2 rather than by subtraction, so they keep full relative precision
near grazing incidence, where the residual lobe divides by them.
"""

from typing import NamedTuple

import jax.numpy as jnp

from ._projection import ProjectedRay, project
from ._safe import safe_div
from ._validate import check_eta, check_h, check_theta


class Fresnel(NamedTuple):
    """Power reflectances and transmittances for s and p polarisation."""

    r_s: jnp.ndarray
    r_p: jnp.ndarray
    t_s: jnp.ndarray
    t_p: jnp.ndarray

    @property
    def reflectance(self):
        """Unpolarised reflectance F = (r_s + r_p) / 2."""
        return 0.5 * (self.r_s + self.r_p)

    @property
    def transmittance(self):
        """Unpolarised transmittance 1 - F, computed without cancellation."""
        return 0.5 * (self.t_s + self.t_p)


def _pair(a, b):
    """(r, t) = (((a - b) / (a + b))^2, 4ab / (a + b)^2); r = 0, t = 1 when a = b = 0."""
    s = a + b
    # One reciprocal per pair (XLA on CPU writes each multiply-used divide to memory);
    # 4ab / s^2 as (4ab / s) / s, which cannot overflow since 4ab <= s^2.
    inv_s = safe_div(1.0, s)
    r = jnp.square((a - b) * inv_s)
    t = jnp.where(s > 0, (4.0 * a * b * inv_s) * inv_s, 1.0)
    return r, t


def fresnel_projected(ray: ProjectedRay, cos_theta, eta) -> Fresnel:
    """Fresnel terms of the entry interface of ``ray`` (seed, section 3).

    a_s = cos(theta) cos(g_i) [= eta' cos(theta) * cos(g_i) / eta'], b_s = eta' cos(theta) cos(g_t);
    a_p = eta'' sqrt(eta^2 - sin^2 theta) cos(g_i) = eta^2 cos(theta) cos(g_i), b_p = b_s.
    """
    a_s = cos_theta * ray.cos_gamma_i
    b = ray.eta_cos_theta_t * ray.cos_gamma_t
    r_s, t_s = _pair(a_s, b)
    r_p, t_p = _pair(eta * eta * a_s, b)
    return Fresnel(r_s, r_p, t_s, t_p)


def fresnel_components(h, theta, eta):
    """Power reflectances (r_s, r_p) of a ray hitting a fiber, computed in the projected plane.

    Args:
      h: offset across the fiber, h = sin(gamma_i), in [-1, 1].
      theta: inclination of the ray to the normal plane, radians, in [-pi/2, pi/2].
      eta: refractive index, >= 1.

    Returns (r_s, r_p), perpendicular and parallel, equal to the 3D Fresnel reflectances at
    the true incidence angle cos(theta_3d) = cos(theta) cos(gamma_i) (seed, section 3).
    """
    h, theta, eta = check_h(h), check_theta(theta), check_eta(eta)
    sin_theta, cos_theta = jnp.sin(theta), jnp.cos(theta)
    fr = fresnel_projected(project(h, sin_theta, cos_theta, eta), cos_theta, eta)
    return fr.r_s, fr.r_p


def fresnel(h, theta, eta):
    """Unpolarised reflectance F = (r_s + r_p) / 2; arguments as :func:`fresnel_components`."""
    r_s, r_p = fresnel_components(h, theta, eta)
    return 0.5 * (r_s + r_p)
