"""The projection onto the cross-section plane (docs/theory.md §1-§2).

Every ray that leaves a cylinder lies on one cone around its axis, so refraction can be done
in the plane perpendicular to the axis with the Bravais index

    eta' = sqrt(eta^2 - sin^2 theta) / cos theta,

where theta is the inclination of the ray to that plane. All kernels below take
``sin_theta`` and ``cos_theta`` rather than ``theta``: callers that start from directions
get them without any trigonometric call, and ``cos_theta = 0`` (a ray along the axis) is
handled exactly instead of through ``eta' = inf``.
"""

from typing import NamedTuple

import jax.numpy as jnp

from ._custom_types import Angle, PerSample, Scalar
from ._safe import div_by_nonnegative, safe_sqrt
from ._validate import check_eta, check_theta


def bravais_index(theta: Angle, eta: Scalar) -> PerSample:
    """Bravais index eta'(theta) = sqrt(eta^2 - sin^2 theta) / cos theta (docs/theory.md §2).

    Args:
      theta: inclination of the ray to the normal plane (the seed's gamma), radians, in
        [-pi/2, pi/2].
      eta: refractive index, >= 1.

    Returns eta' >= eta, which grows without bound as |theta| -> pi/2 (it is +inf where
    cos(theta) rounds to 0). Used for Snell's law and the perpendicular Fresnel term.
    """
    theta, eta = check_theta(theta), check_eta(eta)
    sin_theta, cos_theta = jnp.sin(theta), jnp.cos(theta)
    return jnp.sqrt(eta * eta - sin_theta * sin_theta) / cos_theta


def anti_bravais_index(theta: Angle, eta: Scalar) -> PerSample:
    """Anti-Bravais index eta''(theta) = eta^2 cos theta / sqrt(eta^2 - sin^2 theta) (docs/theory.md §3).

    Same arguments as :func:`bravais_index`. eta'' = eta^2 / eta' falls from eta at
    theta = 0 to 0 at |theta| = pi/2; it enters only the parallel Fresnel term.
    """
    theta, eta = check_theta(theta), check_eta(eta)
    sin_theta, cos_theta = jnp.sin(theta), jnp.cos(theta)
    return eta * eta * cos_theta / safe_sqrt(eta * eta - sin_theta * sin_theta)


class ProjectedRay(NamedTuple):
    """The refraction of one ray, in the cross-section plane.

    Fields (unit radius; gamma measured from the surface normal in the projected plane):
      cos_gamma_i: cos of the projected incidence angle, sqrt(1 - h^2).
      sin_gamma_t, cos_gamma_t: projected refraction angle, sin gamma_t = h / eta'.
      eta_cos_theta_t: eta cos(theta_t) = sqrt(eta^2 - sin^2 theta) = eta' cos theta,
        the 3D refraction cosine times eta; > 0 for eta > 1.
    """

    cos_gamma_i: jnp.ndarray
    sin_gamma_t: jnp.ndarray
    cos_gamma_t: jnp.ndarray
    eta_cos_theta_t: jnp.ndarray


def project(h, sin_theta, cos_theta, eta):
    """Snell's law in the cross-section plane with the Bravais index (docs/theory.md §2).

    sin(gamma_t) = h / eta' = h cos(theta) / sqrt(eta^2 - sin^2 theta); written this way it
    stays finite at cos(theta) = 0, where the refracted ray runs along the axis.
    """
    # eta^2 - sin^2 theta written as (eta - 1)(eta + 1) + cos^2 theta: no cancellation at
    # grazing (cos theta -> 0) with eta -> 1, and consistent with the cos_theta given.
    eta_cos_theta_t = safe_sqrt((eta - 1.0) * (eta + 1.0) + cos_theta * cos_theta)
    cos_gamma_i = safe_sqrt(1.0 - h * h)
    sin_gamma_t = div_by_nonnegative(h * cos_theta, eta_cos_theta_t)
    cos_gamma_t = safe_sqrt(1.0 - sin_gamma_t * sin_gamma_t)
    return ProjectedRay(cos_gamma_i, sin_gamma_t, cos_gamma_t, eta_cos_theta_t)
