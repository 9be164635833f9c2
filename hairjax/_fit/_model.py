"""The fit's model: the far-field kernel on the row layout, with a structured Jacobian.

The model of a reading is ``scale * bcsdf_far(params, wo, wi)[channel]``, evaluated by the
far-field kernel (:mod:`hairjax._farfield`) with the path quantities computed once per row
(:class:`hairjax._fit._layout.RowGeometry`) and the detector convolution per sample. The
values equal ``bcsdf_far`` to rounding (tests/test_fit.py).

An elliptical section (the equal-area ellipse of aspect k, docs/fitting.md §3) replaces the
circle's path quantities by the exactly traced ones (:func:`hairjax._farfield.traced_paths`)
on rows that share the detector's azimuth relative to the section as well
(:mod:`hairjax._fit._layout`); the rest of the kernel is the same.

The Jacobian is assembled from unbatched JVPs (eta, sigma_a - diagonal in channels -,
beta_m, beta_n, alpha, and the aspect and rotation of an ellipse) through a
``jax.custom_jvp`` (:func:`far_field_rows`), so that forward-mode materialisation does not
repeat the expensive parts once per parameter.
"""

import functools

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

from .._azimuthal import azimuthal_scale, detector_around_exit
from .._bcsdf import lobe_sum
from .._cross_section import ORIENTATIONS, Ellipse, local_direction, orientations
from .._farfield import NodePaths, circle_paths, contract, convolve, gauss, traced_paths
from .._longitudinal import longitudinal_terms
from ._layout import RowGeometry


def _merge_orientations(paths: NodePaths, weight):
    """The random orientation's node paths (leading axis J of orientations, weights (J, ...))
    as one set of J K nodes per row: the far field is linear in the weighted attenuations."""

    def nodes(x):  # (J, R, K, ...) -> (R, J K, ...)
        x = jnp.moveaxis(x, 0, 1)
        return x.reshape(x.shape[:1] + (-1,) + x.shape[3:])

    attenuation = [nodes(a * weight[..., None, None]) for a in paths.attenuation]
    exit_azimuth = [nodes(jnp.broadcast_to(q, paths.attenuation[0].shape[:-1])) for q in paths.exit_azimuth]
    return NodePaths(attenuation, exit_azimuth, jnp.sum(paths.residual * weight[..., None], axis=0))


def _paths(eta, sigma_a, shape, g: RowGeometry, *, order, p_max, section, orientations_=ORIENTATIONS):
    """Path quantities on the h nodes of each row (:class:`hairjax._farfield.NodePaths`).

    ``section`` "circle": from theta_o (``shape`` = ()); "ellipse": the equal-area ellipse of
    aspect k, ``shape`` = (k, mounting rotation), seen from the row's detector azimuth less
    its rig rotation; "random": ``shape`` = (k,), the width-weighted mixture over the
    orientations of :mod:`hairjax._cross_section` (``orientations_`` of them), placed relative
    to the detector's azimuth.
    """
    if section == "circle":
        return circle_paths(eta, sigma_a, g.sin_o_row, g.cos_o_row, p_max=p_max, rule=gauss(order))
    a, b = jax.lax.rsqrt(shape[0]), jnp.sqrt(shape[0])
    if section == "ellipse":
        w = local_direction(g.cos_psi_row, g.sin_psi_row, shape[1])
        return traced_paths(eta, sigma_a, g.cos_o_row, w, a, b, p_max=p_max, rule=gauss(order))
    section_ = Ellipse(a, b, None, orientations=orientations_)
    w, e, weight = orientations(section_, jnp.ones_like(g.cos_o_row), jnp.zeros_like(g.cos_o_row))
    paths = traced_paths(eta, sigma_a, g.cos_o_row, w, e.a, e.b, p_max=p_max, rule=gauss(order))
    return _merge_orientations(paths, weight)


def azimuthal_rows(
    eta,
    sigma_a,
    beta_n,
    g: RowGeometry,
    *,
    order,
    p_max,
    detector,
    shape=(),
    section="circle",
    orientations_=ORIENTATIONS,
):
    """[(1/2) int A_p(h) D(phi - Phi(p, h)) dh] per lobe, (R, M, C), plus the residual (R, 1, C)."""
    paths = _paths(
        eta, sigma_a, shape, g, order=order, p_max=p_max, section=section, orientations_=orientations_
    )
    return convolve(paths, g.phi, azimuthal_scale(beta_n), detector=detector, rule=gauss(order))


def longitudinal_rows(beta_m, alpha, g: RowGeometry, *, p_max, longitudinal):
    """[M_p] per sample, (R, M), the residual lobe's last."""
    return longitudinal_terms(
        beta_m, alpha, g.sin_o, g.cos_o, g.sin_i, g.cos_i, p_max=p_max, longitudinal=longitudinal
    )


def _far_field_rows_plain(
    eta,
    sigma_a,
    beta_m,
    beta_n,
    alpha,
    g,
    order,
    p_max,
    longitudinal,
    detector,
    shape=(),
    section="circle",
    orientations_=ORIENTATIONS,
):
    an = azimuthal_rows(
        eta,
        sigma_a,
        beta_n,
        g,
        order=order,
        p_max=p_max,
        detector=detector,
        shape=shape,
        section=section,
        orientations_=orientations_,
    )
    m = longitudinal_rows(beta_m, alpha, g, p_max=p_max, longitudinal=longitudinal)
    return lobe_sum(m, an, True)


def far_field_rows(
    eta,
    sigma_a,
    beta_m,
    beta_n,
    alpha,
    g,
    order,
    p_max,
    longitudinal,
    detector,
    shape=(),
    section="circle",
    orientations_=ORIENTATIONS,
):
    """``bcsdf_far`` on a :class:`RowGeometry` layout, (R, M, C), with a structured Jacobian.

    ``shape``, ``section`` and ``orientations_`` as :func:`_paths` (default: the circle).
    """
    return _far_field_rows(
        eta,
        sigma_a,
        beta_m,
        beta_n,
        alpha,
        tuple(shape),
        g,
        order,
        p_max,
        longitudinal,
        detector,
        section,
        orientations_,
    )


@functools.partial(jax.custom_jvp, nondiff_argnums=(7, 8, 9, 10, 11, 12))
def _far_field_rows(
    eta,
    sigma_a,
    beta_m,
    beta_n,
    alpha,
    shape,
    g,
    order,
    p_max,
    longitudinal,
    detector,
    section,
    orientations_,
):
    return _far_field_rows_plain(
        eta,
        sigma_a,
        beta_m,
        beta_n,
        alpha,
        g,
        order,
        p_max,
        longitudinal,
        detector,
        shape,
        section,
        orientations_,
    )


def _is_zero(t):
    return all(
        isinstance(x, SymbolicZero) for x in jax.tree.leaves(t, is_leaf=lambda x: isinstance(x, SymbolicZero))
    )


def _far_field_rows_jvp(order, p_max, longitudinal, detector, section, orientations_, primals, tangents):
    """The JVP assembled from its pieces, each computed once (and independent of the tangents).

    N_p = sum_j D(phi - Phi_pj; s) A_pj. eta and the section's shape (aspect, rotation) move
    Phi (hence D) and A; sigma_a moves A only, and output channel c depends on sigma_a[c] only
    (an all-ones tangent gives the diagonal); beta_n moves s (hence D); beta_m and alpha move
    the per-sample longitudinal lobes M_p. The per-row pieces (A, Phi and their derivatives)
    are cheap; the per-sample-per-node ones are D and its derivatives. Under ``vmap`` over
    tangents (forward-mode Jacobians) every piece is unbatched and only the final contraction
    is batched.
    """
    eta, sigma_a, beta_m, beta_n, alpha, shape, g = primals
    d_eta, d_sigma, d_bm, d_bn, d_alpha, d_shape, d_g = tangents
    rows = functools.partial(
        _paths, g=g, order=order, p_max=p_max, section=section, orientations_=orientations_
    )
    paths, paths_e = jax.jvp(lambda e: rows(e, sigma_a, shape), (eta,), (jnp.ones_like(eta),))
    _, paths_s = jax.jvp(lambda sg: rows(eta, sg, shape), (sigma_a,), (jnp.ones_like(sigma_a),))

    def along_shape(j):
        moved = lambda x: rows(eta, sigma_a, shape[:j] + (x,) + shape[j + 1 :])  # noqa: E731
        return jax.jvp(moved, (shape[j],), (jnp.ones_like(shape[j]),))[1]

    paths_k = [along_shape(j) for j in range(len(shape))]
    s, s_b = jax.jvp(azimuthal_scale, (beta_n,), (jnp.ones_like(beta_n),))
    lo = functools.partial(longitudinal_rows, g=g, p_max=p_max, longitudinal=longitudinal)
    m = lo(beta_m, alpha)
    # Longitudinal tangents (cheap, per sample): one JVP batched over (beta_m, alpha).
    one, zero = jnp.ones_like(beta_m), jnp.zeros_like(beta_m)
    m_t = jax.vmap(lambda tb, ta: jax.jvp(lo, (beta_m, alpha), (tb, ta))[1])(
        jnp.stack([one, zero]), jnp.stack([zero, one])
    )
    an, an_e, an_s, an_b = [], [], [], []
    an_k = [[] for _ in shape]
    x = g.phi[:, :, None]
    c = sigma_a.shape[-1]
    lobes = zip(
        paths.attenuation, paths.exit_azimuth, paths_e.attenuation, paths_e.exit_azimuth, paths_s.attenuation
    )
    for p, (a_p, phi_p, a_e_p, phi_e_p, a_s_p) in enumerate(lobes):
        q = phi_p[:, None, :]
        shape_q = x.shape[:2] + q.shape[-1:]

        def d_along(phi_t, q=q, shape_q=shape_q):
            return jax.jvp(
                lambda qq: detector_around_exit(x, qq, s, detector),
                (jnp.broadcast_to(q, shape_q),),
                (jnp.broadcast_to(phi_t[:, None, :], shape_q),),
            )

        d, d_e = d_along(phi_e_p)
        _, d_b = jax.jvp(lambda ss: detector_around_exit(x, q, ss, detector), (s,), (s_b,))
        # Three contractions over the nodes: D against [A, dA/deta, (dA/dshape,) dA/dsigma]
        # (one, with the channels side by side), dD/deta (dD/dshape) and dD/dbeta_n against A
        # (docs/performance.md, Performance invariants: "fit Jacobian contractions").
        a_k = [t.attenuation[p] for t in paths_k]
        n1 = contract(d, jnp.concatenate([a_p, a_e_p, *a_k, a_s_p], axis=-1))
        an.append(n1[..., :c])
        an_e.append(contract(d_e, a_p) + n1[..., c : 2 * c])
        for j, t in enumerate(paths_k):
            an_k[j].append(contract(d_along(t.exit_azimuth[p])[1], a_p) + n1[..., (2 + j) * c : (3 + j) * c])
        an_s.append(n1[..., (2 + len(shape)) * c :])
        an_b.append(contract(d_b, a_p))
    an.append(paths.residual[:, None, :])
    an_e.append(paths_e.residual[:, None, :])
    for j, t in enumerate(paths_k):
        an_k[j].append(t.residual[:, None, :])
    an_s.append(paths_s.residual[:, None, :])
    an_b.append(jnp.zeros_like(paths.residual)[:, None, :])
    y = lobe_sum(m, an, True)
    dy = jnp.zeros_like(y)
    for t, piece in ((d_eta, an_e), (d_sigma, an_s), (d_bn, an_b), *zip(d_shape, an_k)):
        if not isinstance(t, SymbolicZero):
            dy = dy + lobe_sum(m, piece, True) * t
    for k, t in enumerate((d_bm, d_alpha)):
        if not isinstance(t, SymbolicZero):
            dy = dy + lobe_sum([mt[k] for mt in m_t], an, True) * t
    if not _is_zero(d_g):
        d_g = jax.tree.map(
            lambda t, x: jnp.zeros_like(x) if isinstance(t, SymbolicZero) else t,
            d_g,
            g,
            is_leaf=lambda x: isinstance(x, SymbolicZero),
        )
        plain = functools.partial(
            _far_field_rows_plain,
            eta,
            sigma_a,
            beta_m,
            beta_n,
            alpha,
            order=order,
            p_max=p_max,
            longitudinal=longitudinal,
            detector=detector,
            shape=shape,
            section=section,
            orientations_=orientations_,
        )
        _, j = jax.jvp(plain, (g,), (d_g,))
        dy = dy + j
    return y, dy


_far_field_rows.defjvp(_far_field_rows_jvp, symbolic_zeros=True)
