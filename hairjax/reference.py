"""Independent NumPy float64 3D ray tracer of an infinite dielectric fiber.

This module is the *oracle* against which the library's projected-2D JAX
kernels are tested.  It deliberately shares no code with the rest of
``hairjax``: it imports only :mod:`numpy` and works entirely with full 3D
vectors, without using the Bravais "effective index" reduction.

* refraction uses the vector form of Snell's law,
  ``t = d / eta + (cos_i / eta - cos_t) n`` (Snell, 1621; e.g. Born & Wolf,
  *Principles of Optics*, sec. 1.5),
* reflection uses the mirror law ``r = d - 2 (d . n) n``,
* reflectances are the Fresnel equations evaluated at the true 3D angle
  between the ray and the (possibly tilted) surface normal,
* absorption is Beer-Lambert, ``exp(-sigma_a L)`` along the true 3D length
  ``L`` of the path inside the fiber.

Conventions
-----------
Frame
    ``x`` is the fiber axis; the cross-section lies in the ``y``-``z`` plane.
    Directions are unit 3-vectors ``w``; the inclination ``theta`` satisfies
    ``sin(theta) = w.x`` and the azimuth is ``phi = atan2(w.z, w.y)``.
Directions
    ``wo`` points *outward*, from the fiber toward where the light comes from:
    the incident ray travels along ``d = -wo``.  Exit directions are reported
    pointing outward too, i.e. as the direction in which the light leaves.
Offset ``h`` in ``[-1, 1]``
    Let ``w = (wo.y, wo.z) / |(wo.y, wo.z)|`` and ``w_perp = (-w.z, w.y)``
    (``w`` rotated by +90 degrees).  The projection of the incident ray on the
    ``y``-``z`` plane is the line ``q . w_perp = -h H``, where ``H`` is the
    half-width of the cross-section's shadow perpendicular to ``w`` (``H = 1``
    for the unit circle).  For the unit circle the entry point is
    ``P = cos(gamma_i) w - sin(gamma_i) w_perp`` with ``h = sin(gamma_i)``;
    its normal is ``P`` (azimuth ``phi_o - gamma_i``).  The entry point has
    ``x = 0``.
Paths ``p``
    ``p = 0`` is reflection at entry (R); ``p >= 1`` is refraction into the
    fiber, ``p - 1`` internal reflections and refraction out (TT, TRT, ...).
Throughput
    ``p = 0``: ``F_entry``; ``p >= 1``:
    ``(1 - F_entry) * prod(F_internal) * (1 - F_exit) * exp(-sigma_a L)``,
    with ``F`` the unpolarised Fresnel reflectance (mean of the s and p power
    reflectances), relative index ``eta`` entering and ``1 / eta`` leaving
    (total internal reflection gives ``F = 1`` and a zero throughput for the
    path that would have left there; the internal reflection is still traced
    for the following paths).  Lengths are in units of the fiber radius (for
    the ellipse, in the units of its semi-axes ``a`` and ``b``).
Cuticle tilt ``alpha``
    At every interface (entry, internal reflections, exit) the outward normal
    is tilted toward the fiber axis: ``n = cos(alpha) n_0 + sin(alpha) x_hat``
    with ``n_0`` the untilted outward normal.  **Sign**: with ``alpha > 0``
    the specular (R) exit inclination moves to ``-theta_o + 2 alpha`` (exact
    for a ray through the axis, ``h = 0``; approximately so for other ``h``).
    TT and TRT move the opposite way, by amounts that depend on ``eta`` and
    ``theta_o`` (for ``eta = 1.55``, ``theta_o = 0.3``, ``h = 0``: about
    ``-1.2 alpha`` and ``-4.4 alpha``; compare Marschner et al. 2003, who
    shift R, TT, TRT by ``-2 alpha'``, ``alpha'``, ``3 alpha'`` in their own
    sign convention).  With tilt the cone property
    ``theta_exit = -theta_o`` holds only approximately.  ``alpha`` may be a
    scalar or have one value per ray, so that roughness can be simulated as a
    distribution of tilts.

Rays for which the tilted geometry is inconsistent (the tilted facet faces
away from the ray, or a refracted/reflected ray inside does not head back into
the cross-section) are flagged ``valid = False`` and carry zero throughput on
the affected paths; :func:`trace_all` reports their energy as ``lost``.  This
cannot happen with ``alpha = 0``.  Light leaving the
fiber is never traced back into it (no re-entry).
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Ellipse",
    "Circle",
    "fresnel_3d",
    "fresnel_unpolarized",
    "reflect",
    "refract",
    "entry_point",
    "TraceResult",
    "AllPathsResult",
    "trace",
    "trace_all",
    "wrap_angle",
]

#: Tolerance on ``|wo| - 1`` accepted by the tracer.
UNIT_TOL = 1e-9
#: Cosines this negative (round-off) are still treated as grazing (0).
_COS_TOL = 1e-12


# ----------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------
def _dot(a, b):
    return np.einsum("...i,...i->...", a, b)


def _normalize(v):
    n = np.sqrt(_dot(v, v))
    return v / np.where(n > 0.0, n, 1.0)[..., None]


def wrap_angle(x):
    """Wrap angles to the interval ``(-pi, pi]``.

    Parameters
    ----------
    x : array_like
        Angles in radians.

    Returns
    -------
    numpy.ndarray
        ``x`` shifted by a multiple of ``2 pi`` into ``(-pi, pi]``.
    """
    x = np.asarray(x, dtype=np.float64)
    return np.pi - np.mod(np.pi - x, 2.0 * np.pi)


def _finite_array(x, name, dtype=np.float64):
    try:
        arr = np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real number or array of real numbers") from exc
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (got non-finite values)")
    return arr


# ----------------------------------------------------------------------------
# cross-sections
# ----------------------------------------------------------------------------
class Ellipse:
    """Elliptical fiber cross-section ``(y / a)^2 + (z / b)^2 = 1``.

    Parameters
    ----------
    a : float
        Semi-axis along ``y`` (> 0).
    b : float
        Semi-axis along ``z`` (> 0).

    Notes
    -----
    All methods take 2D points / directions in the ``y``-``z`` plane as
    arrays of shape ``(N, 2)``.  Because the fiber is invariant along ``x``,
    intersecting a 3D ray ``o + t d`` with the fiber reduces to intersecting
    the 2D line ``o_yz + t d_yz`` with the cross-section; passing the
    (unnormalised) projection ``d_yz`` of a unit 3D direction makes ``t`` the
    3D distance travelled.
    """

    def __init__(self, a: float = 1.0, b: float = 1.0):
        for name, v in (("a", a), ("b", b)):
            if not isinstance(v, numbers.Real) or not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a finite real number > 0 (got {v!r})")
        self.a = float(a)
        self.b = float(b)

    def __repr__(self):
        return f"{type(self).__name__}(a={self.a!r}, b={self.b!r})"

    def _quadratic(self, q, d):
        ia2 = 1.0 / self.a**2
        ib2 = 1.0 / self.b**2
        A = d[..., 0] ** 2 * ia2 + d[..., 1] ** 2 * ib2
        B = 2.0 * (q[..., 0] * d[..., 0] * ia2 + q[..., 1] * d[..., 1] * ib2)
        C = q[..., 0] ** 2 * ia2 + q[..., 1] ** 2 * ib2 - 1.0
        return A, B, C

    def intersect(self, q, d):
        """Intersect the lines ``q + t d`` with the boundary.

        Parameters
        ----------
        q : ndarray, shape (N, 2)
            Points on the lines.
        d : ndarray, shape (N, 2)
            Line directions (need not be unit; ``t`` is in units of ``|d|^-1``).

        Returns
        -------
        t_near, t_far : ndarray, shape (N,)
            The two roots, ``t_near <= t_far`` (computed with the numerically
            stable form of the quadratic formula).  Where the line misses the
            boundary the discriminant is clipped to 0 (closest approach).
        hit : ndarray of bool, shape (N,)
            Whether the line truly meets the boundary (discriminant >= 0 and
            ``d != 0``).
        """
        q = np.asarray(q, dtype=np.float64)
        d = np.asarray(d, dtype=np.float64)
        A, B, C = self._quadratic(q, d)
        disc = B * B - 4.0 * A * C
        hit = (disc >= 0.0) & (A > 0.0)
        sq = np.sqrt(np.maximum(disc, 0.0))
        qq = -0.5 * (B + np.where(B >= 0.0, sq, -sq))
        safe_A = np.where(A > 0.0, A, 1.0)
        safe_qq = np.where(qq != 0.0, qq, 1.0)
        r1 = np.where(A > 0.0, qq / safe_A, 0.0)
        r2 = np.where(qq != 0.0, C / safe_qq, 0.0)
        return np.minimum(r1, r2), np.maximum(r1, r2), hit

    def normal(self, q):
        """Outward unit normal at boundary points.

        Parameters
        ----------
        q : ndarray, shape (N, 2)
            Points on the boundary.

        Returns
        -------
        ndarray, shape (N, 2)
            ``(y / a^2, z / b^2)`` normalised to unit length.
        """
        q = np.asarray(q, dtype=np.float64)
        g = np.stack([q[..., 0] / self.a**2, q[..., 1] / self.b**2], axis=-1)
        return _normalize(g)

    def half_width(self, u):
        """Support function: half-width of the shadow measured along ``u``.

        Parameters
        ----------
        u : ndarray, shape (N, 2)
            Unit directions (for the tracer, ``w_perp``).

        Returns
        -------
        ndarray, shape (N,)
            ``max_{q in shape} q . u = sqrt(a^2 u_y^2 + b^2 u_z^2)``.
        """
        u = np.asarray(u, dtype=np.float64)
        return np.sqrt((self.a * u[..., 0]) ** 2 + (self.b * u[..., 1]) ** 2)

    def project(self, q):
        """Radially rescale points onto the boundary (removes round-off drift).

        Parameters
        ----------
        q : ndarray, shape (N, 2)

        Returns
        -------
        ndarray, shape (N, 2)
            ``q / sqrt((y / a)^2 + (z / b)^2)``.
        """
        q = np.asarray(q, dtype=np.float64)
        s = np.sqrt((q[..., 0] / self.a) ** 2 + (q[..., 1] / self.b) ** 2)
        return q / np.where(s > 0.0, s, 1.0)[..., None]


class Circle(Ellipse):
    """Unit-circle fiber cross-section (``Ellipse(1, 1)``)."""

    def __init__(self):
        super().__init__(1.0, 1.0)

    def __repr__(self):
        return "Circle()"


# ----------------------------------------------------------------------------
# Fresnel and vector Snell
# ----------------------------------------------------------------------------
def _fresnel(c, eta):
    """Core Fresnel evaluation on clipped cosines; returns rs, rp, cos_t, tir."""
    sin2_t = (1.0 - c) * (1.0 + c) / (eta * eta)
    tir = sin2_t >= 1.0
    cos_t = np.sqrt(np.maximum(1.0 - sin2_t, 0.0))
    rs_num = c - eta * cos_t
    rs_den = c + eta * cos_t
    rp_num = eta * c - cos_t
    rp_den = eta * c + cos_t
    rs_ok = rs_den > 0.0
    rp_ok = rp_den > 0.0
    rs = np.where(rs_ok, (rs_num / np.where(rs_ok, rs_den, 1.0)) ** 2, 1.0)
    rp = np.where(rp_ok, (rp_num / np.where(rp_ok, rp_den, 1.0)) ** 2, 1.0)
    rs = np.where(tir, 1.0, rs)
    rp = np.where(tir, 1.0, rp)
    return rs, rp, cos_t, tir


def fresnel_3d(cos_theta_i, eta):
    """Fresnel power reflectances of a dielectric interface.

    Fresnel equations (e.g. Born & Wolf, *Principles of Optics*, sec. 1.5.2)
    with Snell's law ``sin(theta_t) = sin(theta_i) / eta``::

        r_s = ((cos_i - eta cos_t) / (cos_i + eta cos_t))^2
        r_p = ((eta cos_i - cos_t) / (eta cos_i + cos_t))^2

    Parameters
    ----------
    cos_theta_i : array_like
        Cosine of the true (3D) angle between the incident ray and the surface
        normal, in ``[0, 1]`` (values within 1e-12 outside are clipped).
    eta : array_like
        Relative index ``n_transmitted / n_incident`` (> 0; use ``1 / eta``
        for light leaving the fiber).  Broadcasts against ``cos_theta_i``.

    Returns
    -------
    r_s, r_p : numpy.ndarray
        Power reflectances for s (perpendicular, TE) and p (parallel, TM)
        polarisation.  Both are 1 under total internal reflection and at
        grazing incidence.
    """
    c = _finite_array(cos_theta_i, "cos_theta_i")
    e = _finite_array(eta, "eta")
    if np.any(c < -_COS_TOL) or np.any(c > 1.0 + _COS_TOL):
        raise ValueError("cos_theta_i must lie in [0, 1]")
    if np.any(e <= 0.0):
        raise ValueError("eta must be > 0 (relative index n_t / n_i)")
    c, e = np.broadcast_arrays(np.clip(c, 0.0, 1.0), e)
    rs, rp, _, _ = _fresnel(c, e)
    return rs, rp


def fresnel_unpolarized(cos_theta_i, eta):
    """Unpolarised Fresnel reflectance ``(r_s + r_p) / 2``.

    Parameters
    ----------
    cos_theta_i, eta : array_like
        As in :func:`fresnel_3d`.

    Returns
    -------
    numpy.ndarray
        Mean of the s and p power reflectances (1 under total internal
        reflection).
    """
    rs, rp = fresnel_3d(cos_theta_i, eta)
    return 0.5 * (rs + rp)


def reflect(d, n):
    """Mirror-reflect directions about unit normals.

    Parameters
    ----------
    d : ndarray, shape (..., 3)
        Propagation directions (unit).
    n : ndarray, shape (..., 3)
        Unit normals (either orientation).

    Returns
    -------
    numpy.ndarray, shape (..., 3)
        ``d - 2 (d . n) n`` (law of reflection).
    """
    d = np.asarray(d, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    return d - 2.0 * _dot(d, n)[..., None] * n


def refract(d, n, eta):
    """Refract directions with the vector form of Snell's law.

    Parameters
    ----------
    d : ndarray, shape (..., 3)
        Unit propagation directions of the incident rays.
    n : ndarray, shape (..., 3)
        Unit normals on the *incident* side (``d . n <= 0``).
    eta : array_like
        Relative index ``n_t / n_i``.

    Returns
    -------
    t : numpy.ndarray, shape (..., 3)
        Transmitted unit directions ``d / eta + (cos_i / eta - cos_t) n``
        with ``cos_i = -d . n`` and ``sin_t = sin_i / eta`` (Snell's law);
        NaN where total internal reflection occurs.
    tir : numpy.ndarray of bool, shape (...)
        Total internal reflection mask.
    """
    d = np.asarray(d, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    eta = np.asarray(eta, dtype=np.float64)
    c = np.clip(-_dot(d, n), 0.0, 1.0)
    _, _, cos_t, tir = _fresnel(c, eta)
    t = _refract_dir(d, n, c, eta, cos_t)
    return np.where(tir[..., None], np.nan, t), tir


def _refract_dir(d, n, c, eta, cos_t):
    return d / eta[..., None] + (c / eta - cos_t)[..., None] * n


def _tilt(n0_yz, alpha):
    """3D tilted outward normal from a 2D untilted normal."""
    ca = np.cos(alpha)
    sa = np.sin(alpha)
    return np.stack(
        [sa * np.ones_like(n0_yz[..., 0]), ca * n0_yz[..., 0], ca * n0_yz[..., 1]],
        axis=-1,
    )


# ----------------------------------------------------------------------------
# input validation
# ----------------------------------------------------------------------------
def _check_shape(shape):
    if shape is None:
        return Circle()
    if not isinstance(shape, Ellipse):
        raise ValueError("shape must be a Circle() or Ellipse(a, b) instance (or None)")
    return shape


def _check_p(p, name="p"):
    if isinstance(p, (bool, np.bool_)) or not isinstance(p, numbers.Integral):
        raise ValueError(f"{name} must be an integer >= 0 (got {p!r})")
    if p < 0:
        raise ValueError(f"{name} must be an integer >= 0 (got {p!r})")
    return int(p)


def _prepare(wo, h, eta, sigma_a, alpha):
    wo = _finite_array(wo, "wo")
    if wo.ndim == 1:
        wo = wo[None, :]
    if wo.ndim != 2 or wo.shape[-1] != 3:
        raise ValueError(f"wo must have shape (3,) or (N, 3) (got {wo.shape})")
    norm = np.sqrt(_dot(wo, wo))
    if np.any(np.abs(norm - 1.0) > UNIT_TOL):
        raise ValueError(f"wo must be unit 3-vectors (| |wo| - 1 | <= {UNIT_TOL})")
    wo = wo / norm[:, None]
    if np.any(np.hypot(wo[:, 1], wo[:, 2]) <= 1e-12):
        raise ValueError(
            "wo must not be parallel to the fiber axis x (need |theta_o| < pi/2, i.e. wo.y^2 + wo.z^2 > 0)"
        )

    h = _finite_array(h, "h")
    if h.ndim > 1:
        raise ValueError(f"h must be a scalar or have shape (N,) (got {h.shape})")
    if np.any(np.abs(h) > 1.0):
        raise ValueError("h must lie in [-1, 1]")

    eta = _finite_array(eta, "eta")
    if eta.ndim > 1:
        raise ValueError(f"eta must be a scalar or have shape (N,) (got {eta.shape})")
    if np.any(eta < 1.0):
        raise ValueError("eta must be >= 1 (relative index of the fiber)")

    alpha = _finite_array(alpha, "alpha")
    if alpha.ndim > 1:
        raise ValueError(f"alpha must be a scalar or have shape (N,) (got {alpha.shape})")
    if np.any(np.abs(alpha) >= 0.5 * np.pi):
        raise ValueError("alpha must lie in (-pi/2, pi/2) radians")

    sigma = _finite_array(sigma_a, "sigma_a")
    if sigma.ndim > 2:
        raise ValueError(f"sigma_a must be a scalar, shape (N,) or shape (N, C) (got {sigma.shape})")
    if np.any(sigma < 0.0):
        raise ValueError("sigma_a must be >= 0")

    lead = [wo.shape[0], h.shape, eta.shape, alpha.shape]
    try:
        n_shape = np.broadcast_shapes((lead[0],), *lead[1:], sigma.shape[:1] if sigma.ndim else ())
    except ValueError as exc:
        raise ValueError("wo, h, eta, alpha and sigma_a have incompatible numbers of rays") from exc
    N = n_shape[0] if n_shape else 1
    wo = np.broadcast_to(wo, (N, 3))
    h = np.broadcast_to(h, (N,)).astype(np.float64)
    eta = np.broadcast_to(eta, (N,)).astype(np.float64)
    alpha = np.broadcast_to(alpha, (N,)).astype(np.float64)
    channels = sigma.ndim == 2
    if sigma.ndim == 0:
        sigma = np.broadcast_to(sigma, (N, 1))
    elif sigma.ndim == 1:
        sigma = np.broadcast_to(sigma, (N,))[:, None]
    else:
        sigma = np.broadcast_to(sigma, (N, sigma.shape[1]))
    return wo, h, eta, alpha, np.ascontiguousarray(sigma), channels


# ----------------------------------------------------------------------------
# tracing core
# ----------------------------------------------------------------------------
def entry_point(wo, h, shape=None):
    """Entry point and outward normal of the incident ray on the cross-section.

    Parameters
    ----------
    wo : ndarray, shape (N, 3) or (3,)
        Outward unit directions toward the light.
    h : array_like, shape (N,) or scalar
        Offsets in ``[-1, 1]``.
    shape : Ellipse or Circle, optional
        Cross-section (default ``Circle()``).

    Returns
    -------
    point : numpy.ndarray, shape (N, 2)
        Entry point ``q`` in the ``y``-``z`` plane: the intersection of the
        line ``q . w_perp = -h H`` with the boundary that faces the light.
    normal : numpy.ndarray, shape (N, 2)
        Untilted outward unit normal at ``point``.
    """
    shape = _check_shape(shape)
    wo, h, _, _, _, _ = _prepare(wo, h, 1.0, 0.0, 0.0)
    return _entry_geometry(wo, h, shape)


def _entry_geometry(wo, h, shape):
    w = _normalize(wo[:, 1:])
    wp = np.stack([-w[:, 1], w[:, 0]], axis=-1)
    H = shape.half_width(wp)
    q0 = -(h * H)[:, None] * wp
    # In the scaled frame (y / a, z / b) the ellipse is the unit circle and
    # the line q0 + s w lies at distance |h| from the origin (the affine map
    # sends the two tangent lines h = +-1 to tangents), so the discriminant
    # is |W|^2 (1 - h^2) exactly; this keeps grazing rays (|h| = 1) exact.
    Q0 = q0 / np.array([shape.a, shape.b])
    W = w / np.array([shape.a, shape.b])
    W2 = _dot(W, W)
    s_far = (-_dot(Q0, W) + np.sqrt(W2 * (1.0 - h) * (1.0 + h))) / W2
    P = shape.project(q0 + s_far[:, None] * w)
    return P, shape.normal(P)


@dataclass
class _State:
    q: np.ndarray  # (M, 2) current boundary point (y, z)
    x: np.ndarray  # (M,)   current x
    d: np.ndarray  # (M, 3) direction of travel inside
    L: np.ndarray  # (M,)   length travelled inside
    weight: np.ndarray  # (M, C) (1 - F0) prod(F_internal), without absorption
    eta: np.ndarray
    alpha: np.ndarray
    sigma: np.ndarray  # (M, C)
    valid: np.ndarray  # (M,) bool

    def take(self, idx):
        return _State(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


def _entry(wo, h, eta, alpha, sigma, shape):
    P, n0 = _entry_geometry(wo, h, shape)
    n = _tilt(n0, alpha)
    d = -wo
    cos_raw = _dot(wo, n)
    valid_entry = cos_raw >= -_COS_TOL
    c = np.clip(cos_raw, 0.0, 1.0)
    rs, rp, cos_t, _ = _fresnel(c, eta)
    F0 = 0.5 * (rs + rp)
    r = _normalize(d + 2.0 * c[:, None] * n)
    t = _normalize(_refract_dir(d, n, c, eta, cos_t))
    inward = _dot(t[:, 1:], n0) < 0.0
    point = np.concatenate([np.zeros((wo.shape[0], 1)), P], axis=1)
    ones = np.ones_like(sigma)
    weight = np.where(valid_entry & inward, 1.0 - F0, 0.0)[:, None] * ones
    lost = np.where(valid_entry, np.where(inward, 0.0, 1.0 - F0), 1.0)[:, None] * ones
    state = _State(
        q=P,
        x=np.zeros(wo.shape[0]),
        d=t,
        L=np.zeros(wo.shape[0]),
        weight=weight,
        eta=eta,
        alpha=alpha,
        sigma=sigma,
        valid=valid_entry & inward,
    )
    return dict(F=F0, direction=r, point=point, valid=valid_entry, lost=lost), state


def _step(state, shape):
    """Propagate to the next boundary hit; return (event, new_state)."""
    dyz = state.d[:, 1:]
    _, t_far, _ = shape.intersect(state.q, dyz)
    seg = np.maximum(t_far, 0.0)
    q = shape.project(state.q + seg[:, None] * dyz)
    x = state.x + seg * state.d[:, 0]
    L = state.L + seg
    n0 = shape.normal(q)
    n = _tilt(n0, state.alpha)
    cos_raw = _dot(state.d, n)
    valid = state.valid & (cos_raw >= -_COS_TOL)
    c = np.clip(cos_raw, 0.0, 1.0)
    inv_eta = 1.0 / state.eta
    rs, rp, cos_t, tir = _fresnel(c, inv_eta)
    F = 0.5 * (rs + rp)
    # refraction out: incident-side normal is -n
    t = _normalize(_refract_dir(state.d, -n, c, inv_eta, cos_t))
    t = np.where(tir[:, None], np.nan, t)
    r = _normalize(state.d - 2.0 * c[:, None] * n)
    atten = np.exp(-state.sigma * L[:, None])
    out = np.where(valid[:, None], state.weight * (1.0 - F)[:, None] * atten, 0.0)
    inward = _dot(r[:, 1:], n0) < 0.0
    keep = valid & inward
    new_weight = np.where(keep[:, None], state.weight * F[:, None], 0.0)
    # energy of rays whose tilted geometry became inconsistent at this hit
    lost = np.where(
        (state.valid & ~valid)[:, None],
        state.weight * atten,
        np.where((valid & ~inward)[:, None], state.weight * F[:, None] * atten, 0.0),
    )
    point = np.concatenate([x[:, None], q], axis=1)
    event = dict(F=F, direction=t, point=point, throughput=out, tir=tir, valid=valid, L=L, lost=lost)
    new_state = _State(
        q=q,
        x=x,
        d=r,
        L=L,
        weight=new_weight,
        eta=state.eta,
        alpha=state.alpha,
        sigma=state.sigma,
        valid=keep,
    )
    remaining = new_weight * atten
    return event, new_state, remaining


def _phi_diff(direction, wo):
    phi_o = np.arctan2(wo[..., 2], wo[..., 1])
    phi = np.arctan2(direction[..., 2], direction[..., 1])
    return wrap_angle(phi - phi_o)


def _theta(direction):
    return np.arcsin(np.clip(direction[..., 0], -1.0, 1.0))


@dataclass
class TraceResult:
    """Result of :func:`trace` for one path ``p`` (``N`` rays).

    Attributes
    ----------
    throughput : ndarray, shape (N,) or (N, C)
        Energy fraction leaving along path ``p`` (see module docstring);
        ``(N, C)`` when ``sigma_a`` had a channel axis.
    direction : ndarray, shape (N, 3)
        Outward unit exit direction (NaN where the exit is totally internally
        reflected, ``tir``).
    theta : ndarray, shape (N,)
        Exit inclination ``asin(direction.x)``.
    phi_diff : ndarray, shape (N,)
        Exit azimuth minus ``phi_o``, wrapped to ``(-pi, pi]``.
    path_length : ndarray, shape (N,)
        3D length travelled inside the fiber (0 for ``p = 0``).
    points : ndarray, shape (N, p + 1, 3)
        Interaction points ``(x, y, z)``: entry, internal reflections, exit.
    fresnel : ndarray, shape (N, p + 1)
        Unpolarised Fresnel reflectances at each interaction, in order
        (entry, internal reflections, exit).
    tir : ndarray of bool, shape (N,)
        Total internal reflection at the exit interface (always False for
        ``p = 0``); the throughput is then 0.
    valid : ndarray of bool, shape (N,)
        False where the tilted geometry was inconsistent (throughput 0).
    """

    throughput: np.ndarray
    direction: np.ndarray
    theta: np.ndarray
    phi_diff: np.ndarray
    path_length: np.ndarray
    points: np.ndarray
    fresnel: np.ndarray
    tir: np.ndarray
    valid: np.ndarray


def trace(wo, h, eta, sigma_a, p, shape=None, alpha=0.0):
    """Trace path ``p`` of rays through an infinite dielectric fiber in 3D.

    Parameters
    ----------
    wo : array_like, shape (N, 3) or (3,)
        Outward unit directions toward the light (incident ray along ``-wo``).
    h : array_like, shape (N,) or scalar
        Offsets in ``[-1, 1]`` (see module docstring).
    eta : array_like, shape (N,) or scalar
        Relative refractive index of the fiber (>= 1).
    sigma_a : array_like, scalar, (N,) or (N, C)
        Absorption coefficient per unit length (>= 0); a trailing channel
        axis ``C`` gives a throughput of shape ``(N, C)``.
    p : int
        Path index (>= 0): 0 = R, 1 = TT, 2 = TRT, ...
    shape : Circle or Ellipse, optional
        Cross-section (default ``Circle()``).
    alpha : array_like, shape (N,) or scalar, optional
        Cuticle tilt in radians, ``|alpha| < pi/2`` (default 0); see the
        module docstring for the sign convention.

    Returns
    -------
    TraceResult
        Throughput (Fresnel equations at the true 3D angles, Beer-Lambert
        absorption along the 3D path), outward exit direction, exit angles,
        path length, interaction points, Fresnel factors and flags.

    Raises
    ------
    ValueError
        For ``|h| > 1``, ``eta < 1``, ``sigma_a < 0``, non-unit or non-finite
        ``wo``, ``p < 0`` or other malformed arguments.
    """
    p = _check_p(p)
    shape = _check_shape(shape)
    wo, h, eta, alpha, sigma, channels = _prepare(wo, h, eta, sigma_a, alpha)
    N = wo.shape[0]
    ev0, state = _entry(wo, h, eta, alpha, sigma, shape)
    points = [ev0["point"]]
    fres = [ev0["F"]]
    if p == 0:
        thr = np.where(ev0["valid"][:, None], ev0["F"][:, None] * np.ones_like(sigma), 0.0)
        direction = ev0["direction"]
        L = np.zeros(N)
        tir = np.zeros(N, dtype=bool)
        valid = ev0["valid"]
    else:
        for _ in range(p):
            ev, state, _ = _step(state, shape)
            points.append(ev["point"])
            fres.append(ev["F"])
        thr = ev["throughput"]
        direction = ev["direction"]
        L = ev["L"]
        tir = ev["tir"]
        valid = ev["valid"]
    if not channels:
        thr = thr[:, 0]
    return TraceResult(
        throughput=thr,
        direction=direction,
        theta=_theta(direction),
        phi_diff=_phi_diff(direction, wo),
        path_length=L,
        points=np.stack(points, axis=1),
        fresnel=np.stack(fres, axis=1),
        tir=tir,
        valid=valid,
    )


@dataclass
class AllPathsResult:
    """Result of :func:`trace_all` (``P = p_max`` paths, ``N`` rays).

    Attributes
    ----------
    throughput : ndarray, shape (P, N) or (P, N, C)
        Throughput of paths ``p = 0 .. P - 1``.
    residual : ndarray, shape (N,) or (N, C)
        Total throughput of all paths ``p >= P``, obtained by tracing further
        internal reflections until the energy left inside is below ``tol``.
    remaining : ndarray, shape (N,) or (N, C)
        Energy still inside when tracing stopped (``<= tol`` unless
        ``max_events`` was reached).
    lost : ndarray, shape (N,) or (N, C)
        Energy of rays whose tilted geometry became inconsistent (see the
        module docstring; always 0 for ``alpha = 0``).  At ``sigma_a = 0``,
        ``throughput.sum(0) + residual + remaining + lost == 1``.
    direction : ndarray, shape (P, N, 3)
        Outward exit directions of each path (NaN under TIR).
    theta, phi_diff, path_length : ndarray, shape (P, N)
        Exit inclination, wrapped exit azimuth difference and 3D path length
        inside of each path.
    tir, valid : ndarray of bool, shape (P, N)
        Per-path TIR-at-exit and validity flags (see :class:`TraceResult`).
    n_events : int
        Number of internal interactions traced (the longest ray).
    """

    throughput: np.ndarray
    residual: np.ndarray
    remaining: np.ndarray
    lost: np.ndarray
    direction: np.ndarray
    theta: np.ndarray
    phi_diff: np.ndarray
    path_length: np.ndarray
    tir: np.ndarray
    valid: np.ndarray
    n_events: int


def trace_all(wo, h, eta, sigma_a, p_max, shape=None, alpha=0.0, tol=1e-15, max_events=10**6):
    """Trace paths ``p = 0 .. p_max - 1`` and the residual of all longer ones.

    Parameters
    ----------
    wo, h, eta, sigma_a, shape, alpha
        As in :func:`trace`.
    p_max : int
        Number of explicit paths (>= 0).
    tol : float, optional
        Tracing of a ray continues until the energy it still has inside the
        fiber (including absorption so far) is ``<= tol`` (default 1e-15).
    max_events : int, optional
        Safety cap on the number of internal interactions (default 10**6);
        energy left when it is hit is reported in ``remaining``.

    Returns
    -------
    AllPathsResult
        Per-path throughputs (Fresnel equations at the true 3D angles,
        Beer-Lambert absorption along the 3D path), exit geometry, the
        residual of paths ``p >= p_max``, the energy left inside and the
        energy lost to inconsistent tilted geometry.  At ``sigma_a = 0`` and
        ``alpha = 0`` throughputs + residual sum to 1.

    Notes
    -----
    With a cuticle tilt every internal reflection about
    ``n = cos(alpha) n_0 + sin(alpha) x_hat`` lowers ``d.x`` by
    ``2 cos_i sin(alpha)``, so long internal paths drift toward the axis and
    eventually meet a facet from behind; that energy is reported in ``lost``
    (tracing does not invent a continuation the model does not define).
    """
    p_max = _check_p(p_max, "p_max")
    max_events = _check_p(max_events, "max_events")
    tol = float(tol)
    if not np.isfinite(tol) or tol <= 0.0:
        raise ValueError("tol must be a finite number > 0")
    shape = _check_shape(shape)
    wo, h, eta, alpha, sigma, channels = _prepare(wo, h, eta, sigma_a, alpha)
    N, C = sigma.shape
    thr = np.zeros((p_max, N, C))
    direction = np.full((p_max, N, 3), np.nan)
    L = np.zeros((p_max, N))
    tir = np.zeros((p_max, N), dtype=bool)
    valid = np.zeros((p_max, N), dtype=bool)
    residual = np.zeros((N, C))
    remaining = np.zeros((N, C))

    ev0, state = _entry(wo, h, eta, alpha, sigma, shape)
    lost = ev0["lost"].copy()
    thr0 = np.where(ev0["valid"][:, None], ev0["F"][:, None] * np.ones((N, C)), 0.0)
    if p_max > 0:
        thr[0] = thr0
        direction[0] = ev0["direction"]
        valid[0] = ev0["valid"]
    else:
        residual += thr0
    idx = np.arange(N)
    rem = state.weight.copy()
    if p_max <= 1:
        keep = rem.max(axis=1) > tol
        remaining[idx[~keep]] = rem[~keep]
        idx, state = idx[keep], state.take(keep)
    k = 0
    while idx.size and k < max_events:
        k += 1
        ev, state, rem = _step(state, shape)
        lost[idx] += ev["lost"]
        if k < p_max:
            thr[k] = ev["throughput"]
            direction[k] = ev["direction"]
            L[k] = ev["L"]
            tir[k] = ev["tir"]
            valid[k] = ev["valid"]
        else:
            residual[idx] += ev["throughput"]
        if k >= p_max - 1:
            keep = rem.max(axis=1) > tol
            remaining[idx[~keep]] = rem[~keep]
            idx, state, rem = idx[keep], state.take(keep), rem[keep]
    remaining[idx] = rem
    if not channels:
        thr, residual, remaining, lost = thr[..., 0], residual[:, 0], remaining[:, 0], lost[:, 0]
    return AllPathsResult(
        throughput=thr,
        residual=residual,
        remaining=remaining,
        lost=lost,
        direction=direction,
        theta=_theta(direction),
        phi_diff=_phi_diff(direction, wo[None]),
        path_length=L,
        tir=tir,
        valid=valid,
        n_events=k,
    )
