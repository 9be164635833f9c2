"""The parameter adjoint of the near-field BCSDF in closed form (docs/performance.md, the closed-form adjoint).

For a cotangent g (..., C) on S = :func:`hairjax.bcsdf` (exact longitudinal lobe, logistic
detector), :func:`value_and_param_vjp` returns S and the gradient of sum(g S) with respect
to every :class:`HairParams` field in one pass. Written out with the chain rule on the
factorisation of the bracket (docs/theory.md §8),

    S_c = sum_p W_p A_p(F, 1 - F, T_c, 1 - T_c),   W_p = M_p(v_p, theta_o^(p)) N_p(phi - Phi_p, s),
    T_c = exp(-sigma_c l),

each parameter enters through few per-sample quantities: beta_m through v (every M_p),
alpha through the tilted theta_o^(p) (M_0..M_2), beta_n through s (every N_p), sigma_c
through T_c, and eta through F, 1 - F, l and gamma_t (Phi_p = 2 p gamma_t - 2 gamma_i + p pi).
The eta-derivatives of those four come from one forward-mode pass through Snell's law and
Fresnel (``jax.jvp``); every other partial is a closed form from the kernel that owns it
(:func:`hairjax._longitudinal._log_mp_exact_parts`, :func:`hairjax._azimuthal.trimmed_logistic_log_partials`,
:func:`hairjax._attenuation.attenuation_partials`). The value terms are those kernels' own.

Why: reverse-mode autodiff of the kernel keeps every multiply-used intermediate of the
backward pass as a per-sample array; this form keeps far fewer (docs/performance.md,
Performance invariants: "closed-form adjoint"). It is checked against autodiff of the plain
kernel in tests/test_bcsdf.py.
"""

import jax
import jax.numpy as jnp

from ._attenuation import absorb, attenuation_partials, path_geometry, refraction_angle, residual_partials
from ._azimuthal import (
    azimuthal_scale,
    incidence_rotation,
    lobe_offset,
    trimmed_logistic_log_partials,
    weighted_trimmed_logistic,
)
from ._longitudinal import (
    _log_mp_exact_parts,
    lobe_variance_factor,
    longitudinal_variance,
    tilted_with_derivative,
)
from ._params import HairParams, unchecked
from ._projection import project
from ._safe import PI


def _with_derivative(fn, x):
    """(fn(x), fn'(x)) for an elementwise fn, by one forward-mode pass."""
    return jax.jvp(fn, (x,), (jnp.ones_like(x),))


def _sum_to(x, shape):
    """Sum ``x`` over the axes that broadcasting added to an argument of ``shape`` (its cotangent)."""
    lead = x.ndim - len(shape)
    x = jnp.sum(x, axis=tuple(range(lead))) if lead > 0 else x
    axes = tuple(i for i, n in enumerate(shape) if n == 1 and x.shape[i] != 1)
    return jnp.sum(x, axis=axes, keepdims=True) if axes else x


def value_and_param_vjp(
    params: HairParams, sin_o, cos_o, sin_i, cos_i, phi, h, g, *, p_max: int, residual: bool
):
    """S (..., C) and d/dparams sum(g S) as a :class:`HairParams`, for unvalidated angles.

    Inputs as the near-field kernel of :func:`hairjax.bcsdf` takes them (sines and cosines of
    both inclinations, phi = phi_i - phi_o as an Azimuth e^{i phi}, the offset h) and a cotangent g that broadcasts
    against S. Exact longitudinal lobe, logistic detector.
    """
    eta, sigma_a, alpha = params.eta, params.sigma_a, params.alpha

    # eta: F, 1 - F, the chord length l and gamma_t, with their derivatives (one forward pass).
    def geometry(e):
        return path_geometry(h, sin_o, cos_o, e), refraction_angle(h, sin_o, cos_o, e)

    (geo, gamma_t), (d_geo, d_gamma_t) = _with_derivative(geometry, eta)

    # Longitudinal lobes M_p, their beta_m- and alpha-derivatives as d log M (from the kernel's parts).
    v0, d_v0 = _with_derivative(longitudinal_variance, params.beta_m)
    m, dlog_m_beta_m, dlog_m_alpha = [], [], []
    for p in range(p_max + 1):
        factor = lobe_variance_factor(p)
        v = v0 * factor
        if p < p_max:
            sin_t, cos_t, d_sin_t, d_cos_t = tilted_with_derivative(p, sin_o, cos_o, alpha)
        else:  # the residual lobe is not tilted
            sin_t, cos_t, d_sin_t, d_cos_t = sin_o, cos_o, None, None
        log_m, d_v, d_cos = _log_mp_exact_parts(v, sin_i, cos_i, sin_t, cos_t)
        m.append(jnp.exp(log_m))
        dlog_m_beta_m.append(d_v * (factor * d_v0))
        # d log M = d_cos (cos_i dcos_t) - (sin_i dsin_t) / v (the JVP of log_mp_exact).
        dlog_m_alpha.append(None if d_sin_t is None else d_cos * cos_i * d_cos_t - sin_i * d_sin_t / v)

    # Lobe weights W_p = M_p N_p, formed as the forward forms them (one array each, which the
    # custom_vjp gradient shares with the forward's values), and the log-derivatives of N_p in
    # s and in its argument x_p = phi - Phi_p (from the kernel's own complex products; phi is an
    # Azimuth, e^{i phi}); x_p's eta-derivative is -2 p d gamma_t / d eta (below). Every partial
    # of W_p is W_p times a log-derivative, so N_p itself is never needed.
    s, d_s = _with_derivative(azimuthal_scale, params.beta_n)
    ray = project(h, sin_o, cos_o, eta)
    w, dlog_n_s, dlog_n_x = [], [], []
    rotation = incidence_rotation(phi, h, ray.cos_gamma_i)
    for p in range(p_max):
        x = lobe_offset(p, rotation, ray.sin_gamma_t, ray.cos_gamma_t)
        w.append(weighted_trimmed_logistic(m[p], x, s))
        d_log_x, d_log_s = trimmed_logistic_log_partials(x, s)
        dlog_n_s.append(d_log_s * d_s)
        dlog_n_x.append(d_log_x)

    # Channel stage, one channel at a time on per-sample arrays: S_c = sum_p W_p A_p(T_c), and
    # the channel sums of g_c dS_c / d(F, 1 - F, x = sigma_c l) that the chain rule needs
    # (per channel rather than on (..., C) arrays: docs/performance.md, Performance
    # invariants: "adjoint channel stage").
    w = w + ([m[p_max] * (1.0 / (2.0 * PI))] if residual else [])
    channels = jnp.shape(sigma_a)[-1]
    shape = jnp.broadcast_shapes(jnp.shape(w[0]), jnp.shape(sigma_a)[:-1])
    g = jnp.broadcast_to(g, shape + (channels,))
    values, c_sigma = [], []
    g_w = [0.0] * len(w)  # sum_c g_c A_p,c: the cotangent of W_p
    g_f = g_one_minus_f = g_length = 0.0  # sum_c g_c dS_c/dF, dS_c/d(1 - F), dS_c/dl
    for c in range(channels):
        sigma_c, g_c = sigma_a[..., c], g[..., c]
        pf = absorb(geo, sigma_c)
        parts = [attenuation_partials(p, pf) for p in range(p_max)] + (
            [residual_partials(p_max, pf)] if residual else []
        )
        values.append(sum(w_p * a.value for w_p, a in zip(w, parts)))
        g_w = [acc + g_c * a.value for acc, a in zip(g_w, parts)]
        g_f = g_f + g_c * sum(w_p * a.d_f for w_p, a in zip(w, parts))
        g_one_minus_f = g_one_minus_f + g_c * sum(w_p * a.d_one_minus_f for w_p, a in zip(w, parts))
        ds_x = pf.t * sum(
            w_p * (a.d_one_minus_t - a.d_t) for w_p, a in zip(w, parts)
        )  # dT/dx = -T, d(1-T)/dx = T
        g_length = g_length + g_c * sigma_c * ds_x
        c_sigma.append(g_c * geo.length * ds_x)
    value = jnp.stack(values, -1)

    # Chain each per-sample partial to its parameter.
    c_eta = g_f * d_geo.f + g_one_minus_f * d_geo.one_minus_f + g_length * d_geo.length
    for p in range(1, p_max):  # dPhi_p / d eta = 2 p d gamma_t; N_p depends on phi - Phi_p
        c_eta = c_eta - g_w[p] * w[p] * dlog_n_x[p] * (2.0 * p) * d_gamma_t
    # dW_p = W_p (d log M_p + d log N_p); the residual's W is M / (2 pi).
    c_beta_m = sum(g_w[p] * w[p] * dlog_m_beta_m[p] for p in range(len(w)))
    c_alpha = sum(g_w[p] * w[p] * dlog_m_alpha[p] for p in range(p_max) if dlog_m_alpha[p] is not None)
    c_beta_n = sum(g_w[p] * w[p] * dlog_n_s[p] for p in range(p_max))

    scalars = (params.eta, params.beta_m, params.beta_n, params.alpha)
    contributions = [jnp.broadcast_to(c, shape) for c in (c_eta, c_beta_m, c_beta_n, c_alpha)]
    c_sigma = [jnp.broadcast_to(c, shape) for c in c_sigma]
    if all(jnp.ndim(x) == 0 for x in scalars) and jnp.ndim(sigma_a) == 1:
        # One reduction for every parameter, so that the shared per-sample terms are computed
        # once (docs/performance.md, Performance invariants: "one gradient reduction").
        total = jnp.sum(jnp.stack(contributions + c_sigma, -1).reshape(-1, 4 + channels), axis=0)
        grads = [total[k].astype(jnp.result_type(x)) for k, x in enumerate(scalars)]
        g_sigma = total[4:].astype(jnp.result_type(sigma_a))
    else:
        grads = [_sum_to(c, jnp.shape(x)).astype(jnp.result_type(x)) for c, x in zip(contributions, scalars)]
        g_sigma = _sum_to(jnp.stack(c_sigma, -1), jnp.shape(sigma_a)).astype(jnp.result_type(sigma_a))
    return value, unchecked(grads[0], g_sigma, grads[1], grads[2], grads[3])
