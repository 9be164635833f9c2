"""Directions in pbrt's frame (x along the fiber) decoded into the angles the kernels take.

docs/conventions.md gives the frame: sin(theta) = w.x / |w|, phi = atan2(w.z, w.y).
"""

import jax.numpy as jnp

from ._azimuthal import Azimuth
from ._safe import safe_atan2, safe_sqrt
from ._validate import flag_failed_direction


def direction_inclination(w, flag=False):
    """sin(theta), cos(theta) of directions in pbrt's frame (sin theta = w.x / |w|).

    cos(theta) = sqrt((w.y^2 + w.z^2) / |w|^2) rather than sqrt(1 - sin^2): the latter loses
    all but a few bits near grazing in float32 (2 % error in cos at theta = 89.9 deg).
    Normalising by |w| makes sin^2 + cos^2 = 1 to rounding for any direction the validation
    accepts (unit to 1e-3). sin and cos share no expensive op (x / sqrt(|w|^2) and the sqrt
    of a quotient), so that each is computed from w directly (docs/performance.md,
    Performance invariants: "direction decode without |w|").

    ``flag``: cos(theta) is NaN where w fails the unit-length check
    (:func:`hairjax._validate.flag_failed_direction`; the validation reads it).
    """
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    rho2 = y * y + z * z
    norm2 = x * x + rho2
    nonzero = norm2 > 0
    safe_norm2 = jnp.where(nonzero, norm2, 1.0)
    # The select between sqrt and divide keeps x / sqrt(.) a quotient (not x * rsqrt(.)),
    # which its consumers read once rather than recompute from w.
    sin_theta = jnp.clip(x / jnp.where(nonzero, jnp.sqrt(safe_norm2), 1.0), -1.0, 1.0)
    cos2 = rho2 / safe_norm2
    if flag:
        cos2 = flag_failed_direction(cos2, norm2)
    cos_theta = jnp.minimum(safe_sqrt(cos2), 1.0)
    # Below eps^2 the direction is along the axis to working precision: take cos = 0 exactly,
    # so that derivatives like 1 / cos^2 (at eta = 1) cannot overflow (float32).
    tiny = jnp.finfo(jnp.result_type(cos_theta)).eps ** 2
    # (Written as a select of 0 where cos <= tiny, so that a flag's NaN passes through.)
    cos_theta = jnp.where(cos_theta <= tiny, 0.0, cos_theta)
    return sin_theta, cos_theta


def direction_angles(w):
    """sin(theta), cos(theta), phi of directions in pbrt's frame (:func:`direction_inclination`,
    phi = atan2(w.z, w.y))."""
    sin_theta, cos_theta = direction_inclination(w)
    return sin_theta, cos_theta, safe_atan2(w[..., 2], w[..., 1])


def relative_azimuth(wo, wi) -> Azimuth:
    """e^{i (phi_i - phi_o)} as the product (y_i + i z_i)(y_o - i z_o) = cos t_i cos t_o e^{i phi}.

    No angle is taken: the near-field lobes need only phi - Phi_p, formed from complex
    products (:func:`hairjax._azimuthal.lobe_offset`), and ``.angle`` gives phi in [-pi, pi]
    with one atan2 rather than the difference of two. The lobes depend on phi only through
    wrapped differences. Where either direction lies along the axis (azimuth undefined)
    phi = 0, as atan2 gives there.
    """
    yo, zo, yi, zi = wo[..., 1], wo[..., 2], wi[..., 1], wi[..., 2]
    re, im = yo * yi + zo * zi, yo * zi - zo * yi
    axial = (re == 0) & (im == 0)
    return Azimuth(jnp.where(axial, 1.0, re), im)


def azimuth_direction(w):
    """(cos phi, sin phi) of directions in pbrt's frame: (w.y, w.z) normalised; (1, 0) along the
    axis, where phi = 0 as atan2 gives there (what a non-circular section is traced with)."""
    y, z = w[..., 1], w[..., 2]
    rho2 = y * y + z * z
    nonzero = rho2 > 0
    inv = jnp.where(nonzero, 1.0 / jnp.sqrt(jnp.where(nonzero, rho2, 1.0)), 0.0)
    return jnp.where(nonzero, y * inv, 1.0), z * inv
