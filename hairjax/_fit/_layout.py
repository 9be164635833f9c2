"""The fit's data layout: samples in rows of equal incident direction (docs/fitting.md).

A goniophotometer scan shares one detector inclination theta_o over many samples, and every
h-dependent quantity of the far field of a circular fiber depends on theta_o only
(:mod:`hairjax._farfield`). The samples are therefore laid out in rows of equal theta_o,
(R, M), padded with masked samples, so that the path quantities are computed once per row.
An elliptical section with a fixed rotation sees the detector's azimuth too, relative to the
section's axes: its rows are those of equal (theta_o, phi_o - rotation of the row), the
row's rotation being the rig's (``Measurements.rotation``, 0 without it); the fitted mounting
rotation is added in the model. The random orientation averages over the rotation, so it
depends on theta_o alone again and uses the circle's rows.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._directions import direction_angles
from .._quadrature import offset_directions, ring_rule
from .._tuning import FIT_ROW_COST
from .._validate import choice_option
from ..io import Measurements
from ._parameters import SECTIONS


class RowGeometry(eqx.Module):
    """Samples laid out in rows of equal incident direction: per row (R,), per sample (R, M).

    ``cos_psi_row``, ``sin_psi_row``: the row's detector azimuth less its rig rotation,
    phi_o - rotation (meaningful where rows are keyed by it: ``FitProblem.by_azimuth``).
    """

    sin_o_row: jnp.ndarray
    cos_o_row: jnp.ndarray
    cos_psi_row: jnp.ndarray
    sin_psi_row: jnp.ndarray
    sin_o: jnp.ndarray
    cos_o: jnp.ndarray
    sin_i: jnp.ndarray
    cos_i: jnp.ndarray
    phi: jnp.ndarray


class FitProblem(eqx.Module):
    """A measurement laid out for fitting (build with :func:`fit_problem`).

    ``value`` and ``weight`` are (R, M, C); ``weight`` is 1 / sigma on real samples and 0 on
    padding. ``stencil`` (None without an aperture) holds the geometry of the four detector
    directions of :func:`hairjax._quadrature.ring_rule` around each detector, whose mean is
    the mean over the aperture to second order in its radius. ``index`` (N,) gives the flat
    position in the (R, M) layout of each original sample, so ``value.reshape(-1, C)[index]``
    is the original table. ``by_azimuth``: rows are keyed by (theta_o, phi_o - rotation), as
    an elliptical section with a fixed rotation needs (``fit_problem(..., cross_section=)``).
    """

    geometry: RowGeometry
    value: jnp.ndarray
    weight: jnp.ndarray
    index: jnp.ndarray
    stencil: RowGeometry | None
    channels: tuple = eqx.field(static=True)
    sigma_given: bool = eqx.field(static=True)
    by_azimuth: bool = eqx.field(static=True, default=False)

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
        cost = rows * (FIT_ROW_COST + m)
        if best is None or cost < best[0]:
            best = (cost, m)
    return best[1]


def _wrap(x):
    return np.angle(np.exp(1j * x))


def row_keys(data: Measurements, by_azimuth: bool):
    """What the samples of one row share: theta_o (N,), or (theta_o, phi_o - rotation) (N, 2)."""
    theta_o = np.asarray(data.theta_o, dtype=float)
    if not by_azimuth:
        return theta_o
    rotation = 0.0 if data.rotation is None else np.asarray(data.rotation, dtype=float)
    return np.stack([theta_o, _wrap(np.asarray(data.phi_o, dtype=float) - rotation)], axis=-1)


def row_layout(keys, *, row_length=None, rows=None):
    """Rows of samples with equal keys (:func:`row_keys`): (sample index (R, M), mask (R, M))."""
    if keys.ndim == 1:
        uniq, inv = np.unique(keys, return_inverse=True)
    else:
        uniq, inv = np.unique(keys, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
    counts = np.bincount(inv, minlength=uniq.shape[0])
    m = _choose_row_length(counts) if row_length is None else int(row_length)
    index_rows, mask_rows = [], []
    for k in range(uniq.shape[0]):
        members = np.nonzero(inv == k)[0]
        for start in range(0, members.size, m):
            chunk = members[start : start + m]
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


def _geometry(index, wo, wi, rotation, dtype):
    sin_o, cos_o, phi_o = _angles(wo)
    sin_i, cos_i, phi_i = _angles(wi)
    take = lambda x: jnp.asarray(x[index], dtype)  # noqa: E731
    row0 = index[:, 0]
    psi = phi_o[row0] - rotation[row0]
    return RowGeometry(
        jnp.asarray(sin_o[row0], dtype),
        jnp.asarray(cos_o[row0], dtype),
        jnp.asarray(np.cos(psi), dtype),
        jnp.asarray(np.sin(psi), dtype),
        take(sin_o),
        take(cos_o),
        take(sin_i),
        take(cos_i),
        take(phi_i - phi_o),
    )


def fit_problem(
    data: Measurements, *, aperture_deg=0.0, row_length=None, rows=None, cross_section="circle"
) -> FitProblem:
    """Lay out ``data`` for :func:`fit` / :func:`fit_solve` (NumPy; the geometry must be concrete).

    ``aperture_deg``: angular radius of the detector aperture to model
    (:func:`hairjax._quadrature.ring_rule`; 0 = a point detector). ``row_length`` and ``rows``
    force a layout shape (to stack problems for a batch). ``cross_section``: the section the
    fit will use ("circle", "ellipse", "random"); "ellipse" keys the rows by the detector's
    azimuth too (:class:`FitProblem`).
    """
    choice_option("cross_section", cross_section, SECTIONS)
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
    for name in ("phi_i", "phi_o") + (() if data.rotation is None else ("rotation",)):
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
    by_azimuth = cross_section == "ellipse"
    index, mask = row_layout(row_keys(data, by_azimuth), row_length=row_length, rows=rows)
    wi, wo = np.asarray(data.wi, dtype=float), np.asarray(data.wo, dtype=float)
    rotation = np.zeros(ti.shape) if data.rotation is None else np.asarray(data.rotation, dtype=float)
    geometry = _geometry(index, wo, wi, rotation, dtype)
    stencil = None
    if aperture > 0:
        r, psi = ring_rule(math.radians(aperture))
        offs = offset_directions(to, np.asarray(data.phi_o, dtype=float), r, psi)  # (N, 4, 3)
        geoms = [_geometry(index, offs[:, k], wi, rotation, dtype) for k in range(4)]
        stencil = jax.tree.map(lambda *xs: jnp.stack(xs), *geoms)
    sigma = default_sigma(value_np) if data.sigma is None else np.asarray(data.sigma, dtype=float)
    weight = np.where(mask[..., None], 1.0 / sigma[index], 0.0)
    # Position of each original sample in the layout (its first, unmasked, occurrence).
    flat_pos = np.full(ti.shape[0], -1)
    flat_index, flat_mask = index.reshape(-1), mask.reshape(-1)
    flat_pos[flat_index[flat_mask]] = np.nonzero(flat_mask)[0]
    return FitProblem(
        geometry,
        jnp.asarray(value_np[index], dtype),
        jnp.asarray(weight, dtype),
        jnp.asarray(flat_pos),
        stencil,
        tuple(data.channels),
        data.sigma is not None,
        by_azimuth,
    )


def stack_problems(problems):
    """Stack FitProblems of identical layout along a leading fiber axis (for vmap)."""
    first = problems[0]
    for k, p in enumerate(problems[1:], 1):
        if (
            p.value.shape != first.value.shape
            or p.channels != first.channels
            or p.sigma_given != first.sigma_given
            or p.by_azimuth != first.by_azimuth
        ):
            raise ValueError(
                f"problems[{k}] has layout {p.value.shape}, channels {p.channels}; "
                f"problems[0] {first.value.shape}, {first.channels}"
            )
    return jax.tree.map(lambda *xs: jnp.stack(xs), *problems)


def _slice_geometry(g, cols=None, rows=None, lead=0):
    """A RowGeometry restricted to some columns (samples within rows) or rows; ``lead`` leading axes."""
    pre = (slice(None),) * lead
    per_row = lambda x: x[pre + (rows,)] if rows is not None else x  # noqa: E731
    every = slice(None)

    def per_sample(x):
        return x[pre + ((rows if rows is not None else every), (cols if cols is not None else every))]  # noqa: E731

    return RowGeometry(
        *(per_row(x) for x in (g.sin_o_row, g.cos_o_row, g.cos_psi_row, g.sin_psi_row)),
        *(per_sample(x) for x in (g.sin_o, g.cos_o, g.sin_i, g.cos_i, g.phi)),
    )


def subsample(problem: FitProblem, max_samples):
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
    return FitProblem(
        _slice_geometry(problem.geometry, cols, rows),
        problem.value[sl],
        problem.weight[sl],
        problem.index,
        stencil,
        problem.channels,
        problem.sigma_given,
        problem.by_azimuth,
    )
