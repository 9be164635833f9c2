"""Readings of a fiber from the 3D ray tracer :mod:`hairjax.reference` (``docs/fitting.md`` §2).

The tracer follows rays through a smooth fiber, circular or elliptical, in 3D (vector Snell,
3D Fresnel, Beer-Lambert along the 3D path) and shares no code with the kernels. A smooth
fiber sends each ray onto the specular cone; roughness is given to it in one of two ways:

- ``roughness="spreads"`` (:func:`tracer_values`): light from each light direction is traced
  at stratified offsets h; longitudinal roughness is a distribution of cuticle tilts (the
  tracer tilts every interface of a ray by its own tilt, alpha + N(0, tilt_std)) and
  azimuthal roughness a Gaussian spread of the exit azimuth (std ``azimuthal_std``). Exit
  directions are histogrammed in (sin theta, phi), where solid angle is uniform, and each
  detector reads the histogram through its aperture. The tracer gives the density
  p(wo | wi) of exit directions for light from wi; the reading is the radiance seen from wo,
  p(wo | wi) W(wi) / W(wo), W the fiber's width projected on the plane normal to the
  direction: W = 2 H(phi) cos(theta), H the half-width of the section's shadow (1 for the
  unit circle). A physical-looking roughness that is not the model's lobes.
- ``roughness="lobes"`` (:func:`lobe_values`): the model's roughness lobes (docs/theory.md
  §6-§7) on the traced smooth fiber. Each detector direction wo is traced as the incident
  one, at K offsets (midpoints in gamma = asin h, the ellipse's smooth variable), and
  reading = sum_p M_p(theta_i; theta_o^(p)) (1/2) int A_p(h) D(phi - Phi_p(h); s) dh
  + M_residual A_{>=p_max} / (2 pi), with A_p and Phi_p the tracer's throughputs and exit
  azimuths, D the trimmed logistic and M_p d'Eon's lobe, both written out here in NumPy from
  their published formulas (d'Eon et al. 2011; Chiang et al. 2016 for the roughness maps and
  the tilt shifts). What the section changes - the paths - comes from the tracer; the
  roughness is exactly the model's, so a fit of the right section can match these data to
  within their noise.

Sections (:class:`hairjax.Circle`, :class:`hairjax.Ellipse`): the tracer's ellipse is
unrotated, so the directions are turned into the section's axes instead (by -rotation, plus
the geometry's per-row ``rotation``); the random orientation (``rotation=None``) draws a
rotation per ray ("spreads", weighted by the intercepted width) or averages over a midpoint
rule of orientations ("lobes").
"""

from __future__ import annotations

import math

import numpy as np

from ._cross_section import Circle, check_cross_section
from ._params import HairParams, validate_params
from ._validate import nonnegative_number

ROUGHNESS = ("spreads", "lobes")


# --- The model's roughness, from the published formulas (NumPy, float64) --------------------


def _longitudinal_variance(beta_m):
    """Chiang et al. 2016, eq. 7: v_0 = (0.726 b + 0.812 b^2 + 3.7 b^20)^2."""
    return (0.726 * beta_m + 0.812 * beta_m**2 + 3.7 * beta_m**20) ** 2


def _azimuthal_scale(beta_n):
    """Chiang et al. 2016, eq. 8: s = sqrt(pi / 8) (0.265 b + 1.194 b^2 + 5.372 b^22)."""
    return math.sqrt(math.pi / 8.0) * (0.265 * beta_n + 1.194 * beta_n**2 + 5.372 * beta_n**22)


def roughness_as_spreads(params: HairParams):
    """The tracer's spreads that stand in for the model's roughness (radians).

    tilt std = sqrt(v_0) / 2 (the R lobe, shifted by twice the tilt, then has the R lobe's
    width sqrt(v_0)); azimuthal std = pi s / sqrt(3) (the standard deviation of the logistic of
    scale s). Approximate correspondences, not identities: fits of roughness to tracer data
    are not expected to return the beta_m, beta_n put in.
    """
    tilt = 0.5 * math.sqrt(_longitudinal_variance(float(params.beta_m)))
    azim = math.pi * _azimuthal_scale(float(params.beta_n)) / math.sqrt(3.0)
    return tilt, azim


def _wrap(x):
    return np.angle(np.exp(1j * x))


def _wrapped_gaussian(x, std):
    total = 0.0
    for k in (-2, -1, 0, 1, 2):
        y = x + 2.0 * np.pi * k
        total = total + np.exp(-0.5 * (y / std) ** 2)
    return total / (np.sqrt(2.0 * np.pi) * std)


def _trimmed_logistic(x, s):
    """The logistic of scale s restricted to [-pi, pi] and renormalised (x wrapped there)."""
    e = np.exp(-np.abs(_wrap(x)) / s)
    return e / (s * (1.0 + e) ** 2) / math.tanh(0.5 * math.pi / s)


def _mp(p, beta_m, alpha, theta_i, theta_o, *, tilt=True):
    """d'Eon's M_p(theta_i; theta_o + k_p alpha), k = (-2, 1, 4), none beyond TRT (nor without
    ``tilt``: the residual lobe), with the lobe variances v_0 (1, 1/4, 4, 4, ...) (log-space Bessel)."""
    v = _longitudinal_variance(beta_m) * ((1.0, 0.25)[p] if p < 2 else 4.0)
    t_o = theta_o + ((-2.0, 1.0, 4.0)[p] * alpha if (p < 3 and tilt) else 0.0)
    from scipy.special import i0e  # on first use: importing scipy.special costs ~0.1 s

    x = np.cos(theta_i) * np.abs(np.cos(t_o)) / v
    return np.exp(
        -math.log(v)
        - math.log1p(-math.exp(-2.0 / v))
        - (1.0 - x * v + np.sin(theta_i) * np.sin(t_o)) / v
        + np.log(i0e(x))
    )


# --- Sections ----------------------------------------------------------------------------------


def _section(cross_section):
    """(reference shape, a, b, mounting rotation or None for the random orientation)."""
    from . import reference

    check_cross_section(cross_section)
    if isinstance(cross_section, Circle):
        return None, 1.0, 1.0, 0.0
    a, b = float(cross_section.a), float(cross_section.b)
    rotation = None if cross_section.random_orientation else float(cross_section.rotation)
    return reference.Ellipse(a, b), a, b, rotation


def _half_width(a, b, phi):
    """Half-width of the shadow of the ellipse (a along y, b along z) for light of azimuth phi."""
    return np.sqrt((a * np.sin(phi)) ** 2 + (b * np.cos(phi)) ** 2)


def _mean_half_width(a, b):
    return float(np.mean(_half_width(a, b, np.pi * (np.arange(4096) + 0.5) / 4096)))


def _direction(theta, phi):
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    return np.stack([np.sin(theta), np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi)], -1)


def _turn(w, angle):
    """Directions (..., 3) turned about the fiber axis by ``angle`` (from y toward z)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([w[..., 0], c * w[..., 1] - s * w[..., 2], s * w[..., 1] + c * w[..., 2]], -1)


def _rotations(geometry, mount):
    """The section's rotation of every sample: mounting rotation plus the rig's, (N,)."""
    rig = np.asarray(geometry.get("rotation", 0.0), dtype=float)
    return np.broadcast_to(mount + rig, np.shape(geometry["theta_i"]))


# --- "spreads": rays from the light, histogrammed --------------------------------------------


def tracer_values(
    params: HairParams,
    geometry,
    *,
    aperture_deg=0.5,
    rays: int = 400_000,
    p_max: int = 4,
    tilt_std_deg=None,
    azimuthal_std_deg=None,
    seed=0,
    sin_bins: int = 2000,
    phi_bins: int = 720,
    chunk: int = 200_000,
    cross_section=Circle(),
):
    """Readings from the 3D ray tracer with the "spreads" roughness, and their Monte Carlo std errors.

    Returns (value (N, C), mc_std (N, C), info dict). See the module docstring for the
    method. ``rays`` per light direction (per light direction in the section's axes); paths
    p < ``p_max`` are traced (the energy of longer paths is reported in ``info["dropped"]``,
    not spread). The Monte Carlo standard error of each value is floored at the reading of
    one ray of throughput 0.1, so that empty bins are not exact.
    """
    from . import reference

    if not isinstance(rays, int) or rays < 1000:
        raise ValueError(f"rays must be a Python int >= 1000, got {rays!r}")
    params = validate_params(params)
    shape, a_axis, b_axis, mount = _section(cross_section)
    random = mount is None
    eta = float(params.eta)
    sigma_a = np.asarray(params.sigma_a, dtype=float).reshape(-1)
    tilt_default, azim_default = roughness_as_spreads(params)
    tilt_std = (
        tilt_default
        if tilt_std_deg is None
        else math.radians(nonnegative_number(tilt_std_deg, "tilt_std_deg"))
    )
    azim_std = (
        azim_default
        if azimuthal_std_deg is None
        else math.radians(nonnegative_number(azimuthal_std_deg, "azimuthal_std_deg"))
    )
    a = math.radians(nonnegative_number(aperture_deg, "aperture_deg"))
    if a == 0.0:
        raise ValueError("aperture_deg must be > 0 for source='reference' (a histogram needs a bin)")
    rng = np.random.default_rng(seed)
    ti, pi_ = np.asarray(geometry["theta_i"]), np.asarray(geometry["phi_i"])
    to, po = np.asarray(geometry["theta_o"]), np.asarray(geometry["phi_o"])
    if shape is not None and not random:
        # In the section's axes (the tracer's ellipse is unrotated).
        rot = _rotations(geometry, mount)
        pi_, po = _wrap(pi_ - rot), _wrap(po - rot)
    n, c = ti.shape[0], sigma_a.shape[0]
    value, mc_std = np.zeros((n, c)), np.zeros((n, c))
    s_edges = np.linspace(-1.0, 1.0, sin_bins + 1)
    p_edges = np.linspace(-np.pi, np.pi, phi_bins + 1)
    p_mid = 0.5 * (p_edges[1:] + p_edges[:-1])
    dropped = []
    mean_width = _mean_half_width(a_axis, b_axis) if random else None
    lights = np.unique(np.stack([ti, pi_], -1), axis=0)
    for t_l, p_l in lights:
        hist = np.zeros((sin_bins, phi_bins, c))
        hist2 = np.zeros((sin_bins, phi_bins, c))
        w_l = np.array([np.sin(t_l), np.cos(t_l) * np.cos(p_l), np.cos(t_l) * np.sin(p_l)])
        lost = 0.0
        for start in range(0, rays, chunk):
            m = min(chunk, rays - start)
            # Stratified offsets across the fiber, one random tilt per ray.
            h = -1.0 + 2.0 * (start + np.arange(m) + rng.uniform(size=m)) / rays
            alpha = float(params.alpha) + tilt_std * rng.standard_normal(m)
            wo, weight = np.tile(w_l, (m, 1)), 1.0
            if random:
                # A rotation per ray, the ray's weight its orientation's intercepted width.
                turn = np.pi * rng.uniform(size=m)
                wo = _turn(wo, -turn)
                weight = (_half_width(a_axis, b_axis, p_l - turn) / mean_width)[:, None]
            res = reference.trace_all(
                wo, h, eta, np.tile(sigma_a, (m, 1)), p_max, shape=shape, alpha=alpha, tol=1e-3
            )
            lost += float(np.sum((res.residual + res.remaining + res.lost) * weight)) / c
            for p in range(p_max):
                d = res.direction[p] if not random else _turn(res.direction[p], turn)
                thr = res.throughput[p] * weight
                ok = np.all(np.isfinite(d), axis=-1) & np.any(thr > 0, axis=-1)
                d, thr = d[ok], thr[ok]
                si = np.clip(
                    np.searchsorted(s_edges, np.clip(d[:, 0], -1.0, 1.0), side="right") - 1, 0, sin_bins - 1
                )
                ph = np.arctan2(d[:, 2], d[:, 1])
                pj = np.clip(np.searchsorted(p_edges, ph, side="right") - 1, 0, phi_bins - 1)
                flat = si * phi_bins + pj
                for ch in range(c):
                    hist[..., ch] += np.bincount(flat, thr[:, ch], sin_bins * phi_bins).reshape(
                        sin_bins, phi_bins
                    )
                    hist2[..., ch] += np.bincount(flat, thr[:, ch] ** 2, sin_bins * phi_bins).reshape(
                        sin_bins, phi_bins
                    )
        dropped.append(lost / rays)
        sel = np.nonzero((ti == t_l) & (pi_ == p_l))[0]
        # Aperture in sin(theta): overlap of each bin with [sin(t_o - a), sin(t_o + a)].
        lo = np.sin(np.clip(to[sel] - a, -np.pi / 2, np.pi / 2))[:, None]
        hi = np.sin(np.clip(to[sel] + a, -np.pi / 2, np.pi / 2))[:, None]
        overlap = np.clip(np.minimum(hi, s_edges[None, 1:]) - np.maximum(lo, s_edges[None, :-1]), 0.0, None)
        b = overlap / (s_edges[1] - s_edges[0]) / (hi - lo)  # per ray in bin: density weight in sin(theta)
        # Azimuthal: roughness spread convolved with the aperture's width in phi (uniform, 2a / cos).
        std = np.sqrt(azim_std**2 + (a / np.cos(to[sel])) ** 2 / 3.0)[:, None]
        k = _wrapped_gaussian(p_mid[None, :] - po[sel][:, None], std)
        # Separable read-out: (b @ hist) then the azimuthal kernel (BLAS, not a naive einsum).
        est = np.einsum("djc,dj->dc", (b @ hist.reshape(sin_bins, -1)).reshape(-1, phi_bins, c), k) / rays
        est2 = (
            np.einsum("djc,dj->dc", ((b**2) @ hist2.reshape(sin_bins, -1)).reshape(-1, phi_bins, c), k**2)
            / rays
        )
        var = np.maximum(est2 - est**2, 0.0) / rays
        # Where few or no rays landed the variance estimate is ~0, not the Poisson truth: floor
        # it at the reading one ray of throughput 0.1 would give (a zero count's 1-sigma scale).
        one_ray = 0.1 * np.max(b, axis=1) * np.max(k, axis=1) / rays
        var = var + (one_ray**2)[:, None]
        factor = (np.cos(t_l) / np.cos(to[sel]))[:, None]
        if shape is not None and not random:
            factor = (
                factor * (_half_width(a_axis, b_axis, p_l) / _half_width(a_axis, b_axis, po[sel]))[:, None]
            )
        value[sel] = est * factor
        mc_std[sel] = np.sqrt(var) * factor
    info = {
        "tilt_std": tilt_std,
        "azimuthal_std": azim_std,
        "dropped": float(np.max(dropped)),
        "rays": rays,
        "p_max": p_max,
    }
    return value, mc_std, info


# --- "lobes": each detector direction traced as the incident one ------------------------------


def lobe_values(
    params: HairParams,
    geometry,
    *,
    rays: int = 2048,
    p_max: int = 3,
    orientations: int = 64,
    cross_section=Circle(),
    chunk: int = 400_000,
):
    """Readings with the model's roughness lobes on the traced smooth fiber (point detectors), (N, C).

    See the module docstring. ``rays``: offsets per detector direction (the midpoint rule in
    gamma = asin h); ``p_max``: explicit lobes, the longer paths forming the residual lobe;
    ``orientations``: the midpoint rule over the rotation for the random orientation.
    """
    from . import reference

    if not isinstance(rays, int) or rays < 16:
        raise ValueError(f"rays must be a Python int >= 16, got {rays!r}")
    params = validate_params(params)
    shape, a_axis, b_axis, mount = _section(cross_section)
    random = mount is None
    eta, alpha = float(params.eta), float(params.alpha)
    beta_m, s = float(params.beta_m), _azimuthal_scale(float(params.beta_n))
    sigma_a = np.asarray(params.sigma_a, dtype=float).reshape(-1)
    ti, pi_ = np.asarray(geometry["theta_i"], float), np.asarray(geometry["phi_i"], float)
    to, po = np.asarray(geometry["theta_o"], float), np.asarray(geometry["phi_o"], float)
    local = po if (shape is None or random) else _wrap(po - _rotations(geometry, mount))
    gamma = np.pi * ((np.arange(rays) + 0.5) / rays - 0.5)
    h, w_h = np.sin(gamma), 0.5 * np.cos(gamma) * np.pi / rays  # sum w_h = 1 (half the integral over h)
    if random:
        turns = np.pi * (np.arange(orientations) + 0.5) / orientations
    else:
        turns = np.zeros(1)
    keys, inverse = np.unique(
        np.stack([to, local if not random else np.zeros_like(po)], -1), axis=0, return_inverse=True
    )
    inverse = inverse.reshape(-1)
    n_rays = turns.size * rays
    per_call = max(1, chunk // n_rays)
    value = np.zeros((to.size, sigma_a.size))
    x_all = _wrap(pi_ - po)  # the scattered azimuth relative to the incident one (rotation-free)
    m_p = [_mp(p, beta_m, alpha, ti, to, tilt=p < p_max) for p in range(p_max + 1)]
    for start in range(0, keys.shape[0], per_call):
        block = keys[start : start + per_call]
        wo = _direction(block[:, None, None, 0], block[:, None, None, 1] - turns[None, :, None])
        wo = np.broadcast_to(wo, (block.shape[0], turns.size, rays, 3)).reshape(-1, 3)
        res = reference.trace_all(
            wo,
            np.tile(h, block.shape[0] * turns.size),
            eta,
            np.tile(sigma_a, (wo.shape[0], 1)),
            p_max,
            shape=shape,
        )
        weight = np.broadcast_to(w_h, (block.shape[0], turns.size, rays)).copy()
        if random:
            width = _half_width(a_axis, b_axis, block[:, None, 1] - turns[None, :])  # (B, J)
            weight *= (width / width.sum(axis=1, keepdims=True))[..., None]
        weight = weight.reshape(block.shape[0], -1)
        thr = res.throughput.reshape(p_max, block.shape[0], -1, sigma_a.size)
        # A path that ends in total internal reflection has no exit direction (the tracer's
        # ``tir`` flag) and no throughput: its azimuth is set to 0, where it adds nothing.
        exit_phi = np.where(res.tir, 0.0, res.phi_diff).reshape(p_max, block.shape[0], -1)
        residual = np.einsum(
            "bk,bkc->bc", weight, (res.residual + res.remaining).reshape(block.shape[0], -1, sigma_a.size)
        )
        for j in range(block.shape[0]):
            sel = np.nonzero(inverse == start + j)[0]
            x = x_all[sel]
            total = m_p[p_max][sel, None] * residual[j] / (2.0 * np.pi)
            for p in range(p_max):
                d = _trimmed_logistic(x[:, None] - exit_phi[p, j][None, :], s) * weight[j][None, :]
                total = total + m_p[p][sel, None] * (d @ thr[p, j])
            value[sel] = total
    return value
