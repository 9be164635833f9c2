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
  is tested without the inverse crime (:mod:`hairjax._tracer_data`): with the tracer's
  "spreads" roughness (a distribution of cuticle tilts and a Gaussian azimuthal spread, not
  the model's lobes; the Monte Carlo standard error of each value is added in quadrature to
  the stated ``sigma``), or with the model's "lobes" on the traced smooth fiber.

Both take a cross-section (:class:`hairjax.Circle` or :class:`hairjax.Ellipse`); a geometry
with a ``rotation`` entry (the rig's rotation of the fiber per reading, radians) adds it to
the section's rotation and to the Measurements.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ._bcsdf import REFERENCE_ORDER, REFERENCE_PANELS, bcsdf_far
from ._cross_section import Circle, Ellipse, check_cross_section
from ._params import HairParams, validate_params
from ._quadrature import disc_rule, offset_directions
from ._tracer_data import ROUGHNESS, lobe_values, tracer_values
from ._tracer_data import roughness_as_spreads as roughness_as_spreads
from ._tuning import SIMULATE_NODE_EVALUATIONS
from ._validate import choice_option, int_option, nonnegative_number
from .io import ANGLE_COLUMNS, Measurements, direction

SOURCES = ("model", "reference")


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
    rotations_deg=None,
):
    """Light and detector angles (radians) of a goniophotometer measurement.

    For every light inclination in ``theta_i_deg`` (light azimuth ``phi_i_deg``): one azimuthal
    scan of ``n_phi`` detector azimuths (uniform over the circle) at each theta_o =
    -theta_i + offset for ``cone_offsets_deg``; if ``plane``, two incidence-plane scans of
    ``n_theta`` inclinations in [-theta_o_max, theta_o_max] at phi_o = phi_i and phi_i + 180.
    Detector positions closer than ``exclude_deg`` to the light are dropped. ``rotations_deg``:
    a rig that turns the fiber about its axis repeats the whole set at each of these rotations
    (then the dict has ``rotation``, radians).

    Returns a dict of (N,) arrays ``theta_i, phi_i, theta_o, phi_o`` and ``scan`` (an integer
    label per scan) and ``kind`` (0 azimuthal, 1 incidence plane).
    """
    if rotations_deg is not None:
        sets = [
            scan_geometry(
                theta_i_deg=theta_i_deg,
                phi_i_deg=phi_i_deg,
                cone_offsets_deg=cone_offsets_deg,
                n_phi=n_phi,
                plane=plane,
                n_theta=n_theta,
                theta_o_max_deg=theta_o_max_deg,
                exclude_deg=exclude_deg,
            )
            for _ in np.atleast_1d(rotations_deg)
        ]
        for g, r in zip(sets, np.atleast_1d(rotations_deg)):
            if not math.isfinite(float(r)):
                raise ValueError(f"rotations_deg entries must be finite, got {r!r}")
            g["rotation"] = np.full(g["theta_i"].shape, math.radians(float(r)))
        return {k: np.concatenate([g[k] for g in sets]) for k in sets[0]}
    int_option("n_phi", n_phi, 1)
    int_option("n_theta", n_theta, 1)
    if not 0 < theta_o_max_deg < 90:
        raise ValueError(f"theta_o_max_deg must be in (0, 90), got {theta_o_max_deg!r}")
    nonnegative_number(exclude_deg, "exclude_deg")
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


def _sample_section(cross_section, geometry, sl):
    """The section of the samples ``sl``, with the rig's rotation added ((n, 1) rotations)."""
    if isinstance(cross_section, Circle) or cross_section.random_orientation or "rotation" not in geometry:
        return cross_section
    rotation = cross_section.rotation + jnp.asarray(
        np.asarray(geometry["rotation"], dtype=float)[sl][:, None]
    )
    return Ellipse(cross_section.a, cross_section.b, rotation, orientations=cross_section.orientations)


def model_values(
    params: HairParams,
    geometry,
    *,
    aperture_deg=0.5,
    azimuthal="quadrature",
    order=256,
    cross_section=Circle(),
):
    """Clean model readings ``bcsdf_far(params, wo, wi, cross_section=)`` averaged over the aperture, (N, C).

    The default, 256 Gauss-Legendre nodes, agrees with ``azimuthal="reference"`` to ~1e-12
    relative for beta_n >= 0.2 (tests/test_simulate.py) at a sixteenth of its cost, for the
    circle; an elliptical section converges more slowly in the order (docs/fitting.md §3).
    """
    params = validate_params(params)
    check_cross_section(cross_section)
    r, psi, w = disc_rule(math.radians(nonnegative_number(aperture_deg, "aperture_deg")))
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
        f = bcsdf_far(  # one compiled program per chunk shape (hairjax._compile.eager_compiled)
            params,
            jnp.asarray(wo, dtype),
            jnp.asarray(wi, dtype),
            azimuthal=azimuthal,
            order=order,
            cross_section=_sample_section(cross_section, geometry, sl),
        )
        out.append(np.einsum("nsc,s->nc", np.asarray(f, dtype=float), w)[: min(chunk, n - start)])
    return np.concatenate(out, axis=0)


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
    rel = nonnegative_number(noise_relative, "noise_relative")
    add = nonnegative_number(noise_additive, "noise_additive")
    frac = nonnegative_number(outlier_fraction, "outlier_fraction")
    if frac > 1:
        raise ValueError(f"outlier_fraction must be in [0, 1], got {frac!r}")
    scale = float(scale)
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be finite and > 0, got {scale!r}")
    if isinstance(clean, Measurements):
        geometry = {k: np.asarray(getattr(clean, k)) for k in ANGLE_COLUMNS}
        if clean.rotation is not None:
            geometry["rotation"] = np.asarray(clean.rotation)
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
    noisy = (
        clean + rel * clean * rng.standard_normal(clean.shape) + add * peak * rng.standard_normal(clean.shape)
    )
    if frac > 0:
        bad = rng.uniform(size=clean.shape[0]) < frac
        lo, hi = outlier_factor
        noisy[bad] *= rng.uniform(lo, hi, size=(int(bad.sum()), 1))
    if not np.all(sigma > 0):
        raise ValueError(
            "some readings have sigma = 0 (a clean value of 0 with no additive noise): set noise_additive > 0"
        )
    return Measurements(
        geometry["theta_i"],
        geometry["phi_i"],
        geometry["theta_o"],
        geometry["phi_o"],
        scale * noisy,
        scale * sigma,
        channels=channels,
        rotation=geometry.get("rotation"),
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
    p_max: int | None = None,
    tilt_std_deg=None,
    azimuthal_std_deg=None,
    cross_section=Circle(),
    roughness: str = "spreads",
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
        (:func:`hairjax._tracer_data.tracer_values`) for ``source="reference"``; with
        ``roughness="lobes"`` ``rays`` is the number of offsets per detector direction
        (:func:`hairjax._tracer_data.lobe_values`; point detectors, ``aperture_deg`` must be 0)
        and p_max the model's explicit lobes. Default p_max: 4 ("spreads"), 3 ("lobes").
      cross_section: :class:`hairjax.Circle` (default) or :class:`hairjax.Ellipse` (a fixed
        rotation, plus the geometry's ``rotation``; or the random orientation).
      roughness: for ``source="reference"``, "spreads" (default) or "lobes" (the module
        docstring of :mod:`hairjax._tracer_data`).

    Returns :class:`hairjax.io.Measurements` with ``sigma`` (the noise std, plus the tracer's
    Monte Carlo error in quadrature).
    """
    params = HairParams() if params is None else params
    choice_option("source", source, SOURCES)
    choice_option("roughness", roughness, ROUGHNESS)
    check_cross_section(cross_section)
    geometry = scan_geometry() if geometry is None else geometry
    if channels is None and params.num_channels == 3:
        channels = ("r", "g", "b")
    extra = None
    if source == "model":
        clean = model_values(
            params,
            geometry,
            aperture_deg=aperture_deg,
            azimuthal=azimuthal,
            order=order,
            cross_section=cross_section,
        )
    elif roughness == "lobes":
        p_max = 3 if p_max is None else p_max
        if aperture_deg != 0:
            raise ValueError("roughness='lobes' reads point detectors: aperture_deg must be 0")
        clean = lobe_values(params, geometry, rays=rays, p_max=p_max, cross_section=cross_section)
    else:
        clean, extra, _ = tracer_values(
            params,
            geometry,
            aperture_deg=aperture_deg,
            rays=rays,
            p_max=4 if p_max is None else p_max,
            tilt_std_deg=tilt_std_deg,
            azimuthal_std_deg=azimuthal_std_deg,
            seed=seed,
            cross_section=cross_section,
        )
    return add_noise(
        clean,
        noise_relative=noise_relative,
        noise_additive=noise_additive,
        scale=scale,
        outlier_fraction=outlier_fraction,
        extra_sigma=extra,
        seed=seed + 1,
        channels=channels,
        geometry=geometry,
    )
