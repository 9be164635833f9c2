"""The fit's model: the far-field kernel on the row layout, with a structured Jacobian.

The model of a reading is ``scale * bcsdf_far(params, wo, wi)[channel]``, evaluated by the
far-field kernel (:mod:`hairjax._farfield`) with the path quantities computed once per row
(:class:`hairjax._fit._layout.RowGeometry`) and the detector convolution per sample. The
values equal ``bcsdf_far`` to rounding (tests/test_fit.py).

The Jacobian is assembled from five unbatched JVPs (eta, sigma_a - diagonal in channels -,
beta_m, beta_n, alpha) through a ``jax.custom_jvp`` (:func:`far_field_rows`), so that
forward-mode materialisation does not repeat the expensive parts once per parameter.
"""

import functools

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

from .._azimuthal import azimuthal_scale, detector_around_exit
from .._bcsdf import lobe_sum
from .._farfield import circle_paths, contract, convolve
from .._longitudinal import longitudinal_terms
from ._layout import RowGeometry


def _paths(eta, sigma_a, g: RowGeometry, *, order, p_max):
    return circle_paths(eta, sigma_a, g.sin_o_row, g.cos_o_row, p_max=p_max, order=order)


def azimuthal_rows(eta, sigma_a, beta_n, g: RowGeometry, *, order, p_max, detector):
    """[(1/2) int A_p(h) D(phi - Phi(p, h)) dh] per lobe, (R, M, C), plus the residual (R, 1, C)."""
    paths = _paths(eta, sigma_a, g, order=order, p_max=p_max)
    return convolve(paths, g.phi, azimuthal_scale(beta_n), detector=detector)


def longitudinal_rows(beta_m, alpha, g: RowGeometry, *, p_max, longitudinal):
    """[M_p] per sample, (R, M), the residual lobe's last."""
    return longitudinal_terms(beta_m, alpha, g.sin_o, g.cos_o, g.sin_i, g.cos_i, p_max=p_max, longitudinal=longitudinal)


def _far_field_rows_plain(eta, sigma_a, beta_m, beta_n, alpha, g, order, p_max, longitudinal, detector):
    an = azimuthal_rows(eta, sigma_a, beta_n, g, order=order, p_max=p_max, detector=detector)
    m = longitudinal_rows(beta_m, alpha, g, p_max=p_max, longitudinal=longitudinal)
    return lobe_sum(m, an, True)


@functools.partial(jax.custom_jvp, nondiff_argnums=(6, 7, 8, 9))
def far_field_rows(eta, sigma_a, beta_m, beta_n, alpha, g, order, p_max, longitudinal, detector):
    """``bcsdf_far`` on a :class:`RowGeometry` layout, (R, M, C), with a structured Jacobian."""
    return _far_field_rows_plain(eta, sigma_a, beta_m, beta_n, alpha, g, order, p_max, longitudinal, detector)


def _is_zero(t):
    return all(isinstance(x, SymbolicZero) for x in jax.tree.leaves(t, is_leaf=lambda x: isinstance(x, SymbolicZero)))


def _far_field_rows_jvp(order, p_max, longitudinal, detector, primals, tangents):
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
    rows = functools.partial(_paths, g=g, order=order, p_max=p_max)
    paths, paths_e = jax.jvp(lambda e: rows(e, sigma_a), (eta,), (jnp.ones_like(eta),))
    _, paths_s = jax.jvp(lambda sg: rows(eta, sg), (sigma_a,), (jnp.ones_like(sigma_a),))
    s, s_b = jax.jvp(azimuthal_scale, (beta_n,), (jnp.ones_like(beta_n),))
    lo = functools.partial(longitudinal_rows, g=g, p_max=p_max, longitudinal=longitudinal)
    m = lo(beta_m, alpha)
    # Longitudinal tangents (cheap, per sample): one JVP batched over (beta_m, alpha).
    one, zero = jnp.ones_like(beta_m), jnp.zeros_like(beta_m)
    m_t = jax.vmap(lambda tb, ta: jax.jvp(lo, (beta_m, alpha), (tb, ta))[1])(jnp.stack([one, zero]), jnp.stack([zero, one]))
    an, an_e, an_s, an_b = [], [], [], []
    x = g.phi[:, :, None]
    c = sigma_a.shape[-1]
    lobes = zip(paths.attenuation, paths.exit_azimuth, paths_e.attenuation, paths_e.exit_azimuth, paths_s.attenuation)
    for a_p, phi_p, a_e_p, phi_e_p, a_s_p in lobes:
        q = phi_p[:, None, :]
        shape = x.shape[:2] + q.shape[-1:]
        d, d_e = jax.jvp(lambda qq: detector_around_exit(x, qq, s, detector), (jnp.broadcast_to(q, shape),),
                         (jnp.broadcast_to(phi_e_p[:, None, :], shape),))
        _, d_b = jax.jvp(lambda ss: detector_around_exit(x, q, ss, detector), (s,), (s_b,))
        # Three contractions over the nodes: D against [A, dA/deta, dA/dsigma] (one, with the
        # channels side by side), dD/deta and dD/dbeta_n against A (docs/performance.md,
        # Performance invariants: "fit Jacobian contractions").
        n1 = contract(d, jnp.concatenate([a_p, a_e_p, a_s_p], axis=-1))
        an.append(n1[..., :c])
        an_e.append(contract(d_e, a_p) + n1[..., c:2 * c])
        an_s.append(n1[..., 2 * c:])
        an_b.append(contract(d_b, a_p))
    an.append(paths.residual[:, None, :])
    an_e.append(paths_e.residual[:, None, :])
    an_s.append(paths_s.residual[:, None, :])
    an_b.append(jnp.zeros_like(paths.residual)[:, None, :])
    y = lobe_sum(m, an, True)
    dy = jnp.zeros_like(y)
    for t, piece in ((d_eta, an_e), (d_sigma, an_s), (d_bn, an_b)):
        if not isinstance(t, SymbolicZero):
            dy = dy + lobe_sum(m, piece, True) * t
    for k, t in enumerate((d_bm, d_alpha)):
        if not isinstance(t, SymbolicZero):
            dy = dy + lobe_sum([mt[k] for mt in m_t], an, True) * t
    if not _is_zero(d_g):
        d_g = jax.tree.map(lambda t, x: jnp.zeros_like(x) if isinstance(t, SymbolicZero) else t, d_g, g,
                           is_leaf=lambda x: isinstance(x, SymbolicZero))
        plain = functools.partial(_far_field_rows_plain, eta, sigma_a, beta_m, beta_n, alpha, order=order, p_max=p_max,
                                  longitudinal=longitudinal, detector=detector)
        _, j = jax.jvp(plain, (g,), (d_g,))
        dy = dy + j
    return y, dy


far_field_rows.defjvp(_far_field_rows_jvp, symbolic_zeros=True)
