"""Plain NumPy implementation of the Chiang / pbrt / Mitsuba 3 hair model: the baseline a
Python user would otherwise write.

Same model, frame and convention as Mitsuba 3's ``hair`` plugin (``tests/peers.py`` documents
it; y = fiber tangent, z = normal, ``wi`` toward the viewer, h = -wi.x / sqrt(wi.x^2 + wi.z^2)),
cosine-weighted value, p_max = 3 plus the residual lobe, Mitsuba's 11-term I0 series with its
asymptotic log I0 for x > 12 (``bessel="mitsuba"``) or the exact Bessel function through
``scipy.special.i0e`` (``bessel="exact"``). The logistic normaliser uses tanh (no overflow).

Vectorised over N direction pairs with whole-array NumPy operations; no attempt at fusion
(that is what a NumPy user gets). Forward only; :func:`hair_eval_grad_fd` gives the gradient
by forward differences (what a NumPy user would do without AD).
"""

import numpy as np

PI = np.pi


def _i0_series(x, terms=11):
    x2 = x * x
    result = np.ones_like(x)
    xi = x2.copy()
    denom = 4.0
    for i in range(1, terms):
        result += xi / denom
        xi *= x2
        denom *= 4.0 * (i + 1) ** 2
    return result


def _log_i0(x):
    big = x > 12.0
    xb = np.where(big, x, 13.0)
    return np.where(
        big,
        xb + 0.5 * (np.log(1.0 / (2.0 * PI * xb)) + 1.0 / (8.0 * xb)),
        np.log(_i0_series(np.where(big, 0.0, x))),
    )


def _mp(sin_i, cos_i, sin_o, cos_o, v, bessel):
    """d'Eon's M_p (normalised over theta, i.e. Mitsuba's value times 2 pi)."""
    if bessel == "exact":
        from scipy.special import i0e

        inv_v = 1.0 / v
        x = cos_i * cos_o * inv_v
        c = cos_i * cos_o - sin_i * sin_o
        return np.exp(-np.log(v) - np.log1p(-np.exp(-2.0 * inv_v)) - (1.0 - c) * inv_v) * i0e(x)
    kappa = 1.0 / v
    a = cos_i * cos_o * kappa
    b = sin_i * sin_o * kappa
    if kappa > 10.0:
        return np.exp(-b + _log_i0(a) - kappa + 0.6931 + np.log(kappa / 2.0))
    return np.exp(-b) * _i0_series(a) * kappa / (2.0 * np.sinh(kappa))


def _fresnel(c, eta):
    """Unpolarised dielectric reflectance at cosine c (Mitsuba's fresnel(), entering)."""
    cos_t = np.sqrt(np.maximum(1.0 - (1.0 - c * c) / (eta * eta), 0.0))
    a_s = (c - eta * cos_t) / (c + eta * cos_t)
    a_p = (cos_t - eta * c) / (cos_t + eta * c)
    return np.where(c > 0, 0.5 * (a_s * a_s + a_p * a_p), 1.0)


def hair_eval(wi, wo, *, eta, sigma_a, beta_m, beta_n, alpha_deg, bessel="mitsuba"):
    """Cosine-weighted hair BSDF value, (N, 3), for (N, 3) unit directions in Mitsuba's frame."""
    wi = np.asarray(wi)
    wo = np.asarray(wo)
    dtype = wi.dtype
    sigma_a = np.asarray(sigma_a, dtype)
    sin_i = wi[:, 1]
    cos_i = np.sqrt(np.maximum(1.0 - sin_i * sin_i, 0.0))
    sin_o = wo[:, 1]
    cos_o = np.sqrt(np.maximum(1.0 - sin_o * sin_o, 0.0))
    phi_i = np.arctan2(wi[:, 2], wi[:, 0])
    phi_o = np.arctan2(wo[:, 2], wo[:, 0])
    proj = np.sqrt(wi[:, 0] ** 2 + wi[:, 2] ** 2)
    h = np.where(proj > 0, -wi[:, 0] / np.where(proj > 0, proj, 1.0), 0.0)
    gamma_i = np.arctan2(-wi[:, 0], wi[:, 2])
    # refraction
    sin_t = sin_i / eta
    cos_t = np.sqrt(np.maximum(1.0 - sin_t * sin_t, 0.0))
    eta_p = np.sqrt(np.maximum(eta * eta - sin_i * sin_i, 0.0)) / cos_i
    sin_gt = h / eta_p
    cos_gt = np.sqrt(np.maximum(1.0 - sin_gt * sin_gt, 0.0))
    gamma_t = np.arcsin(np.clip(sin_gt, -1.0, 1.0))
    t = np.exp(-sigma_a[None, :] * (2.0 * cos_gt / cos_t)[:, None])
    # attenuation
    f = _fresnel(cos_i * np.sqrt(np.maximum(1.0 - h * h, 0.0)), eta)[:, None]
    a0 = np.broadcast_to(f, t.shape)
    a1 = (1.0 - f) ** 2 * t
    a2 = a1 * t * f
    a3 = a2 * f * t / (1.0 - t * f)
    # roughness
    v0 = (0.726 * beta_m + 0.812 * beta_m**2 + 3.7 * beta_m**20) ** 2
    v = (v0, 0.25 * v0, 4.0 * v0, 4.0 * v0)
    s = np.sqrt(PI / 8.0) * (0.265 * beta_n + 1.194 * beta_n**2 + 5.372 * beta_n**22)
    alpha = np.deg2rad(alpha_deg)
    dphi = phi_o - phi_i
    total = np.zeros_like(t)
    for p, (k, a_p) in enumerate(zip((-2, 1, 4), (a0, a1, a2))):
        sk, ck = np.sin(k * alpha), np.cos(k * alpha)
        sin_ip = sin_i * ck + cos_i * sk
        cos_ip = np.abs(cos_i * ck - sin_i * sk)
        m = _mp(sin_ip, cos_ip, sin_o, cos_o, v[p], bessel)
        x = dphi - (2.0 * p * gamma_t - 2.0 * gamma_i + p * PI)
        x = x - 2.0 * PI * np.round(x / (2.0 * PI))
        e = np.exp(-np.abs(x) / s)
        n = e / (s * (1.0 + e) ** 2) / np.tanh(PI / (2.0 * s))
        total += (m * n)[:, None] * a_p
    m3 = _mp(sin_i, cos_i, sin_o, cos_o, v[3], bessel)
    total += m3[:, None] * a3 / (2.0 * PI)
    return total  # d'Eon's M is Mitsuba's M times 2 pi, so this is Mitsuba's eval


def hair_eval_grad_fd(wi, wo, *, eta, sigma_a, beta_m, beta_n, alpha_deg, bessel="mitsuba", step=1e-4):
    """Gradient of sum(hair_eval) w.r.t. the 7 scalars (eta, sigma_a[3], beta_m, beta_n, alpha_deg)
    by forward differences: 8 evaluations."""
    kw = dict(eta=eta, sigma_a=np.asarray(sigma_a, float), beta_m=beta_m, beta_n=beta_n, alpha_deg=alpha_deg)
    f0 = hair_eval(wi, wo, bessel=bessel, **kw).sum()
    grads = {}
    for name in ("eta", "sigma_a", "beta_m", "beta_n", "alpha_deg"):
        if name == "sigma_a":
            g = []
            for c in range(3):
                sa = kw["sigma_a"].copy()
                sa[c] += step
                g.append((hair_eval(wi, wo, bessel=bessel, **{**kw, "sigma_a": sa}).sum() - f0) / step)
            grads[name] = np.array(g)
        else:
            grads[name] = (
                hair_eval(wi, wo, bessel=bessel, **{**kw, name: kw[name] + step}).sum() - f0
            ) / step
    return grads
