"""Fitting fiber parameters to measured far-field lobes with optimistix (``docs/fitting.md``).

The model of a reading is ``scale * bcsdf_far(params, wo, wi)[channel]`` (wo the detector,
wi the light). The fit minimises sum_k rho(r_k^2), r_k = (model_k - value_k) / sigma_k, over a
well-conditioned vector z (each entry O(1) and without flat regions):

    eta = 1 + exp(z_eta)           sigma_a = exp(z_sigma)       (or melanin: c = exp(z_c))
    beta = 1 / (1 + exp(-z_beta))  (beta_m and beta_n; ~ log beta for small beta)
    alpha = z_alpha (radians)      scale = exp(z_scale)

Speed. ``bcsdf_far`` recomputes everything per sample; a goniophotometer scan shares one
detector inclination theta_o over many samples, and every h-dependent quantity (Fresnel,
absorption, Phi(p, h)) depends on theta_o only (the model refracts with theta_o). The
samples are therefore laid out in rows of equal theta_o, (R, M), padded with masked
samples; per row the A_p(h) and Phi(p, h) on the quadrature nodes are computed once, and
per sample only the detector D(phi - Phi) and the longitudinal lobes. The Jacobian is
assembled from five unbatched JVPs (eta, sigma_a - diagonal in channels -, beta_m, beta_n,
alpha) through a ``jax.custom_jvp``, so forward-mode materialisation does not repeat the
expensive parts once per parameter. The values equal ``bcsdf_far`` to rounding
(tests/test_fit.py).

Initial guess (optimistix reports success in a wrong local minimum too): a coarse grid over
(eta, beta_m, beta_n, alpha) and per-channel levels of sigma_a, evaluated on a subsample with
the scale solved linearly, and the best ``starts`` grid points refined by the solver in a
``vmap``; the lowest cost wins, and a different minimum of nearly equal cost is reported.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jax.custom_derivatives import SymbolicZero

from ._attenuation import attenuation_from_factors, exit_azimuth_kernel, path_factors, residual_from_factors
from ._azimuthal import DETECTORS, azimuthal_scale, np_near
from ._bcsdf import LONGITUDINAL, combine, direction_angles, gamma_nodes, longitudinal_lobes
from ._color import EUMELANIN_SIGMA_A, PHEOMELANIN_SIGMA_A, eumelanin_spectrum, pheomelanin_spectrum
from ._params import HairParams, value_problems
from ._safe import PI
from .io import Measurements

SOLVERS = ("lm", "gn", "dogleg", "bfgs")
LOSSES = ("linear", "huber", "cauchy")
ABSORPTIONS = ("sigma_a", "melanin")
PARAMETERS = ("eta", "sigma_a", "beta_m", "beta_n", "alpha", "scale")
MELANIN_PARAMETERS = ("eta", "eumelanin", "pheomelanin", "beta_m", "beta_n", "alpha", "scale")

# Relative cost of the per-row work (path factors, Phi) to the per-sample work, used to pick
# the row length of the layout.
_ROW_COST = 10

# --- Layout ---------------------------------------------------------------------------------


class Geometry(eqx.Module):
    """Samples laid out in rows of equal detector inclination: per row (R,), per sample (R, M)."""

    sin_o_row: jnp.ndarray
    cos_o_row: jnp.ndarray
    sin_o: jnp.ndarray
    cos_o: jnp.ndarray
    sin_i: jnp.ndarray
    cos_i: jnp.ndarray
    phi: jnp.ndarray


class FitProblem(eqx.Module):
    """A measurement laid out for fitting (build with :func:`fit_problem`).

    ``value`` and ``weight`` are (R, M, C); ``weight`` is 1 / sigma on real samples and 0 on
    padding. ``stencil`` (None without an aperture) holds the geometry of the four detector
    directions at angular distance a / sqrt(2) from each detector, whose mean is the mean over
    a disc of radius a to second order in a. ``index`` (N,) gives the flat position in the (R, M) layout of each original
    sample, so ``value.reshape(-1, C)[index]`` is the original table.
    """

    geometry: Geometry
    value: jnp.ndarray
    weight: jnp.ndarray
    index: jnp.ndarray
    stencil: Geometry | None
    channels: tuple = eqx.field(static=True)
    sigma_given: bool = eqx.field(static=True)

    @property
    def num_samples(self) -> int:
        return self.index.shape[-1]

    @property
    def num_channels(self) -> int:
        return self.value.shape[-1]

    def with_values(self, value):
        """A copy with the (N, C) readings ``value`` scattered into the layout (differentiable)."""
        value = jnp.asarray(value, self.value.dtype)
        flat = self.value.reshape(-1, self.num_channels)
        flat = flat.at[self.index].set(value)
        return eqx.tree_at(lambda p: p.value, self, flat.reshape(self.value.shape))

    def to_samples(self, x):
        """(R, M, C) layout array back to the original (N, C) sample order."""
        return x.reshape(-1, x.shape[-1])[self.index]


def _choose_row_length(counts):
    best = None
    cands = sorted({1 << k for k in range(0, 12)} | {int(counts.max())})
    for m in cands:
        rows = int(np.sum(-(-counts // m)))
        cost = rows * (_ROW_COST + m)
        if best is None or cost < best[0]:
            best = (cost, m)
    return best[1]


def _layout(theta_o, *, row_length=None, rows=None):
    """Rows of samples with equal theta_o: (sample index (R, M), mask (R, M))."""
    uniq, inv = np.unique(theta_o, return_inverse=True)
    counts = np.bincount(inv, minlength=uniq.size)
    m = _choose_row_length(counts) if row_length is None else int(row_length)
    index_rows, mask_rows = [], []
    for k in range(uniq.size):
        members = np.nonzero(inv == k)[0]
        for start in range(0, members.size, m):
            chunk = members[start:start + m]
            pad = m - chunk.size
            index_rows.append(np.concatenate([chunk, np.full(pad, chunk[0])]))
            mask_rows.append(np.concatenate([np.ones(chunk.size, bool), np.zeros(pad, bool)]))
    index, mask = np.stack(index_rows), np.stack(mask_rows)
    if rows is not None:
        if rows < index.shape[0]:
            raise ValueError(f"rows={rows} is fewer than the {index.shape[0]} rows this data set needs")
        extra = rows - index.shape[0]
        index = np.concatenate([index, np.repeat(index[:1], extra, axis=0)])
        mask = np.concatenate([mask, np.zeros((extra, m), bool)])
    return index, mask


def default_sigma(value):
    """The noise assumed when a file has no sigma: 1 % of each value plus 0.1 % of the channel peak.

    Only the relative weights matter: without stated sigma the standard errors are scaled by
    sqrt(chi^2 / dof), i.e. the noise level is estimated from the residuals.
    """
    value = np.asarray(value, dtype=float)
    peak = np.max(np.abs(value), axis=0, keepdims=True)
    return 0.01 * np.abs(value) + 1e-3 * np.where(peak > 0, peak, 1.0)


def _angles(w):
    return tuple(np.asarray(x) for x in direction_angles(jnp.asarray(w)))


def _geometry(index, wo, wi, dtype):
    sin_o, cos_o, phi_o = _angles(wo)
    sin_i, cos_i, phi_i = _angles(wi)
    take = lambda x: jnp.asarray(x[index], dtype)  # noqa: E731
    row0 = index[:, 0]
    return Geometry(
        jnp.asarray(sin_o[row0], dtype), jnp.asarray(cos_o[row0], dtype), take(sin_o), take(cos_o), take(sin_i),
        take(cos_i), take(phi_i - phi_o),
    )


def fit_problem(data: Measurements, *, aperture_deg=0.0, row_length=None, rows=None) -> FitProblem:
    """Lay out ``data`` for :func:`fit` / :func:`fit_solve` (NumPy; the geometry must be concrete).

    ``aperture_deg``: angular radius of the detector aperture to model (a four-point ring,
    exact to second order in the radius; 0 = a point detector). ``row_length`` and ``rows``
    force a layout shape (to stack problems for a batch).
    """
    if not isinstance(data, Measurements):
        raise TypeError(f"data must be hairjax.io.Measurements, got {type(data).__name__}")
    if data.value.ndim != 2:
        raise ValueError(f"fit_problem takes one data set (value of shape (N, C)), got {data.value.shape}")
    aperture = float(aperture_deg)
    if not (math.isfinite(aperture) and 0.0 <= aperture < 10.0):
        raise ValueError(f"aperture_deg must be in [0, 10) degrees, got {aperture_deg!r}")
    ti = np.asarray(data.theta_i, dtype=float)
    to = np.asarray(data.theta_o, dtype=float)
    value_np = np.asarray(data.value, dtype=float)
    problems = []
    for name, x in (("theta_i", ti), ("theta_o", to)):
        if not np.all(np.abs(x) <= 0.5 * np.pi):
            problems.append(f"data.{name} must be finite and in [-pi/2, pi/2] radians")
    for name in ("phi_i", "phi_o"):
        if not np.all(np.isfinite(np.asarray(getattr(data, name)))):
            problems.append(f"data.{name} must be finite")
    if not np.all(np.isfinite(value_np)):
        problems.append("data.value must be finite")
    if data.sigma is not None:
        s = np.asarray(data.sigma, dtype=float)
        if not np.all(np.isfinite(s) & (s > 0)):
            problems.append("data.sigma must be finite and > 0")
    if problems:
        raise ValueError("; ".join(problems))
    dtype = jnp.result_type(data.value, 1.0)
    index, mask = _layout(to, row_length=row_length, rows=rows)
    wi, wo = np.asarray(data.wi, dtype=float), np.asarray(data.wo, dtype=float)
    geometry = _geometry(index, wo, wi, dtype)
    stencil = None
    if aperture > 0:
        from ._simulate import _offset_directions

        rho = math.radians(aperture) / math.sqrt(2.0)
        psi = np.pi / 4 + np.arange(4) * np.pi / 2
        offs = _offset_directions(to, np.asarray(data.phi_o, dtype=float), np.full(4, rho), psi)  # (N, 4, 3)
        geoms = [_geometry(index, offs[:, k], wi, dtype) for k in range(4)]
        stencil = jax.tree.map(lambda *xs: jnp.stack(xs), *geoms)
    sigma = default_sigma(value_np) if data.sigma is None else np.asarray(data.sigma, dtype=float)
    weight = np.where(mask[..., None], 1.0 / sigma[index], 0.0)
    # Position of each original sample in the layout (its first, unmasked, occurrence).
    flat_pos = np.full(ti.shape[0], -1)
    flat_index, flat_mask = index.reshape(-1), mask.reshape(-1)
    flat_pos[flat_index[flat_mask]] = np.nonzero(flat_mask)[0]
    return FitProblem(
        geometry, jnp.asarray(value_np[index], dtype), jnp.asarray(weight, dtype), jnp.asarray(flat_pos), stencil,
        tuple(data.channels), data.sigma is not None,
    )


def stack_problems(problems):
    """Stack FitProblems of identical layout along a leading fiber axis (for vmap)."""
    first = problems[0]
    for k, p in enumerate(problems[1:], 1):
        if p.value.shape != first.value.shape or p.channels != first.channels or p.sigma_given != first.sigma_given:
            raise ValueError(f"problems[{k}] has layout {p.value.shape}, channels {p.channels}; problems[0] {first.value.shape}, {first.channels}")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *problems)


# --- The model on the layout ----------------------------------------------------------------


def _row_terms(eta, sigma_a, g: Geometry, *, order, p_max):
    """Per-row quantities on the h nodes: A_p w (R, J, C), Phi(p, h) (R, J), and the residual (R, C).

    These depend on the row's theta_o only (the model refracts with theta_o), not on the
    samples' azimuths: they are computed once per row.
    """
    gamma, weight = gamma_nodes(order, 1)
    dtype = jnp.result_type(g.sin_o, eta)
    h = jnp.asarray(np.sin(gamma), dtype)
    weight = jnp.asarray(weight, dtype)
    sin_r, cos_r = g.sin_o_row[:, None], g.cos_o_row[:, None]
    pf = path_factors(h[None, :], sin_r, cos_r, eta, sigma_a, channel_axis=True)  # (R, J, C)
    a = [attenuation_from_factors(p, pf) * weight[:, None] for p in range(p_max)]
    phi = [exit_azimuth_kernel(p, h[None, :], sin_r, cos_r, eta) for p in range(p_max)]
    res = jnp.einsum("rjc,j->rc", residual_from_factors(p_max, pf), weight) * (1.0 / (2.0 * PI))
    return a, phi, res


def _azimuthal_terms(eta, sigma_a, beta_n, g: Geometry, *, order, p_max, detector):
    """[(1/2) int A_p(h) D(phi - Phi(p, h)) dh] per lobe, (R, M, C), plus the residual (R, 1, C)."""
    a, phi, res = _row_terms(eta, sigma_a, g, order=order, p_max=p_max)
    s = azimuthal_scale(beta_n)
    terms = []
    for a_p, phi_p in zip(a, phi):
        d = np_near(g.phi[:, :, None], phi_p[:, None, :], s, detector)  # (R, M, J)
        terms.append(jnp.einsum("rmj,rjc->rmc", d, a_p))
    terms.append(res[:, None, :])
    return terms


def _longitudinal_terms(beta_m, alpha, g: Geometry, *, p_max, longitudinal):
    params = HairParams(1.5, 0.0, beta_m, 0.5, alpha)  # only beta_m and alpha are read
    return longitudinal_lobes(params, g.sin_o, g.cos_o, g.sin_i, g.cos_i, p_max=p_max, longitudinal=longitudinal)


def _far_impl(eta, sigma_a, beta_m, beta_n, alpha, g, order, p_max, longitudinal, detector):
    an = _azimuthal_terms(eta, sigma_a, beta_n, g, order=order, p_max=p_max, detector=detector)
    m = _longitudinal_terms(beta_m, alpha, g, p_max=p_max, longitudinal=longitudinal)
    return combine(m, an, True)


@functools.partial(jax.custom_jvp, nondiff_argnums=(6, 7, 8, 9))
def far_on_layout(eta, sigma_a, beta_m, beta_n, alpha, g, order, p_max, longitudinal, detector):
    """``bcsdf_far`` on a :class:`Geometry` layout, (R, M, C), with a structured Jacobian."""
    return _far_impl(eta, sigma_a, beta_m, beta_n, alpha, g, order, p_max, longitudinal, detector)


def _is_zero(t):
    return all(isinstance(x, SymbolicZero) for x in jax.tree.leaves(t, is_leaf=lambda x: isinstance(x, SymbolicZero)))


@far_on_layout.defjvp
def _far_jvp(order, p_max, longitudinal, detector, primals, tangents):
    """The JVP assembled from its pieces, each computed once (and independent of the tangents).

    N_p = sum_j D(phi - Phi_pj; s) A_pj. eta moves Phi (hence D) and A; sigma_a moves A only,
    and output channel c depends on sigma_a[c] only (an all-ones tangent gives the diagonal);
    beta_n moves s (hence D); beta_m and alpha move the per-sample longitudinal lobes M_p.
    The per-row pieces (A, Phi and their derivatives) are cheap; the per-sample-per-node ones
    are D and its two derivatives. Under ``vmap`` over tangents (forward-mode Jacobians)
    every piece is unbatched and only the final contraction is batched.
    """
    eta, sigma_a, beta_m, beta_n, alpha, g = primals
    d_eta, d_sigma, d_bm, d_bn, d_alpha, d_g = tangents
    rows = functools.partial(_row_terms, g=g, order=order, p_max=p_max)
    (a, phi, res), (a_e, phi_e, res_e) = jax.jvp(lambda e: rows(e, sigma_a), (eta,), (jnp.ones_like(eta),))
    _, (a_s, _, res_s) = jax.jvp(lambda sg: rows(eta, sg), (sigma_a,), (jnp.ones_like(sigma_a),))
    s, s_b = jax.jvp(azimuthal_scale, (beta_n,), (jnp.ones_like(beta_n),))
    lo = functools.partial(_longitudinal_terms, g=g, p_max=p_max, longitudinal=longitudinal)
    m = lo(beta_m, alpha)
    # Longitudinal tangents (cheap, per sample): one JVP batched over (beta_m, alpha).
    one, zero = jnp.ones_like(beta_m), jnp.zeros_like(beta_m)
    m_t = jax.vmap(lambda tb, ta: jax.jvp(lo, (beta_m, alpha), (tb, ta))[1])(jnp.stack([one, zero]), jnp.stack([zero, one]))
    an, an_e, an_s, an_b = [], [], [], []
    x = g.phi[:, :, None]
    c = sigma_a.shape[-1]
    for a_p, phi_p, a_e_p, phi_e_p, a_s_p in zip(a, phi, a_e, phi_e, a_s):
        q = phi_p[:, None, :]
        shape = x.shape[:2] + q.shape[-1:]
        d, d_e = jax.jvp(lambda qq: np_near(x, qq, s, detector), (jnp.broadcast_to(q, shape),),
                         (jnp.broadcast_to(phi_e_p[:, None, :], shape),))
        _, d_b = jax.jvp(lambda ss: np_near(x, q, ss, detector), (s,), (s_b,))
        # Three contractions over the nodes: D against [A, dA/deta, dA/dsigma] (one, with the
        # channels side by side), dD/deta and dD/dbeta_n against A. (Stacking the two
        # derivatives into one contraction measured 2x slower on CPU.)
        n1 = jnp.einsum("rmj,rjc->rmc", d, jnp.concatenate([a_p, a_e_p, a_s_p], axis=-1))
        an.append(n1[..., :c])
        an_e.append(jnp.einsum("rmj,rjc->rmc", d_e, a_p) + n1[..., c:2 * c])
        an_s.append(n1[..., 2 * c:])
        an_b.append(jnp.einsum("rmj,rjc->rmc", d_b, a_p))
    an.append(res[:, None, :])
    an_e.append(res_e[:, None, :])
    an_s.append(res_s[:, None, :])
    an_b.append(jnp.zeros_like(res)[:, None, :])
    y = combine(m, an, True)
    dy = jnp.zeros_like(y)
    for t, piece in ((d_eta, an_e), (d_sigma, an_s), (d_bn, an_b)):
        if not isinstance(t, SymbolicZero):
            dy = dy + combine(m, piece, True) * t
    for k, t in enumerate((d_bm, d_alpha)):
        if not isinstance(t, SymbolicZero):
            dy = dy + combine([mt[k] for mt in m_t], an, True) * t
    if not _is_zero(d_g):
        d_g = jax.tree.map(lambda t, x: jnp.zeros_like(x) if isinstance(t, SymbolicZero) else t, d_g, g,
                           is_leaf=lambda x: isinstance(x, SymbolicZero))
        _, j = jax.jvp(lambda gg: _far_impl(eta, sigma_a, beta_m, beta_n, alpha, gg, order, p_max, longitudinal, detector), (g,), (d_g,))
        dy = dy + j
    return y, dy


far_on_layout.defjvp(_far_jvp, symbolic_zeros=True)


# --- Parameterisation -----------------------------------------------------------------------


class _Spec(eqx.Module):
    """Static description of the parameter vector z: slots, free mask, absorption model."""

    absorption: str = eqx.field(static=True)
    num_channels: int = eqx.field(static=True)
    free: tuple = eqx.field(static=True)  # group names
    melanin_basis: tuple | None = eqx.field(static=True)  # ((C,), (C,)) coefficients

    @property
    def groups(self):
        names = MELANIN_PARAMETERS if self.absorption == "melanin" else PARAMETERS
        sizes = {"sigma_a": self.num_channels}
        out, k = {}, 0
        for n in names:
            out[n] = tuple(range(k, k + sizes.get(n, 1)))
            k += sizes.get(n, 1)
        return out

    @property
    def size(self):
        return sum(len(v) for v in self.groups.values())

    @property
    def free_index(self):
        return tuple(i for n, idx in self.groups.items() if n in self.free for i in idx)

    def labels(self):
        out = []
        for n, idx in self.groups.items():
            out += [n] if len(idx) == 1 else [f"{n}[{k}]" for k in range(len(idx))]
        return out

    def to_physical(self, z):
        """Physical parameters (dict of arrays) from the full vector z (..., size)."""
        g = self.groups
        at = lambda n: z[..., g[n][0]]  # noqa: E731
        out = {
            "eta": 1.0 + jnp.exp(at("eta")),
            "beta_m": jax.nn.sigmoid(at("beta_m")),
            "beta_n": jax.nn.sigmoid(at("beta_n")),
            "alpha": at("alpha"),
            "scale": jnp.exp(at("scale")),
        }
        if self.absorption == "melanin":
            eu, ph = jnp.exp(at("eumelanin")), jnp.exp(at("pheomelanin"))
            b_eu, b_ph = (jnp.asarray(b, z.dtype) for b in self.melanin_basis)
            out["eumelanin"], out["pheomelanin"] = eu, ph
            out["sigma_a"] = eu[..., None] * b_eu + ph[..., None] * b_ph
        else:
            out["sigma_a"] = jnp.exp(z[..., g["sigma_a"][0]:g["sigma_a"][-1] + 1])
        return out

    def from_physical(self, phys, dtype):
        """The vector z from a dict of physical values (numbers or arrays; NumPy)."""
        z = np.zeros(self.size)
        g = self.groups
        z[g["eta"][0]] = math.log(max(float(phys["eta"]) - 1.0, 1e-6))
        for n in ("beta_m", "beta_n"):
            b = min(max(float(phys[n]), 1e-6), 1.0 - 1e-6)
            z[g[n][0]] = math.log(b / (1.0 - b))
        z[g["alpha"][0]] = float(phys["alpha"])
        z[g["scale"][0]] = math.log(max(float(phys["scale"]), 1e-300))
        if self.absorption == "melanin":
            z[g["eumelanin"][0]] = math.log(max(float(phys["eumelanin"]), 1e-6))
            z[g["pheomelanin"][0]] = math.log(max(float(phys["pheomelanin"]), 1e-6))
        else:
            s = np.broadcast_to(np.asarray(phys["sigma_a"], dtype=float), (self.num_channels,))
            z[g["sigma_a"][0]:g["sigma_a"][-1] + 1] = np.log(np.maximum(s, 1e-6))
        return jnp.asarray(z, dtype)


def _melanin_basis(num_channels, wavelengths):
    if wavelengths is None:
        if num_channels != 3:
            raise ValueError(f"absorption='melanin' needs 3 (RGB) channels or wavelengths=, got {num_channels} channels")
        return (tuple(EUMELANIN_SIGMA_A), tuple(PHEOMELANIN_SIGMA_A))
    wl = np.asarray(wavelengths, dtype=float)
    if wl.shape != (num_channels,):
        raise ValueError(f"wavelengths must have one entry per channel ({num_channels}), got shape {wl.shape}")
    if not np.all((wl >= 360) & (wl <= 780)):
        raise ValueError("wavelengths must be in [360, 780] nm")
    return (tuple(float(x) for x in eumelanin_spectrum(jnp.asarray(wl))), tuple(float(x) for x in pheomelanin_spectrum(jnp.asarray(wl))))


def _make_spec(num_channels, *, free, absorption, wavelengths):
    if absorption not in ABSORPTIONS:
        raise ValueError(f"absorption must be one of {ABSORPTIONS}, got {absorption!r}")
    names = MELANIN_PARAMETERS if absorption == "melanin" else PARAMETERS
    if isinstance(free, str):
        free = tuple(x.strip() for x in free.split(",") if x.strip())
    free = tuple(free)
    for f in free:
        if f not in names:
            raise ValueError(f"free entries must be among {names} (absorption={absorption!r}), got {f!r}")
    if not free:
        raise ValueError("free must name at least one parameter")
    basis = _melanin_basis(num_channels, wavelengths) if absorption == "melanin" else None
    return _Spec(absorption, num_channels, tuple(n for n in names if n in free), basis)


# --- Residuals and solve --------------------------------------------------------------------


class _Options(eqx.Module):
    order: int = eqx.field(static=True)
    p_max: int = eqx.field(static=True)
    longitudinal: str = eqx.field(static=True)
    detector: str = eqx.field(static=True)
    loss: str = eqx.field(static=True)
    loss_scale: float = eqx.field(static=True)


def _robust(r, loss, c):
    """sign(r) sqrt(rho(r^2)), so that the sum of squares is sum rho(r^2) (scipy's losses)."""
    if loss == "linear":
        return r
    s = r * r
    c2 = c * c
    small = s < 1e-12 * c2
    safe_s = jnp.where(small, 1.0, s)
    if loss == "cauchy":
        ratio = jnp.where(small, 1.0, c2 * jnp.log1p(safe_s / c2) / safe_s)
    else:  # huber
        ratio = jnp.where(s <= c2, 1.0, (2.0 * c * jnp.sqrt(safe_s) - c2) / safe_s)
    return r * jnp.sqrt(ratio)


def _full_z(z_free, z_fixed, spec):
    idx = np.asarray(spec.free_index)
    return z_fixed.at[..., idx].set(z_free)


def _model(ph, problem, opts):
    """bcsdf_far on the layout, (R, M, C): at the detector, or averaged over the aperture stencil."""
    f = lambda g: far_on_layout(ph["eta"], ph["sigma_a"], ph["beta_m"], ph["beta_n"], ph["alpha"], g,  # noqa: E731
                                opts.order, opts.p_max, opts.longitudinal, opts.detector)
    if problem.stencil is None:
        return f(problem.geometry)
    return jnp.mean(jax.vmap(f)(problem.stencil), axis=0)


def _plain_residual(z_free, problem, z_fixed, spec, opts):
    ph = spec.to_physical(_full_z(z_free, z_fixed, spec))
    return (ph["scale"] * _model(ph, problem, opts) - problem.value) * problem.weight


def _residual(z_free, args):
    problem, z_fixed, spec, opts = args
    return _robust(_plain_residual(z_free, problem, z_fixed, spec, opts), opts.loss, opts.loss_scale)


def _make_solver(solver, rtol, atol):
    # The RMS norm in the termination test: with optimistix's default max norm every one of
    # thousands of residuals must stop moving to atol + rtol |r_k|, which near zero residuals
    # only happens after the trust region has shrunk through rounding noise (~15 wasted steps).
    # The final Gauss-Newton step is reported as ``optimality`` and checked in the verdict.
    # Linear steps by Cholesky of the (damped) normal equations: the parameter count is small
    # and the z-parameterisation keeps J^T J well conditioned (condition ~1e3 for typical
    # scans); on CPU this is 4-7x faster per step than lineax's QR of the tall Jacobian.
    kw = dict(rtol=rtol, atol=atol, norm=optx.rms_norm)
    normal = lx.Normal(lx.Cholesky())
    if solver == "lm":
        return optx.LevenbergMarquardt(**kw, linear_solver=normal)
    if solver == "gn":
        return optx.GaussNewton(**kw, linear_solver=normal)
    if solver == "dogleg":
        return optx.Dogleg(**kw, linear_solver=normal)
    if solver == "bfgs":
        return optx.BFGS(**kw)
    raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")


def _residual_scale(problem, n_free, curvature=1.0):
    """A constant c making c^2 J^T J ~ ``curvature``: sqrt(curvature n_free / sum (value / sigma)^2).

    optimistix's LM damps with J^T J + lambda I and starts at lambda = 1; the normalised
    residuals of 1 %-noise readings give J^T J ~ 1e4 per reading, so undamped first steps
    overshoot and ~10 steps are wasted shrinking the trust region. For parameters in log-like
    coordinates d model / dz ~ model, so sum (value / sigma)^2 tracks the size of J^T J.
    ``curvature`` ~1 gives damped first steps (far from the optimum); ~100 nearly undamped
    Gauss-Newton steps (close to it). The minimiser does not depend on c; c is held constant
    (no gradient).
    """
    total = jnp.sum((problem.value * problem.weight) ** 2)
    return jax.lax.stop_gradient(jnp.sqrt(curvature * n_free / jnp.where(total > 0, total, 1.0)))


def _scaled_residual(z_free, args):
    *inner, c = args
    return c * _residual(z_free, tuple(inner))


def _solve(problem, z0_free, z_fixed, spec, opts, solver, rtol, atol, max_steps, adjoint, *, with_jacobian=False,
           curvature=1.0):
    """One optimistix solve; returns (z, steps, result code, cost, residual, Jacobian or None).

    The solver sees the residuals times :func:`_residual_scale`; cost, residual and Jacobian
    are returned unscaled. For the Gauss-Newton family they are taken from the solver's final
    state (its linearisation at the last accepted point), so that they cost neither a new
    evaluation nor a second compiled copy of the Jacobian.
    """
    nf = z0_free.shape[-1]
    c = _residual_scale(problem, nf, curvature)
    args = (problem, z_fixed, spec, opts, c)
    sol = optx.least_squares(
        _scaled_residual, _make_solver(solver, rtol, atol), z0_free, args=args, max_steps=max_steps, throw=False,
        adjoint=adjoint,
    )
    f_info = getattr(sol.state, "f_info", None)
    if isinstance(f_info, optx.FunctionInfo.ResidualJac):
        r = f_info.residual / c
        jac = f_info.jac.as_matrix().reshape(-1, nf) / c if with_jacobian else None
    else:
        r = _residual(sol.value, args[:-1])
        jac = jax.jacfwd(_residual)(sol.value, args[:-1]).reshape(-1, nf) if with_jacobian else None
    return sol.value, sol.stats["num_steps"], sol.result._value, 0.5 * jnp.sum(r * r), r, jac


def _diagnostics(problem, z_free, z_fixed, spec, opts, r, jac):
    """J^T J and J^T r of the (robust) residual in z, plain chi^2, plain residuals, the fitted model."""
    r_plain = r if opts.loss == "linear" else _plain_residual(z_free, problem, z_fixed, spec, opts)
    jtj = jac.T @ jac
    jtr = jac.T @ r.reshape(-1)
    chi2 = jnp.sum(r_plain * r_plain)
    # Jacobian of the physical parameters in z (for the delta method).
    phys_jac = jax.jacfwd(lambda zf: spec.to_physical(_full_z(zf, z_fixed, spec)))(z_free)
    phys = spec.to_physical(_full_z(z_free, z_fixed, spec))
    w = problem.weight
    model = problem.value + r_plain / jnp.where(w > 0, w, 1.0)
    return jtj, jtr, chi2, r_plain, phys_jac, phys, model


# --- Initial guess --------------------------------------------------------------------------

_GRID = {
    "eta": (1.35, 1.55, 1.8),
    "beta_m": (0.1, 0.2, 0.35, 0.6),
    "beta_n": (0.15, 0.3, 0.6),
    "alpha": (math.radians(-3.0), 0.0, math.radians(3.0)),
}
_SIGMA_LEVELS = (0.05, 0.15, 0.4, 1.0, 2.5, 6.0)
_MELANIN_LEVELS = (0.1, 0.3, 0.8, 1.5, 3.0, 8.0)
_PHEO_LEVELS = (0.0, 0.3)


def _slice_geometry(g, cols=None, rows=None, lead=0):
    """A Geometry restricted to some columns (samples within rows) or rows; ``lead`` leading axes."""
    pre = (slice(None),) * lead
    per_row = lambda x: x[pre + (rows,)] if rows is not None else x  # noqa: E731
    per_sample = lambda x: x[pre + ((rows if rows is not None else slice(None)), (cols if cols is not None else slice(None)))]  # noqa: E731
    return Geometry(per_row(g.sin_o_row), per_row(g.cos_o_row), *(per_sample(x) for x in (g.sin_o, g.cos_o, g.sin_i, g.cos_i, g.phi)))


def _subsample(problem: FitProblem, max_samples):
    """About ``max_samples`` samples: every k-th within rows, or every k-th row (static slices)."""
    r, m = problem.value.shape[:2]
    if r * m <= max_samples:
        return problem
    k = -(-r * m // max_samples)
    if m >= k:
        cols, rows = slice(None, None, k), None
        sl = (slice(None), cols)
    else:
        cols, rows = None, slice(None, None, -(-r // max(max_samples // m, 1)))
        sl = (rows,)
    stencil = None if problem.stencil is None else _slice_geometry(problem.stencil, cols, rows, lead=1)
    return FitProblem(_slice_geometry(problem.geometry, cols, rows), problem.value[sl], problem.weight[sl],
                      problem.index, stencil, problem.channels, problem.sigma_given)


def _best_scale(model, value, weight2):
    """Linear least-squares scale for fixed shape, and the resulting chi^2 (over the last axes)."""
    num = jnp.sum(weight2 * model * value, axis=(-3, -2, -1))
    den = jnp.sum(weight2 * model * model, axis=(-3, -2, -1))
    s = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 1.0)
    return jnp.maximum(s, 1e-30)


@eqx.filter_jit
def _screen_grid(problem, grid_eb, grid_ma, sigma_cands, opts, scale_fixed, per_channel):
    """Chi^2 of every grid point, with the absorption chosen among candidates and the scale solved.

    grid_eb: (E, 2) (eta, beta_n); grid_ma: (K, 2) (beta_m, alpha); sigma_cands: (S, C)
    candidate sigma_a vectors. With ``per_channel`` each channel picks its own candidate (the
    channels are independent but for the shared scale); otherwise whole vectors are compared.
    Returns cost (E, K), chosen sigma_a (E, K, C), scale (E, K), candidate index (E, K, C).
    """
    g = problem.geometry
    w2, v = problem.weight**2, problem.value
    n_s, c = sigma_cands.shape
    flat = sigma_cands.reshape(-1)

    def an_for(eb):
        terms = _azimuthal_terms(eb[0], flat, eb[1], g, order=opts.order, p_max=opts.p_max, detector=opts.detector)
        return [t.reshape(t.shape[:-1] + (n_s, c)) for t in terms]

    def m_for(ma):
        return _longitudinal_terms(ma[0], ma[1], g, p_max=opts.p_max, longitudinal=opts.longitudinal)

    an = jax.vmap(an_for)(grid_eb)  # each (E, R, M|1, S, C)
    m = jax.vmap(m_for)(grid_ma)  # each (K, R, M)
    model = 0.0
    for mp, ap in zip(m, an):
        model = model + mp[None, :, :, :, None, None] * ap[:, None]  # (E, K, R, M, S, C)
    vv, ww = v[:, :, None, :], w2[:, :, None, :]
    num = jnp.sum(ww * model * vv, axis=(2, 3))  # (E, K, S, C)
    den = jnp.sum(ww * model * model, axis=(2, 3))
    if per_channel:
        sc = num / jnp.where(den > 0, den, 1.0)
        cost_sc = -sc * num  # chi^2 up to a constant, each channel with its own best scale
        best = jnp.argmin(cost_sc, axis=-2)  # (E, K, C)
    else:
        if scale_fixed is None:
            sc = jnp.sum(num, -1) / jnp.where(jnp.sum(den, -1) > 0, jnp.sum(den, -1), 1.0)
        else:
            sc = jnp.broadcast_to(scale_fixed, num.shape[:-1])
        cost_s = jnp.sum(den, -1) * sc * sc - 2.0 * sc * jnp.sum(num, -1)
        best = jnp.broadcast_to(jnp.argmin(cost_s, axis=-1)[..., None], num.shape[:2] + (c,))
    onehot = jax.nn.one_hot(best, n_s, dtype=v.dtype)  # (E, K, C, S)
    model_sel = jnp.einsum("ekrmsc,ekcs->ekrmc", model, onehot)
    chosen = jnp.einsum("sc,ekcs->ekc", sigma_cands, onehot)
    scale = _best_scale(model_sel, v, w2) if scale_fixed is None else jnp.broadcast_to(scale_fixed, model_sel.shape[:2])
    r = (scale[..., None, None, None] * model_sel - v) * problem.weight
    cost = jnp.sum(_robust(r, opts.loss, opts.loss_scale) ** 2, axis=(-3, -2, -1))
    return cost, chosen, scale, best


def _screen_candidates(spec: _Spec, z_start, dtype):
    """Grids (inside JAX) for the screening: (E, 2) eta/beta_n, (K, 2) beta_m/alpha, sigma candidates."""
    ph = spec.to_physical(z_start)
    grid = lambda name: jnp.asarray(_GRID[name], dtype) if name in spec.free else ph[name][None]  # noqa: E731
    eta, bn, bm, al = grid("eta"), grid("beta_n"), grid("beta_m"), grid("alpha")
    eb = jnp.stack(jnp.meshgrid(eta, bn, indexing="ij"), -1).reshape(-1, 2)
    ma = jnp.stack(jnp.meshgrid(bm, al, indexing="ij"), -1).reshape(-1, 2)
    c = spec.num_channels
    if spec.absorption == "melanin":
        eu = jnp.asarray(_MELANIN_LEVELS, dtype) if "eumelanin" in spec.free else ph["eumelanin"][None]
        pheo = jnp.asarray(_PHEO_LEVELS, dtype) if "pheomelanin" in spec.free else ph["pheomelanin"][None]
        pairs = jnp.stack(jnp.meshgrid(eu, pheo, indexing="ij"), -1).reshape(-1, 2)
        b_eu, b_ph = (jnp.asarray(b, dtype) for b in spec.melanin_basis)
        cands = pairs[:, :1] * b_eu + pairs[:, 1:] * b_ph
        return eb, ma, cands, False, pairs
    if "sigma_a" in spec.free:
        cands = jnp.broadcast_to(jnp.asarray(_SIGMA_LEVELS, dtype)[:, None], (len(_SIGMA_LEVELS), c))
        return eb, ma, cands, True, None
    return eb, ma, ph["sigma_a"][None], False, None


class _Config(eqx.Module):
    """Static settings of one fit pipeline."""

    spec: _Spec
    opts: _Options
    screen_opts: _Options
    solver: str = eqx.field(static=True)
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    use_init: bool = eqx.field(static=True)
    init_scale: bool = eqx.field(static=True)  # the start's scale is to be solved linearly
    n_screen: int = eqx.field(static=True)
    screen_samples: int = eqx.field(static=True)


def _linear_scale(problem, z, spec, opts):
    ph = spec.to_physical(z)
    return _best_scale(_model(ph, problem, opts), problem.value, problem.weight**2)


def _fit_core(problem: FitProblem, z_start, cfg: _Config):
    """Screen, solve from every start, pick the best; all in JAX (vmappable over problems)."""
    spec = cfg.spec
    dtype = problem.value.dtype
    g = spec.groups
    starts = []
    if cfg.use_init:
        z0 = z_start
        if cfg.init_scale:
            z0 = z0.at[g["scale"][0]].set(jnp.log(_linear_scale(problem, z0, spec, cfg.opts)))
        starts.append(z0[None])
    screen_cost = jnp.zeros((0,), dtype)
    if cfg.n_screen > 0:
        sub = _subsample(problem, cfg.screen_samples)
        eb, ma, cands, per_channel, pairs = _screen_candidates(spec, z_start, dtype)
        scale_fixed = None if "scale" in spec.free else spec.to_physical(z_start)["scale"]
        cost, chosen, scale, best = _screen_grid(sub, eb, ma, cands, cfg.screen_opts, scale_fixed, per_channel)
        flat = jnp.where(jnp.isfinite(cost), cost, jnp.inf).reshape(-1)
        n = min(cfg.n_screen, flat.shape[0])
        top = jnp.argsort(flat)[:n]
        e_idx, k_idx = top // ma.shape[0], top % ma.shape[0]
        z = jnp.broadcast_to(z_start, (n, spec.size))
        logit = lambda b: jnp.log(b) - jnp.log1p(-b)  # noqa: E731
        upd = {"eta": jnp.log(eb[e_idx, 0] - 1.0), "beta_n": logit(eb[e_idx, 1]), "beta_m": logit(ma[k_idx, 0]),
               "alpha": ma[k_idx, 1], "scale": jnp.log(scale.reshape(-1)[top])}
        for name, val in upd.items():
            if name in spec.free:
                z = z.at[:, g[name][0]].set(val)
        if spec.absorption == "melanin":
            pick = pairs[best.reshape(-1, spec.num_channels)[top, 0]]
            for j, name in enumerate(("eumelanin", "pheomelanin")):
                if name in spec.free:
                    z = z.at[:, g[name][0]].set(jnp.log(jnp.maximum(pick[:, j], 1e-6)))
        elif "sigma_a" in spec.free:
            sig = chosen.reshape(-1, spec.num_channels)[top]
            z = z.at[:, g["sigma_a"][0]:g["sigma_a"][-1] + 1].set(jnp.log(sig))
        starts.append(z)
        screen_cost = flat[top]
    z_starts = jnp.concatenate(starts, axis=0)
    free_idx = np.asarray(spec.free_index)
    adj = optx.ImplicitAdjoint()
    # Stage 1: every start on the subsample with the cheaper quadrature; stage 2: the best one
    # on all the data.
    sub = _subsample(problem, cfg.screen_samples)
    s_opts = cfg.screen_opts
    # Stage 1 only has to reach the basin: 100x looser tolerances (stage 2 converges fully).
    one = lambda z0: _solve(sub, z0[free_idx], z_start, spec, s_opts, cfg.solver, 100 * cfg.rtol, 100 * cfg.atol,  # noqa: E731
                            cfg.max_steps, adj)
    # lax.map, not vmap: optimistix's LM under vmap ran ~15x slower than the starts one by one.
    values1, steps1, results1, costs1, _, _ = jax.lax.map(one, z_starts)
    best1 = jnp.argmin(jnp.where(jnp.isfinite(costs1), costs1, jnp.inf))
    z_best, steps, result, cost, r, jac = _solve(problem, values1[best1], z_start, spec, cfg.opts, cfg.solver, cfg.rtol,
                                                 cfg.atol, cfg.max_steps, adj, with_jacobian=True, curvature=100.0)
    jtj, jtr, chi2, r_plain, phys_jac, phys, model = _diagnostics(problem, z_best, z_start, spec, cfg.opts, r, jac)
    return {
        "z_free": z_best, "z_full": _full_z(z_best, z_start, spec), "steps": steps, "result": result,
        "cost": cost, "jtj": jtj, "jtr": jtr, "chi2": chi2, "residual": problem.to_samples(r_plain),
        "model": problem.to_samples(model),
        "phys_jac": phys_jac, "phys": phys, "start_costs": costs1, "start_values": values1, "start_results": results1,
        "start_steps": steps1, "screen_cost": screen_cost, "sub_readings": jnp.sum(sub.weight > 0),
    }


_fit_core_jit = eqx.filter_jit(_fit_core)
_fit_core_batch = eqx.filter_jit(jax.vmap(_fit_core, in_axes=(0, None, None)))


# --- Results --------------------------------------------------------------------------------


@dataclasses.dataclass
class FitResult:
    """The outcome of :func:`fit`.

    Attributes:
      params: fitted :class:`HairParams` (tilt in radians).
      scale: fitted (or fixed) calibration factor.
      stderr: standard errors, a dict with keys eta, sigma_a, beta_m, beta_n, alpha, scale
        (and eumelanin, pheomelanin with absorption="melanin"); NaN for fixed parameters,
        inf where the data do not determine the parameter at all.
      melanin: {"eumelanin", "pheomelanin"} when fitted so, else None.
      covariance: covariance of the free entries of z (the fit's internal vector), with
        ``labels``.
      cost: final value of the (robust) objective, 1/2 sum rho(r^2).
      chi2, dof, chi2_per_dof: sum of squared normalised residuals (plain, outliers included).
      residuals: (N, C) normalised residuals (model - value) / sigma, in the data's order.
      model: (N, C) fitted readings, scale * bcsdf_far.
      steps, result, converged: solver steps, optimistix status, and whether it succeeded.
      solver, loss, free: the settings used.
      seconds: wall time of the whole fit (including compilation on a first call).
      warnings: why the fit may not be trustworthy, in words; trustworthy: no warning of the
        serious kind (not converged, chi^2 inconsistent with the noise, poorly constrained or
        degenerate parameters, a second minimum).
      starts: (cost, steps, result) of every start (stage 1, on the subsample).
      optimality: the Gauss-Newton step still left at the end, in standard errors (max over
        the free parameters); above 0.1 the verdict says the solver stopped early.
    """

    params: HairParams
    scale: float
    stderr: dict
    melanin: dict | None
    covariance: np.ndarray
    labels: list
    cost: float
    chi2: float
    dof: int
    chi2_per_dof: float
    residuals: np.ndarray
    model: np.ndarray
    steps: int
    result: str
    converged: bool
    solver: str
    loss: str
    free: tuple
    channels: tuple
    sigma_given: bool
    seconds: float
    warnings: list
    trustworthy: bool
    starts: list
    optimality: float = 0.0

    def to_dict(self):
        """The JSON layout of ``hairjax fit --out`` (docs/fitting.md)."""

        def num(x):
            x = float(x)
            return x if math.isfinite(x) else None

        p = self.params
        params = {
            "eta": float(p.eta), "sigma_a": [float(x) for x in np.asarray(p.sigma_a)], "beta_m": float(p.beta_m),
            "beta_n": float(p.beta_n), "alpha_deg": math.degrees(float(p.alpha)), "scale": float(self.scale),
        }
        se = self.stderr
        stderr = {
            "eta": num(se["eta"]), "sigma_a": [num(x) for x in np.asarray(se["sigma_a"])], "beta_m": num(se["beta_m"]),
            "beta_n": num(se["beta_n"]), "alpha_deg": num(math.degrees(float(se["alpha"]))), "scale": num(se["scale"]),
        }
        if self.melanin is not None:
            for k in ("eumelanin", "pheomelanin"):
                params[k] = float(self.melanin[k])
                stderr[k] = num(se[k])
        from . import __version__

        return {
            "params": params, "stderr": stderr, "converged": bool(self.converged), "trustworthy": bool(self.trustworthy),
            "warnings": list(self.warnings), "chi2_per_dof": num(self.chi2_per_dof), "chi2": num(self.chi2),
            "dof": int(self.dof), "cost": num(self.cost), "steps": int(self.steps), "solver": self.solver,
            "result": self.result, "loss": self.loss, "free": list(self.free), "channels": list(self.channels),
            "sigma_given": bool(self.sigma_given), "seconds": float(self.seconds), "optimality": num(self.optimality),
            "starts": [{"cost": num(c), "steps": int(s), "result": r} for c, s, r in self.starts],
            "hairjax_version": __version__,
        }

    def table(self, truth=None, truth_scale=None):
        """A text table of the fitted values with 1-sigma errors (and the truth, if given)."""
        rows = [("eta", float(self.params.eta), self.stderr["eta"], None if truth is None else float(truth.eta))]
        sig = np.asarray(self.params.sigma_a)
        for k, ch in enumerate(self.channels):
            rows.append((f"sigma_a[{ch}]", sig[k], np.asarray(self.stderr["sigma_a"])[k],
                         None if truth is None else float(np.asarray(truth.sigma_a)[k])))
        for name in ("beta_m", "beta_n"):
            rows.append((name, float(getattr(self.params, name)), self.stderr[name],
                         None if truth is None else float(getattr(truth, name))))
        rows.append(("alpha (deg)", math.degrees(float(self.params.alpha)), math.degrees(float(self.stderr["alpha"])),
                     None if truth is None else math.degrees(float(truth.alpha))))
        rows.append(("scale", float(self.scale), self.stderr["scale"], truth_scale))
        head = f"{'parameter':<14}{'fitted':>12}{'1-sigma':>11}" + ("" if truth is None else f"{'true':>11}{'off/sigma':>11}")
        lines = [head, "-" * len(head)]
        for name, v, e, t in rows:
            e = float(e)
            es = "fixed" if math.isnan(e) else f"{e:.3g}"
            line = f"{name:<14}{v:>12.5g}{es:>11}"
            if truth is not None:
                tv = "" if t is None else f"{t:.5g}"
                z = "" if (t is None or not e > 0 or not math.isfinite(e)) else f"{(v - t) / e:+.2f}"
                line += f"{tv:>11}{z:>11}"
            lines.append(line)
        return "\n".join(lines)


_RELATIVE_LIMIT = {"sigma_a": 0.25, "beta_m": 0.25, "beta_n": 0.25, "scale": 0.25, "eumelanin": 0.25}


def _assess(spec, phys, se, corr, labels, chi2, dof, sigma_given, loss, robust_chi2, converged, result, others, order):
    """Warnings, in words, and whether none of them is serious."""
    warn, serious = [], False
    if not converged:
        warn.append(f"the solver did not converge ({result}); the values are where it stopped")
        serious = True
    if dof <= 0:
        warn.append(f"no degrees of freedom left ({dof}): more free parameters than readings")
        serious = True
    else:
        x2 = (robust_chi2 if loss != "linear" else chi2) / dof
        if sigma_given:
            z = (x2 * dof - dof) / math.sqrt(2.0 * dof)
            if z > 5.0:
                warn.append(
                    f"chi2/dof = {x2:.3g} is inconsistent with the stated sigma (expected 1 +- {math.sqrt(2.0 / dof):.2g}): "
                    "the model does not describe these data to within their noise (model error, outliers or "
                    "underestimated sigma); standard errors were scaled by sqrt(chi2/dof) and are then only indicative"
                )
                serious = True
            elif z < -5.0:
                warn.append(f"chi2/dof = {x2:.3g} is well below 1: the stated sigma seem overestimated (standard errors too large)")
        else:
            warn.append(
                "the data carry no sigma columns: chi2 cannot be checked against the noise; standard errors assume "
                "relative weights of 1 % plus 0.1 % of the peak and are scaled by sqrt(chi2/dof)"
            )
    for name in spec.free:
        v, e = np.asarray(phys[name], float), np.asarray(se[name], float)
        if not np.all(np.isfinite(e)):
            warn.append(f"{name} is not determined by these data (its standard error is infinite)")
            serious = True
            continue
        if name == "eta":
            bad = e > 0.02 * v
        elif name == "alpha":
            bad = e > math.radians(1.0)
        elif name == "pheomelanin":
            bad = e > 0.25 * max(float(phys["eumelanin"]), float(v), 1e-3)
        else:
            bad = np.any(e > _RELATIVE_LIMIT[name] * np.abs(v))
        if np.any(bad):
            shown = f"{math.degrees(float(e)):.2g} deg" if name == "alpha" else np.array2string(e, precision=2)
            warn.append(f"{name} is poorly constrained by these data (standard error {shown})")
            serious = True
    for name in ("beta_m", "beta_n"):
        if name in spec.free and not 0.02 < float(phys[name]) < 0.95:
            warn.append(f"{name} = {float(phys[name]):.3g} is at the edge of its range: the data may not determine it")
            serious = True
    if "sigma_a" in spec.free and np.any(np.asarray(phys["sigma_a"]) < 1e-3):
        warn.append("some sigma_a is ~0 (< 1e-3): the fit pushed it to the bound of its range")
    if corr is not None and corr.shape[0] > 1:
        iu = np.triu_indices(corr.shape[0], 1)
        c = np.abs(corr[iu])
        if c.size and np.nanmax(c) > 0.999:
            k = int(np.nanargmax(c))
            warn.append(f"{labels[iu[0][k]]} and {labels[iu[1][k]]} are nearly degenerate (correlation {corr[iu][k]:+.4f})")
            serious = True
    # Quadrature over h: the error of the order-n rule grows fast once the azimuthal logistic
    # scale s is below ~4 node spacings (measured against the reference rule, docs/fitting.md:
    # order 64 gives < 5e-4 of the peak for beta_n >= 0.2, order 96 for beta_n >= 0.15).
    s = float(azimuthal_scale(float(phys["beta_n"])))
    if order * s < 4.0:
        warn.append(
            f"beta_n = {float(phys['beta_n']):.3g} is narrow for order={order} (order x s = {order * s:.2g} < 4): the "
            f"model's quadrature error may bias the fit; refit with order >= {int(math.ceil(4.0 / s))}"
        )
        serious = True
    for note in others:
        warn.append(note)
        serious = True
    return warn, not serious


def _covariance(jtj):
    """Inverse of J^T J by eigen-decomposition; directions with ~0 curvature get infinite variance."""
    jtj = np.asarray(jtj, dtype=float)
    lam, vec = np.linalg.eigh(jtj)
    lam_max = max(float(np.max(lam)), 1e-300)
    null = lam <= lam_max * 1e3 * np.finfo(float).eps * jtj.shape[0]
    inv = np.where(null, 0.0, 1.0 / np.where(null, 1.0, lam))
    cov = (vec * inv) @ vec.T
    undetermined = np.any(np.abs(vec[:, null]) > 1e-3, axis=1) if np.any(null) else np.zeros(jtj.shape[0], bool)
    return cov, undetermined


def _result_from_core(core, spec, cfg, problem_channels, sigma_given, n_readings, seconds):
    free_idx = list(spec.free_index)
    nf = len(free_idx)
    labels_all = spec.labels()
    labels = [labels_all[i] for i in free_idx]
    chi2 = float(core["chi2"])
    dof = n_readings - nf
    cov, undetermined = _covariance(core["jtj"])
    robust_chi2 = 2.0 * float(core["cost"])
    x2 = (robust_chi2 if cfg.opts.loss != "linear" else chi2) / max(dof, 1)
    inflate = math.sqrt(x2) if not sigma_given else max(1.0, math.sqrt(x2))
    cov = cov * inflate**2
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    sd = np.where(undetermined, np.inf, sd)
    corr = cov / np.outer(np.where(sd > 0, sd, 1), np.where(sd > 0, sd, 1)) if nf > 1 else None
    phys = {k: np.asarray(v) for k, v in core["phys"].items()}
    se = {}
    for k, jac in core["phys_jac"].items():
        jac = np.asarray(jac, dtype=float)  # (..., nf)
        j2 = jac.reshape(-1, nf)
        var = np.einsum("ij,jk,ik->i", j2, cov, j2)
        touched = np.any(np.abs(j2) > 0, axis=1)
        inf_hit = np.any((np.abs(j2) > 0) & undetermined[None, :], axis=1)
        out = np.where(touched, np.sqrt(np.maximum(var, 0.0)), np.nan)
        out = np.where(inf_hit, np.inf, out)
        se[k] = out.reshape(jac.shape[:-1])
    # Distance to the optimum: the Gauss-Newton step that is left, in standard errors.
    # (In the determined subspace only: undetermined directions are reported on their own.)
    sd0 = sd / inflate
    step = -(cov / inflate**2) @ np.asarray(core["jtr"], float)
    ok = np.isfinite(sd0) & (sd0 > 0)
    optimality = float(np.max(np.abs(step[ok]) / sd0[ok])) if np.any(ok) else 0.0
    # Other starts (stage 1, on the subsample) that ended in a different minimum of
    # statistically equal cost: parameters apart by > 3 of their subsample standard errors.
    others = []
    costs = np.asarray(core["start_costs"], float)
    vals = np.asarray(core["start_values"], float)
    best = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
    sub_scale = math.sqrt(n_readings / max(int(core["sub_readings"]), 1))
    sd_sub = np.where(np.isfinite(sd) & (sd > 0), sd * sub_scale, np.inf)
    for k in range(costs.shape[0]):
        if k == best or not np.isfinite(costs[k]):
            continue
        if costs[k] - costs[best] < max(1.0, 1e-3 * costs[best]) * inflate**2 and np.any(np.abs(vals[k] - vals[best]) > 3 * sd_sub):
            others.append(
                f"start {k} reached a different minimum of nearly the same cost ({costs[k]:.6g} vs {costs[best]:.6g} "
                "on the subsample): the data do not single out one solution"
            )
            break
    if optimality > 0.1:
        others.append(f"the solver stopped {optimality:.2g} standard errors from the optimum (a Gauss-Newton step away)")
    result_names = _result_names()
    code = int(core["result"])
    result = result_names.get(code, str(code))
    converged = code == 0
    warnings, trustworthy = _assess(
        spec, phys, se, corr, labels, chi2, dof, sigma_given, cfg.opts.loss, robust_chi2, converged, result, others,
        cfg.opts.order,
    )
    params = HairParams(phys["eta"], phys["sigma_a"], phys["beta_m"], phys["beta_n"], phys["alpha"])
    melanin = None
    if spec.absorption == "melanin":
        melanin = {"eumelanin": float(phys["eumelanin"]), "pheomelanin": float(phys["pheomelanin"])}
    for k in ("eta", "sigma_a", "beta_m", "beta_n", "alpha", "scale", "eumelanin", "pheomelanin"):
        if k in phys and k not in se:
            se[k] = np.full(np.shape(phys[k]), np.nan)
    starts = [(float(c), int(s), result_names.get(int(r), str(int(r))))
              for c, s, r in zip(costs, np.asarray(core["start_steps"]), np.asarray(core["start_results"]))]
    return FitResult(
        params=params, scale=float(phys["scale"]), stderr=se, melanin=melanin, covariance=cov, labels=labels,
        cost=float(core["cost"]), chi2=chi2, dof=dof, chi2_per_dof=chi2 / dof if dof > 0 else float("nan"),
        residuals=np.asarray(core["residual"]), model=np.asarray(core["model"]), steps=int(core["steps"]),
        result=result, converged=converged, solver=cfg.solver, loss=cfg.opts.loss, free=spec.free,
        channels=tuple(problem_channels), sigma_given=sigma_given, seconds=seconds, warnings=warnings,
        trustworthy=trustworthy, starts=starts, optimality=optimality,
    )


def _result_names():
    """optimistix RESULTS code -> name (e.g. 0 -> "successful")."""
    return {int(item._value): name for name, item in optx.RESULTS._name_to_item.items()}


# --- Public entry points --------------------------------------------------------------------


def _parse_init(init, spec):
    """Physical start values (dict) from None, HairParams, a FitResult or a dict."""
    if init is None:
        return {}
    if isinstance(init, FitResult):
        d = {"eta": init.params.eta, "sigma_a": init.params.sigma_a, "beta_m": init.params.beta_m,
             "beta_n": init.params.beta_n, "alpha": init.params.alpha, "scale": init.scale}
        if init.melanin is not None:
            d.update(init.melanin)
        return {k: np.asarray(v) for k, v in d.items()}
    if isinstance(init, HairParams):
        return {k: np.asarray(getattr(init, k)) for k in ("eta", "sigma_a", "beta_m", "beta_n", "alpha")}
    if isinstance(init, dict):
        allowed = set(PARAMETERS) | {"alpha_deg", "eumelanin", "pheomelanin"}
        out = {}
        for k, v in init.items():
            if k not in allowed:
                raise ValueError(f"init has unknown key {k!r}; allowed: {sorted(allowed)}")
            if k == "alpha_deg":
                out["alpha"] = np.deg2rad(np.asarray(v, dtype=float))
            else:
                out[k] = np.asarray(v, dtype=float)
        return out
    raise TypeError(f"init must be None, HairParams, FitResult or dict, got {type(init).__name__}")


def _check_init_values(start):
    # The same ranges as HairParams (hairjax._params.VALUE_RANGES). A start on the open edge
    # of the fit's unconstrained map (eta = 1, sigma_a = 0) begins a step inside it
    # (FitLayout.from_physical).
    problems = value_problems(start, "init ")
    if problems:
        raise ValueError("; ".join(problems))


def _check_options(solver, loss, loss_scale, order, p_max, longitudinal, detector, starts, max_steps, rtol, atol):
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if not (isinstance(loss_scale, (int, float)) and loss_scale > 0 and math.isfinite(loss_scale)):
        raise ValueError(f"loss_scale must be a finite number > 0, got {loss_scale!r}")
    for name, v, lo in (("order", order, 2), ("p_max", p_max, 1), ("starts", starts, 1), ("max_steps", max_steps, 1)):
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            raise ValueError(f"{name} must be a Python int >= {lo}, got {v!r}")
    if longitudinal not in LONGITUDINAL:
        raise ValueError(f"longitudinal must be one of {LONGITUDINAL}, got {longitudinal!r}")
    if detector not in DETECTORS:
        raise ValueError(f"detector must be one of {DETECTORS}, got {detector!r}")
    for name, v in (("rtol", rtol), ("atol", atol)):
        if not (isinstance(v, (int, float)) and v > 0):
            raise ValueError(f"{name} must be a number > 0, got {v!r}")


def _prepare(problem_channels, dtype, init, *, free, solver, loss, loss_scale, absorption, wavelengths, order, p_max,
             longitudinal, detector, starts, screen_samples, screen_order, max_steps, rtol, atol):
    _check_options(solver, loss, loss_scale, order, p_max, longitudinal, detector, starts, max_steps, rtol, atol)
    c = len(problem_channels)
    names = MELANIN_PARAMETERS if absorption == "melanin" else PARAMETERS
    spec = _make_spec(c, free=names if free is None else free, absorption=absorption,
                      wavelengths=None if wavelengths is None else tuple(float(w) for w in wavelengths))
    start = _parse_init(init, spec)
    _check_init_values(start)
    if "sigma_a" in start and absorption == "sigma_a" and np.size(start["sigma_a"]) not in (1, c):
        raise ValueError(f"init sigma_a must have 1 or {c} channels, got {np.size(start['sigma_a'])}")
    for name in names:
        if name not in spec.free and name not in start and name != "scale":
            raise ValueError(f"parameter {name!r} is fixed (not in free) but init gives no value for it")
    use_init = init is not None
    default = {"eta": 1.55, "sigma_a": np.full(c, 0.5), "beta_m": 0.3, "beta_n": 0.3, "alpha": math.radians(2.0),
               "scale": 1.0, "eumelanin": 1.3, "pheomelanin": 0.1}
    full = {**default, **start}
    z_start = spec.from_physical(full, dtype)
    init_scale = "scale" in spec.free and "scale" not in start
    n_screen = starts - (1 if use_init else 0)
    opts = _Options(order, p_max, longitudinal, detector, loss, float(loss_scale))
    screen_opts = _Options(min(order, screen_order), p_max, longitudinal, detector, loss, float(loss_scale))
    cfg = _Config(spec, opts, screen_opts, solver, float(rtol), float(atol), max_steps, use_init, init_scale, n_screen,
                  int(screen_samples))
    return cfg, z_start


def fit(
    data,
    init=None,
    *,
    free=None,
    solver: str = "lm",
    loss: str = "linear",
    loss_scale: float = 3.0,
    absorption: str = "sigma_a",
    wavelengths=None,
    order: int = 64,
    p_max: int = 3,
    longitudinal: str = "exact",
    detector: str = "logistic",
    starts: int = 3,
    screen_samples: int = 1024,
    screen_order: int = 32,
    max_steps: int = 256,
    rtol: float = 1e-5,
    atol: float = 1e-7,
    aperture_deg: float = 0.0,
) -> FitResult:
    """Fit fiber parameters to far-field readings (``docs/fitting.md``).

    Args:
      data: :class:`hairjax.io.Measurements` (or a :class:`FitProblem` from :func:`fit_problem`).
      init: None (a coarse grid search finds the starts), :class:`HairParams`, a previous
        :class:`FitResult`, or a dict with any of eta, sigma_a, beta_m, beta_n, alpha
        (radians) or alpha_deg, scale, eumelanin, pheomelanin. Fixed parameters take their
        value from here (scale defaults to 1).
      free: names of the fitted parameters (default all): among eta, sigma_a, beta_m, beta_n,
        alpha, scale; with absorption="melanin" eumelanin and pheomelanin replace sigma_a.
        A comma-separated string works too.
      solver: "lm" (Levenberg-Marquardt, default), "gn" (Gauss-Newton), "dogleg", "bfgs".
      loss: "linear" (least squares), "huber" or "cauchy" (robust to outliers), on
        normalised residuals with ``loss_scale`` (in sigmas) as the soft threshold.
      absorption: "sigma_a" (one coefficient per channel) or "melanin" (eumelanin and
        pheomelanin concentrations; RGB with pbrt's coefficients, or spectral with
        ``wavelengths`` in nm, one per channel).
      order: Gauss-Legendre nodes over h of the far-field model (64 is accurate to ~2e-5
        relative for beta_n >= 0.2; see docs/fitting.md for the measurement).
      p_max, longitudinal, detector: model options as in :func:`hairjax.bcsdf_far`.
      starts: number of solver starts (the init, if given, and the best grid points).
      screen_samples, screen_order: size of the subsample and quadrature order of the grid search.
      max_steps, rtol, atol: solver limits and tolerances (optimistix's Cauchy test on the
        change of z and of the residuals, in the RMS norm). The step left at the end is
        measured and reported (``optimality``).
      aperture_deg: angular radius of the detector aperture, modelled by a four-point ring
        (second order in the radius; costs 4x). 0: point detector.

    Returns a :class:`FitResult`. A fit that does not converge, does not match the noise,
    or leaves a parameter undetermined says so in ``warnings`` and ``trustworthy``.
    """
    t0 = time.perf_counter()
    problem = data if isinstance(data, FitProblem) else fit_problem(data, aperture_deg=aperture_deg)
    cfg, z_start = _prepare(
        problem.channels, problem.value.dtype, init, free=free, solver=solver, loss=loss, loss_scale=loss_scale,
        absorption=absorption, wavelengths=wavelengths, order=order, p_max=p_max, longitudinal=longitudinal,
        detector=detector, starts=starts, screen_samples=screen_samples, screen_order=screen_order,
        max_steps=max_steps, rtol=rtol, atol=atol,
    )
    core = _fit_core_jit(problem, z_start, cfg)
    core = jax.device_get(core)
    seconds = time.perf_counter() - t0
    n_readings = problem.num_samples * problem.num_channels
    return _result_from_core(core, cfg.spec, cfg, problem.channels, problem.sigma_given, n_readings, seconds)


# fit's options and their defaults, read from its signature (so the batch and objective
# entry points cannot drift from it); aperture_deg belongs to the problem, not the fit.
_FIT_DEFAULTS = {
    name: p.default for name, p in inspect.signature(fit).parameters.items()
    if p.kind is inspect.Parameter.KEYWORD_ONLY and name != "aperture_deg"
}


def fit_batch(datasets, init=None, *, devices=None, **kwargs):
    """Fit many fibers at once: ``vmap`` over data sets of equal shape, sharded over devices.

    Args:
      datasets: a list of :class:`hairjax.io.Measurements` with the same number of samples and
        channels (their geometries may differ; they are padded to one layout).
      init: as :func:`fit`, shared by all fibers.
      devices: the devices to shard the fibers over (default ``jax.devices()``); with more
        than one, the fiber axis is split over a 1-D mesh.
      kwargs: the options of :func:`fit`.

    Returns a list of :class:`FitResult` (``seconds`` is the wall time of the whole batch).
    """
    t0 = time.perf_counter()
    datasets = list(datasets)
    if not datasets:
        raise ValueError("datasets must hold at least one Measurements")
    kwargs = dict(kwargs)
    aperture_deg = kwargs.pop("aperture_deg", 0.0)
    opts = {**_FIT_DEFAULTS, **kwargs}
    unknown = set(kwargs) - set(_FIT_DEFAULTS)
    if unknown:
        raise TypeError(f"fit_batch got unexpected options {sorted(unknown)}")
    first = fit_problem(datasets[0], aperture_deg=aperture_deg)
    row_length = first.value.shape[1]
    layouts = [_layout(np.asarray(d.theta_o, dtype=float), row_length=row_length)[0].shape[0] for d in datasets]
    rows = max(layouts)
    problems = [fit_problem(d, aperture_deg=aperture_deg, row_length=row_length, rows=rows) for d in datasets]
    for k, p in enumerate(problems):
        if p.num_samples != first.num_samples:
            raise ValueError(f"datasets[{k}] has {p.num_samples} samples, datasets[0] {first.num_samples}: batches need equal shapes")
    batch = stack_problems(problems)
    cfg, z_start = _prepare(first.channels, first.value.dtype, init, **opts)
    devices = jax.devices() if devices is None else list(devices)
    n = len(problems)
    if len(devices) > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        pad = (-n) % len(devices)
        if pad:
            batch = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:1], pad, axis=0)]), batch)
        mesh = Mesh(np.asarray(devices), ("fiber",))
        batch = jax.device_put(batch, NamedSharding(mesh, PartitionSpec("fiber")))
    core = jax.device_get(_fit_core_batch(batch, z_start, cfg))
    seconds = time.perf_counter() - t0
    n_readings = first.num_samples * first.num_channels
    out = []
    for k in range(n):
        ck = jax.tree.map(lambda x: x[k], core)
        out.append(_result_from_core(ck, cfg.spec, cfg, first.channels, first.sigma_given, n_readings, seconds))
    return out


def fit_solve(problem: FitProblem, init, **kwargs):
    """The solver alone, differentiable with respect to the data (implicit differentiation).

    ``problem`` from :func:`fit_problem` (replace readings with :meth:`FitProblem.with_values`);
    ``init`` as in :func:`fit` (a previous :class:`FitResult` is a good start). Options as
    :func:`fit`, but no grid search (``starts`` is ignored) and tighter default tolerances.
    Returns a dict of physical parameters (eta, sigma_a, beta_m, beta_n, alpha, scale, and
    melanin concentrations if so fitted). Its derivatives with respect to ``problem.value``
    (or ``problem.weight``) come from the implicit function theorem at the optimum
    (``optimistix.ImplicitAdjoint``), not from unrolling the iterations.
    """
    opts = {**_FIT_DEFAULTS, "rtol": 1e-8, "atol": 1e-10, **kwargs, "starts": 1}
    unknown = set(kwargs) - set(_FIT_DEFAULTS)
    if unknown:
        raise TypeError(f"fit_solve got unexpected options {sorted(unknown)}")
    if init is None:
        raise ValueError("fit_solve needs init (e.g. the FitResult of hairjax.fit)")
    cfg, z_start = _prepare(problem.channels, problem.value.dtype, init, **opts)
    return _fit_solve_jit(problem, z_start, cfg)


@eqx.filter_jit
def _fit_solve_jit(problem, z_start, cfg):
    spec = cfg.spec
    z0 = z_start
    if cfg.init_scale:
        z0 = z0.at[spec.groups["scale"][0]].set(jnp.log(jax.lax.stop_gradient(_linear_scale(problem, z0, spec, cfg.opts))))
    free_idx = np.asarray(spec.free_index)
    z, steps, result, _, _, _ = _solve(problem, z0[free_idx], z_start, spec, cfg.opts, cfg.solver, cfg.rtol, cfg.atol,
                                       cfg.max_steps, optx.ImplicitAdjoint(), curvature=100.0)
    out = spec.to_physical(_full_z(z, z_start, spec))
    out["steps"], out["result"] = steps, result
    return out


class FitObjective:
    """The fit's residuals and Jacobian as plain functions, for other optimisers (e.g. SciPy).

    Built by :func:`fit_objective`. ``residual(z)`` and ``jacobian(z)`` take the free entries
    of the fit's internal vector z (see the module docstring) and return NumPy arrays of
    shape (K,) and (K, n_free), K = readings (padding included, with zero residual);
    ``z0`` is the start from ``init``; ``physical(z)`` maps back to named parameters. These
    are exactly the residuals :func:`fit` minimises (same layout, model and weights).
    """

    def __init__(self, problem, cfg, z_start):
        self.problem, self.cfg, self.z_start = problem, cfg, z_start
        spec, opts = cfg.spec, cfg.opts
        idx = np.asarray(spec.free_index)
        z0 = z_start
        if cfg.init_scale:
            z0 = z0.at[spec.groups["scale"][0]].set(jnp.log(_linear_scale(problem, z0, spec, opts)))
        self.z0 = np.asarray(z0[idx])
        self.labels = [spec.labels()[i] for i in idx]

    def _z(self, z):
        return jnp.asarray(z, self.problem.value.dtype)

    def residual(self, z):
        return np.asarray(_objective_residual(self._z(z), self.problem, self.z_start, self.cfg))

    def jacobian(self, z):
        return np.asarray(_objective_jacobian(self._z(z), self.problem, self.z_start, self.cfg))

    def physical(self, z):
        return {k: np.asarray(v) for k, v in _objective_physical(self._z(z), self.z_start, self.cfg).items()}


# Module-level and taking the problem as an argument: every FitObjective of one shape and
# configuration shares one compilation, and the data are not baked into the program.
@eqx.filter_jit
def _objective_residual(zf, problem, z_start, cfg):
    return _residual(zf, (problem, z_start, cfg.spec, cfg.opts)).reshape(-1)


@eqx.filter_jit
def _objective_jacobian(zf, problem, z_start, cfg):
    return jax.jacfwd(_residual)(zf, (problem, z_start, cfg.spec, cfg.opts)).reshape(-1, zf.shape[0])


@eqx.filter_jit
def _objective_physical(zf, z_start, cfg):
    return cfg.spec.to_physical(_full_z(zf, z_start, cfg.spec))


def fit_objective(data, init=None, **kwargs) -> FitObjective:
    """:class:`FitObjective` for ``data`` (Measurements or FitProblem) with :func:`fit`'s options."""
    kwargs = dict(kwargs)
    aperture_deg = kwargs.pop("aperture_deg", 0.0)
    unknown = set(kwargs) - set(_FIT_DEFAULTS)
    if unknown:
        raise TypeError(f"fit_objective got unexpected options {sorted(unknown)}")
    problem = data if isinstance(data, FitProblem) else fit_problem(data, aperture_deg=aperture_deg)
    cfg, z_start = _prepare(problem.channels, problem.value.dtype, init, **{**_FIT_DEFAULTS, **kwargs})
    return FitObjective(problem, cfg, z_start)
