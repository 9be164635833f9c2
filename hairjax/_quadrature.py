"""Quadrature rules, each in one place: Gauss-Legendre nodes over the offset h, over the
inclination of incidence, and over a detector's aperture.

The rules are made once in float64 NumPy (cached) and cast to the working dtype where they
are used, so that a kernel's dtype follows its inputs.

- :func:`offset_rule`: (1/2) int_{-1}^{1} g(h) dh in gamma_i = asin h, where
  dh = cos(gamma_i) d gamma_i removes the sqrt(1 - h^2) edge behaviour of the integrands, so
  the rule converges geometrically for smooth detectors (docs/theory.md §7).
  :func:`offset_nodes` gives its nodes h and weights as arrays of a dtype: the node set of
  the far field, the Marschner residual and the fit.
- :func:`panel_rule`: the same integral on equal panels in gamma_i, for the far field's
  panel rule (:mod:`hairjax._farfield`), which integrates the detector exactly on each panel.
- :func:`half_offset_rule`: the same integral for integrands even in h, on [0, 1].
- :func:`inclination_rule`: the mean over theta in [0, pi/2] with weight cos^2 theta
  (uniform illumination of a long fiber).
- :func:`disc_rule` and :func:`ring_rule`: the mean over a detector's circular aperture, and
  :func:`offset_directions`, the directions at those offsets.
"""

import functools

import jax.numpy as jnp
import numpy as np


@functools.lru_cache(maxsize=None)
def gauss_legendre(order: int, lo: float, hi: float, panels: int = 1):
    """Composite Gauss-Legendre on [lo, hi]: ``panels`` equal panels of ``order`` nodes each.

    Returns (nodes, weights), float64 NumPy arrays of length order * panels; the weights sum
    to hi - lo.
    """
    x, w = np.polynomial.legendre.leggauss(order)
    edges = np.linspace(lo, hi, panels + 1)
    half = 0.5 * (edges[1:] - edges[:-1])
    mid = 0.5 * (edges[1:] + edges[:-1])
    nodes = (mid[:, None] + half[:, None] * x[None, :]).ravel()
    weights = (half[:, None] * w[None, :]).ravel()
    return nodes, weights


@functools.lru_cache(maxsize=None)
def offset_rule(order: int, panels: int = 1):
    """Nodes gamma_i in [-pi/2, pi/2] and weights for (1/2) int_{-1}^{1} g(h) dh, h = sin gamma_i.

    The weights include cos(gamma_i) / 2 (dh = cos gamma_i d gamma_i) and sum to 1.
    """
    gamma, weight = gauss_legendre(order, -0.5 * np.pi, 0.5 * np.pi, panels)
    return gamma, weight * np.cos(gamma) * 0.5


def offset_nodes(order: int, panels: int, dtype):
    """(h, weight) of :func:`offset_rule` as arrays of ``dtype``, each of shape (order * panels,)."""
    gamma, weight = offset_rule(order, panels)
    return jnp.asarray(np.sin(gamma), dtype), jnp.asarray(weight, dtype)


@functools.lru_cache(maxsize=None)
def panel_rule(panels: int):
    """Nodes gamma_i on ``panels`` equal panels of [-pi/2, pi/2] (panels + 1 nodes, ends
    included), with the trapezoid weights and Simpson's weights of (1/2) int_{-1}^{1} g(h) dh.

    Both sets include cos(gamma_i) / 2 (dh = cos gamma_i d gamma_i), which is 0 at the ends.
    The trapezoid weights w_k = (pi / panels) cos(gamma_k) / 2 are the values of the hat basis
    the far field's panel rule integrates against; Simpson's (``panels`` even) are the
    Richardson extrapolation of the trapezoid rule on ``panels`` and ``panels / 2`` panels,
    for integrands smooth in gamma_i.
    """
    if panels < 2 or panels % 2:
        raise ValueError(f"panels must be an even integer >= 2, got {panels}")
    gamma = np.linspace(-0.5 * np.pi, 0.5 * np.pi, panels + 1)
    cos = np.cos(gamma)
    cos[[0, -1]] = 0.0
    trapezoid = 0.5 * cos * (np.pi / panels)
    simpson = trapezoid * np.where(np.arange(panels + 1) % 2, 4.0, 2.0) / 3.0
    return gamma, trapezoid, simpson


def panel_nodes(panels: int, dtype):
    """(h, trapezoid weight, Simpson weight) of :func:`panel_rule` as arrays of ``dtype``, (panels + 1,)."""
    gamma, trapezoid, simpson = panel_rule(panels)
    h = np.sin(gamma)
    h[[0, -1]] = (-1.0, 1.0)
    return tuple(jnp.asarray(x, dtype) for x in (h, trapezoid, simpson))


@functools.lru_cache(maxsize=None)
def half_offset_rule(order: int):
    """Offsets h in (0, 1) and weights for (1/2) int_{-1}^{1} g(|h|) dh of an even integrand.

    (1/2) int_{-1}^{1} = int_0^1 = int_0^{pi/2} cos(gamma) d gamma, h = sin gamma; the
    weights are normalised to sum to 1.
    """
    gamma, weight = gauss_legendre(order, 0.0, 0.5 * np.pi)
    weight = weight * np.cos(gamma)
    return np.sin(gamma), weight / weight.sum()


@functools.lru_cache(maxsize=None)
def inclination_rule(order: int):
    """Inclinations theta in (0, pi/2) and weights proportional to cos^2 theta, summing to 1.

    Uniform illumination of a long fiber: the radiance from inclination theta arrives over the
    solid angle cos(theta) d theta d phi and meets a projected width proportional to
    cos(theta); quantities symmetric in theta need only half the range.
    """
    theta, weight = gauss_legendre(order, 0.0, 0.5 * np.pi)
    weight = weight * np.cos(theta) ** 2
    return theta, weight / weight.sum()


def disc_rule(aperture, n_radial: int = 3, n_angular: int = 8):
    """Offsets (r, psi) and weights of a polar Gauss rule for the mean over a disc of radius ``aperture``.

    Gauss-Legendre in r^2 (the area element) times the midpoint rule in the position angle:
    exact for polynomials in the offset to high degree. This is the rule that makes synthetic
    readings (:func:`hairjax.simulate`), where accuracy matters more than the 24 evaluations
    per reading; a fit uses the cheaper :func:`ring_rule`.
    """
    if aperture == 0.0:
        return np.zeros(1), np.zeros(1), np.ones(1)
    x, w = gauss_legendre(n_radial, 0.0, 1.0)  # nodes in r^2 / a^2, uniform weight
    r = aperture * np.sqrt(x)
    psi = (np.arange(n_angular) + 0.5) * 2.0 * np.pi / n_angular
    rr, pp = np.meshgrid(r, psi, indexing="ij")
    ww = np.repeat(w[:, None] / n_angular, n_angular, axis=1)
    return rr.ravel(), pp.ravel(), ww.ravel()


def ring_rule(aperture):
    """Offsets (r, psi) of the four-point ring for the mean over a disc of radius ``aperture``.

    Four directions at angular distance a / sqrt(2), at position angles pi/4 + k pi/2; their
    mean is the mean over the disc to second order in a (the disc's second moment is a^2 / 2).
    A fit evaluates its model at every offset in every solver step, so it takes this rule at
    4 evaluations per reading; :func:`disc_rule` is the accurate one for synthetic data.
    """
    rho = aperture / np.sqrt(2.0)
    return np.full(4, rho), np.pi / 4 + np.arange(4) * np.pi / 2


def offset_directions(theta, phi, r, psi):
    """Directions at angular distance r from (theta, phi), at position angle psi: (N, S, 3).

    ``theta``, ``phi`` (N,) in radians (pbrt's frame, x along the fiber); ``r``, ``psi`` (S,).
    """
    t, p = theta[:, None], phi[:, None]
    d = np.stack([np.sin(t), np.cos(t) * np.cos(p), np.cos(t) * np.sin(p)], -1)
    e_t = np.stack([np.cos(t), -np.sin(t) * np.cos(p), -np.sin(t) * np.sin(p)], -1)
    e_p = np.stack([np.zeros_like(p), -np.sin(p), np.cos(p)], -1)
    c, s = np.cos(r)[None, :, None], np.sin(r)[None, :, None]
    out = c * d + s * (np.cos(psi)[None, :, None] * e_t + np.sin(psi)[None, :, None] * e_p)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)
