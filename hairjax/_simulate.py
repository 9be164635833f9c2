"""Synthetic goniophotometer measurements of one fiber (``docs/fitting.md``).

A goniophotometer (Marschner et al. 2003, section 3) holds the fiber along x and a light at a
fixed direction wi, and moves a detector of small angular aperture over directions wo:

- *azimuthal scans*: theta_o fixed on the specular cone (theta_o = -theta_i) or near it
  (theta_o = -theta_i + offset), phi_o swept over the circle;
- *incidence-plane scans*: phi_o = phi_i (the R side) or phi_i + 180 deg (the TT side), theta_o
  swept; detector positions within ``exclude_deg`` of the light are dropped (the detector
  would block the source).

What a detector reads is the fiber's radiance per unit irradiance, averaged over the
aperture: ``scale * bcsdf_far(params, wo, wi)`` for the model (wo = detector, wi = light;
the bracket ``f |cos theta_i|`` of pbrt). Noise is multiplicative and additive,
    v = scale * (m (1 + e_rel n_1) + e_add max_c n_2),   n_1, n_2 ~ N(0, 1),
with ``max_c`` the largest clean value of the channel, and optional outliers.

Two sources:

- ``source="model"``: the far-field model itself (by default its high-accuracy
  ``azimuthal="reference"`` quadrature), averaged over the aperture by a polar Gauss rule.
- ``source="reference"``: the independent 3D ray tracer :mod:`hairjax.reference`, so that a fit
  is tested without the inverse crime. Rays from the light hit the fiber at stratified offsets
  h; longitudinal roughness is a distribution of cuticle tilts, alpha + N(0, tilt_std) per ray
  (the tracer tilts every interface of the ray by it); azimuthal roughness is a Gaussian
  spread of the exit azimuth (a random rotation about the fiber axis, std
  ``azimuthal_std``), which is not the model's logistic. Exit directions are histogrammed in
  (sin theta, phi) - coordinates in which solid angle is uniform - and each detector reads the
  histogram through its aperture (a top-hat in sin theta and the azimuthal spread in phi).
  The tracer gives the density p(wo | wi) of exit directions for light from wi; by
  reciprocity of the differential cross section the model's quantity is
  p(wo | wi) cos(theta_i) / cos(theta_o). The Monte Carlo standard error of each value
  (floored at the reading of one ray of throughput 0.1, so that empty bins are not exact)
  is added in quadrature to the stated ``sigma``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._azimuthal import azimuthal_scale
from ._bcsdf import REFERENCE_ORDER, REFERENCE_PANELS, bcsdf_far
from ._longitudinal import longitudinal_variance
from ._params import HairParams, validate_params
from ._quadrature import disc_rule, offset_directions
from ._tuning import SIMULATE_NODE_EVALUATIONS
from ._validate import choice_option, int_option
from .io import ANGLE_COLUMNS, Measurements, direction

SOURCES = ("model", "reference")


def _check_nonneg(x, name):
    x = float(x)
    if not (math.isfinite(x) and x >= 0.0):
        raise ValueError(f"{name} must be finite and >= 0, got {x!r}")
    return x


def scan_geometry(
    *,
    theta_i_deg=(-40.0, -20.0, 0.0, 20.0, 40.0),
    phi_i_deg: float = 0.0,
    cone_offsets_deg=(0.0, -10.0, 10.0),
    n_phi: int = 90,
    plane: bool = True,
    n_theta: int = 60,
    theta_o_max_deg: float = 80.0,
    exclude_deg: float = 5.0,
):
    """Light and detector angles (radians) of a goniophotometer measurement.

    For every light inclination in ``theta_i_deg`` (light azimuth ``phi_i_deg``): one azimuthal
    scan of ``n_phi`` detector azimuths (uniform over the circle) at each theta_o =
    -theta_i + offset for ``cone_offsets_deg``; if ``plane``, two incidence-plane scans of
    ``n_theta`` inclinations in [-theta_o_max, theta_o_max] at phi_o = phi_i and phi_i + 180.
    Detector positions closer than ``exclude_deg`` to the light are dropped.

    Returns a dict of (N,) arrays ``theta_i, phi_i, theta_o, phi_o`` and ``scan`` (an integer
    label per scan) and ``kind`` (0 azimuthal, 1 incidence plane).
    """
    int_option("n_phi", n_phi, 1)
    int_option("n_theta", n_theta, 1)
    if not 0 < theta_o_max_deg < 90:
        raise ValueError(f"theta_o_max_deg must be in (0, 90), got {theta_o_max_deg!r}")
    _check_nonneg(exclude_deg, "exclude_deg")
    thetas = [float(t) for t in np.atleast_1d(theta_i_deg)]
    for t in thetas:
        if not abs(t) < 90:
            raise ValueError(f"theta_i_deg entries must be in (-90, 90), got {t!r}")
    ti, pi_, to, po, scan, kind = [], [], [], [], [], []
    label = 0
    phi_grid = -180.0 + (np.arange(n_phi) + 0.5) * 360.0 / n_phi
    for t in thetas:
        for off in np.atleast_1d(cone_offsets_deg):
            t_o = -t + float(off)
            if not abs(t_o) < 90:
                raise ValueError(f"theta_o = -theta_i + offset = {t_o:g} deg is outside (-90, 90)")
            ti.append(np.full(n_phi, t)), to.append(np.full(n_phi, t_o))
            pi_.append(np.full(n_phi, phi_i_deg)), po.append(phi_i_deg + phi_grid)
            scan.append(np.full(n_phi, label)), kind.append(np.zeros(n_phi, int))
            label += 1
        if plane:
            theta_grid = np.linspace(-theta_o_max_deg, theta_o_max_deg, n_theta)
            for side in (0.0, 180.0):
                ti.append(np.full(n_theta, t)), to.append(theta_grid)
                pi_.append(np.full(n_theta, phi_i_deg)), po.append(np.full(n_theta, phi_i_deg + side))
                scan.append(np.full(n_theta, label)), kind.append(np.ones(n_theta, int))
                label += 1
    g = {k: np.concatenate(v) for k, v in zip(ANGLE_COLUMNS, (ti, pi_, to, po))}
    g = {k: np.deg2rad(v) for k, v in g.items()}
    g["phi_o"] = np.angle(np.exp(1j * g["phi_o"]))  # wrap to (-pi, pi]
    g["scan"], g["kind"] = np.concatenate(scan), np.concatenate(kind)
    wi = np.asarray(direction(g["theta_i"], g["phi_i"]))
    wo = np.asarray(direction(g["theta_o"], g["phi_o"]))
    keep = np.sum(wi * wo, axis=-1) < math.cos(math.radians(exclude_deg))
    return {k: v[keep] for k, v in g.items()}


_far_jit = eqx.filter_jit(bcsdf_far)


def model_values(params: HairParams, geometry, *, aperture_deg=0.5, azimuthal="quadrature", order=256):
    """Clean model readings ``bcsdf_far(params, wo, wi)`` averaged over the aperture, (N, C).

    The default, 256 Gauss-Legendre nodes, agrees with ``azimuthal="reference"`` to ~1e-12
    relative for beta_n >= 0.2 (tests/test_simulate.py) at a sixteenth of its cost.
    """
    params = validate_params(params)
    r, psi, w = disc_rule(math.radians(_check_nonneg(aperture_deg, "aperture_deg")))
    dtype = jnp.result_type(params.eta, 1.0)
    ti, pi_ = np.asarray(geometry["theta_i"]), np.asarray(geometry["phi_i"])
    to, po = np.asarray(geometry["theta_o"]), np.asarray(geometry["phi_o"])
    n = ti.shape[0]
    nodes = REFERENCE_ORDER * REFERENCE_PANELS if azimuthal == "reference" else order
    # Chunks of one shape (one compilation) of a bounded number of node evaluations each.
    chunk = int(max(1, min(n, SIMULATE_NODE_EVALUATIONS // (r.size * nodes))))
    out = []
    for start in range(0, n, chunk):
        sl = np.arange(start, start + chunk) % n
        wo = offset_directions(to[sl], po[sl], r, psi)
        wi = np.broadcast_to(np.asarray(direction(ti[sl], pi_[sl]))[:, None, :], wo.shape)
        f = _far_jit(params, jnp.asarray(wo, dtype), jnp.asarray(wi, dtype), azimuthal=azimuthal, order=order)
        out.append(np.einsum("nsc,s->nc", np.asarray(f, dtype=float), w)[: min(chunk, n - start)])
    return np.concatenate(out, axis=0)


def roughness_as_spreads(params: HairParams):
    """The tracer's spreads that stand in for the model's roughness (radians).

    tilt std = sqrt(v_0) / 2 (the R lobe, shifted by twice the tilt, then has the R lobe's
    width sqrt(v_0)); azimuthal std = pi s / sqrt(3) (the standard deviation of the logistic of
    scale s). Approximate correspondences, not identities: fits of roughness to tracer data
    are not expected to return the beta_m, beta_n put in.
    """
    tilt = 0.5 * float(np.sqrt(longitudinal_variance(float(params.beta_m))))
    azim = math.pi * float(azimuthal_scale(float(params.beta_n))) / math.sqrt(3.0)
    return tilt, azim


def _wrapped_gaussian(x, std):
    total = 0.0
    for k in (-2, -1, 0, 1, 2):
        y = x + 2.0 * np.pi * k
        total = total + np.exp(-0.5 * (y / std) ** 2)
    return total / (np.sqrt(2.0 * np.pi) * std)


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
):
    """Readings from the 3D ray tracer :mod:`hairjax.reference` and their Monte Carlo std errors.

    Returns (value (N, C), mc_std (N, C), info dict). See the module docstring for the
    method. ``rays`` per light direction; paths p < ``p_max`` are traced (the energy of
    longer paths is reported in ``info["dropped"]``, not spread).
    """
    from . import reference

    int_option("rays", rays, 1000)
    params = validate_params(params)
    eta = float(params.eta)
    sigma_a = np.asarray(params.sigma_a, dtype=float).reshape(-1)
    tilt_default, azim_default = roughness_as_spreads(params)
    tilt_std = tilt_default if tilt_std_deg is None else math.radians(_check_nonneg(tilt_std_deg, "tilt_std_deg"))
    azim_std = azim_default if azimuthal_std_deg is None else math.radians(_check_nonneg(azimuthal_std_deg, "azimuthal_std_deg"))
    a = math.radians(_check_nonneg(aperture_deg, "aperture_deg"))
    if a == 0.0:
        raise ValueError("aperture_deg must be > 0 for source='reference' (a histogram needs a bin)")
    rng = np.random.default_rng(seed)
    ti, pi_ = np.asarray(geometry["theta_i"]), np.asarray(geometry["phi_i"])
    to, po = np.asarray(geometry["theta_o"]), np.asarray(geometry["phi_o"])
    n, c = ti.shape[0], sigma_a.shape[0]
    value, mc_std = np.zeros((n, c)), np.zeros((n, c))
    s_edges = np.linspace(-1.0, 1.0, sin_bins + 1)
    p_edges = np.linspace(-np.pi, np.pi, phi_bins + 1)
    p_mid = 0.5 * (p_edges[1:] + p_edges[:-1])
    dropped = []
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
            res = reference.trace_all(np.tile(w_l, (m, 1)), h, eta, np.tile(sigma_a, (m, 1)), p_max, alpha=alpha, tol=1e-3)
            lost += float(np.sum(res.residual + res.remaining + res.lost)) / c
            for p in range(p_max):
                d = res.direction[p]
                thr = res.throughput[p]
                ok = np.all(np.isfinite(d), axis=-1) & np.any(thr > 0, axis=-1)
                d, thr = d[ok], thr[ok]
                si = np.clip(np.searchsorted(s_edges, np.clip(d[:, 0], -1.0, 1.0), side="right") - 1, 0, sin_bins - 1)
                ph = np.arctan2(d[:, 2], d[:, 1])
                pj = np.clip(np.searchsorted(p_edges, ph, side="right") - 1, 0, phi_bins - 1)
                flat = si * phi_bins + pj
                for ch in range(c):
                    hist[..., ch] += np.bincount(flat, thr[:, ch], sin_bins * phi_bins).reshape(sin_bins, phi_bins)
                    hist2[..., ch] += np.bincount(flat, thr[:, ch] ** 2, sin_bins * phi_bins).reshape(sin_bins, phi_bins)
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
        est2 = np.einsum("djc,dj->dc", ((b**2) @ hist2.reshape(sin_bins, -1)).reshape(-1, phi_bins, c), k**2) / rays
        var = np.maximum(est2 - est**2, 0.0) / rays
        # Where few or no rays landed the variance estimate is ~0, not the Poisson truth: floor
        # it at the reading one ray of throughput 0.1 would give (a zero count's 1-sigma scale).
        one_ray = 0.1 * np.max(b, axis=1) * np.max(k, axis=1) / rays
        var = var + (one_ray**2)[:, None]
        factor = (np.cos(t_l) / np.cos(to[sel]))[:, None]
        value[sel] = est * factor
        mc_std[sel] = np.sqrt(var) * factor
    info = {"tilt_std": tilt_std, "azimuthal_std": azim_std, "dropped": float(np.max(dropped)), "rays": rays, "p_max": p_max}
    return value, mc_std, info


def add_noise(
    clean,
    *,
    noise_relative=0.01,
    noise_additive=0.0,
    scale=1.0,
    outlier_fraction=0.0,
    outlier_factor=(2.0, 5.0),
    extra_sigma=None,
    seed=0,
    channels=None,
    geometry=None,
):
    """Noisy, scaled readings from clean values; returns :class:`Measurements` with sigma.

    ``clean`` is (N, C) (with ``geometry``) or a :class:`Measurements` whose values are taken as
    clean. sigma = scale * sqrt((e_rel m)^2 + (e_add max_c)^2 + extra^2) is the standard
    deviation of the noise added (outliers excepted): what a careful experimenter would
    state. Outliers: a fraction of readings multiplied by a factor uniform in
    ``outlier_factor``.
    """
    rel = _check_nonneg(noise_relative, "noise_relative")
    add = _check_nonneg(noise_additive, "noise_additive")
    frac = _check_nonneg(outlier_fraction, "outlier_fraction")
    if frac > 1:
        raise ValueError(f"outlier_fraction must be in [0, 1], got {frac!r}")
    scale = float(scale)
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be finite and > 0, got {scale!r}")
    if isinstance(clean, Measurements):
        geometry = {k: np.asarray(getattr(clean, k)) for k in ANGLE_COLUMNS}
        channels = clean.channels if channels is None else channels
        clean = np.asarray(clean.value, dtype=float)
    clean = np.asarray(clean, dtype=float)
    if geometry is None:
        raise ValueError("add_noise needs geometry when clean is an array")
    rng = np.random.default_rng(seed)
    peak = np.max(np.abs(clean), axis=0, keepdims=True)
    var = (rel * clean) ** 2 + (add * peak) ** 2
    if extra_sigma is not None:
        var = var + np.asarray(extra_sigma, dtype=float) ** 2
    sigma = np.sqrt(var)
    noisy = clean + rel * clean * rng.standard_normal(clean.shape) + add * peak * rng.standard_normal(clean.shape)
    if frac > 0:
        bad = rng.uniform(size=clean.shape[0]) < frac
        lo, hi = outlier_factor
        noisy[bad] *= rng.uniform(lo, hi, size=(int(bad.sum()), 1))
    if not np.all(sigma > 0):
        raise ValueError(
            "some readings have sigma = 0 (a clean value of 0 with no additive noise): set noise_additive > 0"
        )
    return Measurements(
        geometry["theta_i"], geometry["phi_i"], geometry["theta_o"], geometry["phi_o"],
        scale * noisy, scale * sigma, channels=channels,
    )


def simulate(
    params: HairParams | None = None,
    geometry=None,
    *,
    source: str = "model",
    scale: float = 1.0,
    noise_relative: float = 0.01,
    noise_additive: float = 0.0,
    outlier_fraction: float = 0.0,
    aperture_deg: float = 0.5,
    seed: int = 0,
    channels=None,
    azimuthal: str = "quadrature",
    order: int = 256,
    rays: int = 400_000,
    p_max: int = 4,
    tilt_std_deg=None,
    azimuthal_std_deg=None,
):
    """Synthetic goniophotometer measurements of a fiber (see the module docstring).

    Args:
      params: the fiber (default :class:`HairParams` ()). Tilt in radians.
      geometry: a dict from :func:`scan_geometry` (default: its defaults).
      source: "model" (the far-field model) or "reference" (the independent 3D tracer).
      scale: the unknown calibration factor applied to every reading.
      noise_relative, noise_additive: noise std as a fraction of the clean value and of the
        channel's peak clean value.
      outlier_fraction: fraction of readings multiplied by a random factor in [2, 5].
      aperture_deg: angular radius of the detector aperture.
      seed: NumPy random seed (noise, and the tracer's rays).
      azimuthal, order: passed to :func:`hairjax.bcsdf_far` for ``source="model"``.
      rays, p_max, tilt_std_deg, azimuthal_std_deg: the tracer's settings
        (:func:`tracer_values`) for ``source="reference"``.

    Returns :class:`hairjax.io.Measurements` with ``sigma`` (the noise std, plus the tracer's
    Monte Carlo error in quadrature).
    """
    params = HairParams() if params is None else params
    choice_option("source", source, SOURCES)
    geometry = scan_geometry() if geometry is None else geometry
    if channels is None and params.num_channels == 3:
        channels = ("r", "g", "b")
    extra = None
    if source == "model":
        clean = model_values(params, geometry, aperture_deg=aperture_deg, azimuthal=azimuthal, order=order)
    else:
        clean, extra, _ = tracer_values(
            params, geometry, aperture_deg=aperture_deg, rays=rays, p_max=p_max,
            tilt_std_deg=tilt_std_deg, azimuthal_std_deg=azimuthal_std_deg, seed=seed,
        )
    return add_noise(
        clean, noise_relative=noise_relative, noise_additive=noise_additive, scale=scale,
        outlier_fraction=outlier_fraction, extra_sigma=extra, seed=seed + 1, channels=channels, geometry=geometry,
    )
