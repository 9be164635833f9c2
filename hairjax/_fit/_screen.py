"""Initial guesses for the fit: a coarse grid, screened on a subsample (docs/fitting.md).

optimistix reports success in a wrong local minimum too, so the fit starts from the best
``starts`` points of a coarse grid over (eta, beta_m, beta_n, alpha) and per-channel levels
of sigma_a, evaluated on a subsample with the scale solved linearly. An elliptical section
adds its shape to the grid (:func:`shape_grid`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

from ._layout import FitProblem, subsample
from ._model import azimuthal_rows, longitudinal_rows
from ._parameters import MELANIN, ParameterVector
from ._solve import best_scale, robust

GRID = {
    "eta": (1.35, 1.55, 1.8),
    "beta_m": (0.1, 0.2, 0.35, 0.6),
    "beta_n": (0.15, 0.3, 0.6),
    "alpha": (math.radians(-3.0), 0.0, math.radians(3.0)),
}
_SIGMA_LEVELS = (0.05, 0.15, 0.4, 1.0, 2.5, 6.0)
_MELANIN_LEVELS = (0.1, 0.3, 0.8, 1.5, 3.0, 8.0)
_PHEO_LEVELS = (0.0, 0.3)
# The shape's grid: aspects b / a and rotations of the equal-area ellipse. With both free the
# aspects below 1 and the rotations over the period pi cover every ellipse once (the aspect k
# at rotation rho is the aspect 1 / k at rho + pi / 2), and the circle is one more point. The
# lobes move with the rotation by about their own width, and so does the basin of the
# minimum: the rotations are 10 degrees apart (docs/fitting.md §3).
SHAPE_GRID = {
    "aspect": (0.6, 0.8),
    "rotation": tuple(math.radians(r) for r in range(0, 180, 10)),
    # A fixed rotation: the major axis along it or across it.
    "aspect_at_fixed_rotation": (0.6, 0.8, 1.0, 1.25, 1.0 / 0.6),
    # The random orientation: k and 1 / k are the same fiber.
    "aspect_random": (0.6, 0.8, 1.0),
}


@eqx.filter_jit
def screen_grid(problem, grid_eb, grid_ma, sigma_cands, opts, scale_fixed, per_channel):
    """Chi^2 of every grid point, with the absorption chosen among candidates and the scale solved.

    grid_eb: (E, 2 + n) (eta, beta_n and the n shape entries of ``opts.section``: aspect,
    rotation); grid_ma: (K, 2) (beta_m, alpha); sigma_cands: (S, C)
    candidate sigma_a vectors. With ``per_channel`` each channel picks its own candidate (the
    channels are independent but for the shared scale); otherwise whole vectors are compared.
    Returns cost (E, K), chosen sigma_a (E, K, C), scale (E, K), candidate index (E, K, C).
    """
    g = problem.geometry
    w2, v = problem.weight**2, problem.value
    n_s, c = sigma_cands.shape
    flat = sigma_cands.reshape(-1)

    n_shape = grid_eb.shape[-1] - 2

    def an_for(eb):
        terms = azimuthal_rows(
            eb[0],
            flat,
            eb[1],
            g,
            order=opts.order,
            p_max=opts.p_max,
            detector=opts.detector,
            shape=tuple(eb[2 + j] for j in range(n_shape)),
            section=opts.section,
        )
        return [t.reshape(t.shape[:-1] + (n_s, c)) for t in terms]

    def m_for(ma):
        return longitudinal_rows(ma[0], ma[1], g, p_max=opts.p_max, longitudinal=opts.longitudinal)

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
    scale = (
        best_scale(model_sel, v, w2)
        if scale_fixed is None
        else jnp.broadcast_to(scale_fixed, model_sel.shape[:2])
    )
    r = (scale[..., None, None, None] * model_sel - v) * problem.weight
    cost = jnp.sum(robust(r, opts.loss, opts.loss_scale) ** 2, axis=(-3, -2, -1))
    return cost, chosen, scale, best


def shape_grid(spec: ParameterVector, ph, dtype):
    """The shape entries of the grid, (S, n) (aspect, rotation) for an ellipse, (S, 1) aspect for
    the random orientation, None for the circle; fixed entries keep their start values."""
    if spec.section == "circle":
        return None
    free_k, free_r = "aspect" in spec.free, "rotation" in spec.free
    if spec.section == "random":
        k = jnp.asarray(SHAPE_GRID["aspect_random"], dtype) if free_k else ph["aspect"][None]
        return k[:, None]
    k0, r0 = ph["aspect"], ph["rotation"]
    if free_k and free_r:
        pairs = [(1.0, r0)] + [(k, r) for k in SHAPE_GRID["aspect"] for r in SHAPE_GRID["rotation"]]
    elif free_k:
        pairs = [(k, r0) for k in SHAPE_GRID["aspect_at_fixed_rotation"]]
    elif free_r:
        pairs = [(k0, r) for r in SHAPE_GRID["rotation"]]
    else:
        pairs = [(k0, r0)]
    return jnp.stack([jnp.stack([jnp.asarray(k, dtype), jnp.asarray(r, dtype)]) for k, r in pairs])


def _screen_candidates(spec: ParameterVector, z_start, dtype):
    """Grids (inside JAX) for the screening: (E, 2 + n) eta/beta_n/shape, (K, 2) beta_m/alpha, sigma candidates."""
    ph = spec.to_physical(z_start)
    grid = lambda name: jnp.asarray(GRID[name], dtype) if name in spec.free else ph[name][None]  # noqa: E731
    eta, bn, bm, al = grid("eta"), grid("beta_n"), grid("beta_m"), grid("alpha")
    eb = jnp.stack(jnp.meshgrid(eta, bn, indexing="ij"), -1).reshape(-1, 2)
    shapes = shape_grid(spec, ph, dtype)
    if shapes is not None:
        n_eb, n_s = eb.shape[0], shapes.shape[0]
        eb = jnp.concatenate([jnp.repeat(eb, n_s, axis=0), jnp.tile(shapes, (n_eb, 1))], axis=-1)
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


def screened_starts(
    problem: FitProblem, z_start, spec: ParameterVector, screen_opts, *, n_screen, screen_samples
):
    """The ``n_screen`` best grid points as full z vectors (n, size), and their screening costs (n,).

    The grid (:data:`GRID`, per-channel levels of sigma_a or melanin) is evaluated on a
    subsample with the cheaper ``screen_opts``, the absorption chosen among the levels and the
    scale solved linearly (:func:`screen_grid`); fixed parameters keep their start values.
    """
    g = spec.groups
    dtype = problem.value.dtype
    sub = subsample(problem, screen_samples)
    eb, ma, cands, per_channel, pairs = _screen_candidates(spec, z_start, dtype)
    scale_fixed = None if "scale" in spec.free else spec.to_physical(z_start)["scale"]
    cost, chosen, scale, best = screen_grid(sub, eb, ma, cands, screen_opts, scale_fixed, per_channel)
    flat = jnp.where(jnp.isfinite(cost), cost, jnp.inf).reshape(-1)
    n = min(n_screen, flat.shape[0])
    top = jnp.argsort(flat)[:n]
    e_idx, k_idx = top // ma.shape[0], top % ma.shape[0]
    z = jnp.broadcast_to(z_start, (n, spec.size))
    logit = lambda b: jnp.log(b) - jnp.log1p(-b)  # noqa: E731
    upd = {
        "eta": jnp.log(eb[e_idx, 0] - 1.0),
        "beta_n": logit(eb[e_idx, 1]),
        "beta_m": logit(ma[k_idx, 0]),
        "alpha": ma[k_idx, 1],
        "scale": jnp.log(scale.reshape(-1)[top]),
    }
    if spec.section != "circle":
        upd["aspect"] = jnp.log(eb[e_idx, 2])
    if spec.section == "ellipse":
        upd["rotation"] = eb[e_idx, 3]
    for name, val in upd.items():
        if name in spec.free:
            z = z.at[:, g[name][0]].set(val)
    if spec.absorption == "melanin":
        pick = pairs[best.reshape(-1, spec.num_channels)[top, 0]]
        for j, name in enumerate(MELANIN):
            if name in spec.free:
                z = z.at[:, g[name][0]].set(jnp.log(jnp.maximum(pick[:, j], 1e-6)))
    elif "sigma_a" in spec.free:
        sig = chosen.reshape(-1, spec.num_channels)[top]
        z = z.at[:, g["sigma_a"][0] : g["sigma_a"][-1] + 1].set(jnp.log(sig))
    return z, flat[top]
