"""Tests of the independent NumPy 3D fiber ray tracer ``hairjax.reference``.

Expected values come from closed forms of optics that do not use any code of
the library: the Fresnel equations (normal incidence, Brewster angle, grazing
incidence, Stokes reciprocity), the vector form of Snell's law, the Bravais
reduction for a circular cylinder (Marschner et al. 2003, "Light scattering
from human hair fibers", eqs. for phi(p, h) and the absorption path) and
energy conservation of a lossless dielectric.
"""

import numpy as np
import pytest

from hairjax import reference as ref

SHAPES = {
    "circle": ref.Circle(),
    "ellipse_0.7": ref.Ellipse(0.7, 1.0),
    "ellipse_0.85": ref.Ellipse(1.0, 0.85),
}


def random_rays(n, seed, theta_max=1.4):
    """Random outward directions (|theta| < theta_max), offsets and indices."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-theta_max, theta_max, n)
    phi = rng.uniform(-np.pi, np.pi, n)
    wo = np.stack([np.sin(theta), np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi)], axis=-1)
    h = rng.uniform(-1.0, 1.0, n)
    eta = rng.uniform(1.01, 3.0, n)
    return wo, h, eta


def fresnel_closed_form(cos_i, eta):
    """Unpolarised Fresnel reflectance written out independently (Born & Wolf 1.5)."""
    sin_t2 = (1.0 - cos_i**2) / eta**2
    cos_t = np.sqrt(1.0 - sin_t2)
    rs = ((cos_i - eta * cos_t) / (cos_i + eta * cos_t)) ** 2
    rp = ((eta * cos_i - cos_t) / (eta * cos_i + cos_t)) ** 2
    return 0.5 * (rs + rp)


# ----------------------------------------------------------------------------
# Fresnel
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("eta", [1.01, 1.33, 1.55, 2.0, 3.0])
def test_fresnel_normal_incidence(eta):
    """At normal incidence r_s = r_p = ((eta - 1) / (eta + 1))^2, also leaving (1/eta)."""
    expected = ((eta - 1.0) / (eta + 1.0)) ** 2
    for e in (eta, 1.0 / eta):
        rs, rp = ref.fresnel_3d(1.0, e)
        assert rs == pytest.approx(expected, abs=1e-15)
        assert rp == pytest.approx(expected, abs=1e-15)


@pytest.mark.parametrize("eta", [1.2, 1.55, 2.5])
def test_fresnel_brewster(eta):
    """At Brewster's angle tan(theta_B) = eta (entering) or 1/eta (leaving), r_p = 0."""
    for e in (eta, 1.0 / eta):
        cos_b = np.cos(np.arctan(e))
        rs, rp = ref.fresnel_3d(cos_b, e)
        assert rp == pytest.approx(0.0, abs=1e-15)
        assert rs > 1e-3


@pytest.mark.parametrize("eta", [1.01, 1.55, 3.0])
def test_fresnel_grazing_and_tir(eta):
    """Grazing incidence reflects everything; beyond the critical angle (TIR) too."""
    rs, rp = ref.fresnel_3d(0.0, eta)
    assert rs == 1.0 and rp == 1.0
    rs, rp = ref.fresnel_3d(1e-9, eta)
    assert rs == pytest.approx(1.0, abs=1e-7) and rp == pytest.approx(1.0, abs=1e-7)
    sin_c = 1.0 / eta  # critical angle leaving the fiber
    cos_beyond = np.sqrt(1.0 - np.linspace(sin_c, 1.0, 7)[1:] ** 2)
    rs, rp = ref.fresnel_3d(cos_beyond, 1.0 / eta)
    np.testing.assert_array_equal(rs, 1.0)
    np.testing.assert_array_equal(rp, 1.0)


def test_fresnel_matches_closed_form_and_stokes_reciprocity():
    """Unpolarised value equals the written-out Fresnel equations; and by Stokes
    reciprocity the transmittance entering at theta_i equals the transmittance
    leaving at the refracted angle theta_t, for each polarisation."""
    rng = np.random.default_rng(1)
    cos_i = rng.uniform(0.0, 1.0, 500)
    eta = rng.uniform(1.01, 3.0, 500)
    np.testing.assert_allclose(
        ref.fresnel_unpolarized(cos_i, eta), fresnel_closed_form(cos_i, eta), atol=1e-14
    )
    cos_t = np.sqrt(1.0 - (1.0 - cos_i**2) / eta**2)
    rs_in, rp_in = ref.fresnel_3d(cos_i, eta)
    rs_out, rp_out = ref.fresnel_3d(cos_t, 1.0 / eta)
    np.testing.assert_allclose(rs_in, rs_out, atol=1e-13)
    np.testing.assert_allclose(rp_in, rp_out, atol=1e-13)


def test_vector_snell():
    """refract() obeys Snell (eta sin_t = sin_i), is coplanar with d and n, unit,
    and flags TIR when leaving beyond the critical angle."""
    rng = np.random.default_rng(2)
    n = rng.normal(size=(1000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = rng.normal(size=(1000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where((np.sum(d * n, axis=1) > 0)[:, None], ref.reflect(d, n), d)  # d . n <= 0
    eta = rng.uniform(0.3, 3.0, 1000)
    t, tir = ref.refract(d, n, eta)
    sin_i = np.linalg.norm(np.cross(d, n), axis=1)
    assert np.array_equal(tir, sin_i / eta >= 1.0)
    ok = ~tir
    sin_t = np.linalg.norm(np.cross(t[ok], n[ok]), axis=1)
    np.testing.assert_allclose(eta[ok] * sin_t, sin_i[ok], atol=1e-12)
    np.testing.assert_allclose(np.sum(t[ok] * np.cross(d[ok], n[ok]), axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(t[ok], axis=1), 1.0, atol=1e-14)
    assert np.all(np.sum(t[ok] * n[ok], axis=1) <= 1e-12)
    assert np.all(np.isnan(t[tir]))


# ----------------------------------------------------------------------------
# geometry
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(SHAPES))
def test_cone_property(name):
    """Without tilt every normal is perpendicular to the axis, so reflections keep
    d.x and refraction scales it by 1/eta and back: exit.x = -wo.x (theta_exit =
    -theta_o) for p = 0..6, with unit exit directions."""
    shape = SHAPES[name]
    wo, h, eta = random_rays(1500, seed=3)
    for p in range(7):
        r = ref.trace(wo, h, eta, 0.0, p, shape=shape)
        finite = np.isfinite(r.direction[:, 0])
        assert np.array_equal(finite, ~r.tir)
        if name == "circle":
            assert finite.all()  # a circle never totally internally reflects
        assert finite.mean() > 0.5
        np.testing.assert_allclose(r.direction[finite, 0], -wo[finite, 0], atol=1e-12, rtol=0)
        np.testing.assert_allclose(np.linalg.norm(r.direction[finite], axis=1), 1.0, atol=1e-12)
        np.testing.assert_allclose(r.theta[finite], -np.arcsin(wo[finite, 0]), atol=1e-9)
        assert r.valid.all()
        assert r.points.shape == (1500, p + 1, 3) and r.fresnel.shape == (1500, p + 1)


@pytest.mark.parametrize("name", list(SHAPES))
def test_entry_point_convention(name):
    """The entry point lies on the boundary, on the line q . w_perp = -h H, on the
    side facing the light; for the circle it is cos(g) w - sin(g) w_perp, h = sin(g)."""
    shape = SHAPES[name]
    wo, h, _ = random_rays(500, seed=4)
    q, n = ref.entry_point(wo, h, shape)
    w = wo[:, 1:] / np.linalg.norm(wo[:, 1:], axis=1, keepdims=True)
    wp = np.stack([-w[:, 1], w[:, 0]], axis=1)
    H = np.sqrt((shape.a * wp[:, 0]) ** 2 + (shape.b * wp[:, 1]) ** 2)
    np.testing.assert_allclose(np.sum(q * wp, axis=1), -h * H, atol=1e-12)
    np.testing.assert_allclose((q[:, 0] / shape.a) ** 2 + (q[:, 1] / shape.b) ** 2, 1.0, atol=1e-12)
    assert np.all(np.sum(n * w, axis=1) >= -1e-12)  # facing the light
    if name == "circle":
        g = np.arcsin(h)
        np.testing.assert_allclose(q, np.cos(g)[:, None] * w - np.sin(g)[:, None] * wp, atol=1e-12)
        np.testing.assert_allclose(n, q, atol=1e-12)


def test_circle_normal_plane_closed_form():
    """theta_o = 0: ordinary 2D Snell with eta gives, for p = 1 (TT),
    phi_exit - phi_o = 2 asin(h / eta) - 2 asin(h) + pi (wrapped) and the chord
    length L = 2 sqrt(1 - (h / eta)^2)."""
    rng = np.random.default_rng(5)
    n = 400
    phi_o = rng.uniform(-np.pi, np.pi, n)
    wo = np.stack([np.zeros(n), np.cos(phi_o), np.sin(phi_o)], axis=1)
    h = rng.uniform(-0.999, 0.999, n)
    eta = rng.uniform(1.01, 3.0, n)
    r = ref.trace(wo, h, eta, 0.0, 1)
    expected = ref.wrap_angle(2 * np.arcsin(h / eta) - 2 * np.arcsin(h) + np.pi)
    diff = ref.wrap_angle(r.phi_diff - expected)
    np.testing.assert_allclose(diff, 0.0, atol=1e-12)
    np.testing.assert_allclose(r.path_length, 2 * np.sqrt(1 - (h / eta) ** 2), atol=1e-12)
    # at |h| = 1 both sides are ill-conditioned (d asin(x)/dx -> inf): sqrt(eps) agreement
    r1 = ref.trace(wo[:2], np.array([-1.0, 1.0]), 1.55, 0.0, 1)
    e1 = ref.wrap_angle(2 * np.arcsin(np.array([-1, 1]) / 1.55) - 2 * np.arcsin([-1.0, 1.0]) + np.pi)
    np.testing.assert_allclose(ref.wrap_angle(r1.phi_diff - e1), 0.0, atol=1e-7)


def test_circle_bravais_closed_form():
    """Circle, any theta_o (Bravais / Marschner et al. 2003): with
    eta' = sqrt(eta^2 - sin^2 theta_o) / cos theta_o, gamma_t = asin(h / eta'),
    phi = 2 p gamma_t - 2 gamma_i + p pi, L = 2 p cos(gamma_t) / cos(theta_t),
    and throughput (1 - F_0)(1 - F_i) F_i^(p-1) exp(-sigma L) with the 3D
    cosines cos(theta_o) cos(gamma_i) at entry and cos(theta_t) cos(gamma_t) inside."""
    wo, h, eta = random_rays(600, seed=6)
    h = np.clip(h, -0.999, 0.999)
    sigma = 0.37
    sin_o = wo[:, 0]
    cos_o = np.sqrt(1 - sin_o**2)
    eta_p = np.sqrt(eta**2 - sin_o**2) / cos_o
    g_i = np.arcsin(h)
    g_t = np.arcsin(h / eta_p)
    cos_t = np.sqrt(1 - (sin_o / eta) ** 2)
    F0 = fresnel_closed_form(cos_o * np.cos(g_i), eta)
    Fi = fresnel_closed_form(cos_t * np.cos(g_t), 1 / eta)
    res = ref.trace_all(wo, h, eta, sigma, 5)
    for p in range(5):
        r = ref.trace(wo, h, eta, sigma, p)
        L = 2 * p * np.cos(g_t) / cos_t
        phi = ref.wrap_angle(2 * p * g_t - 2 * g_i + p * np.pi)
        A = F0 if p == 0 else (1 - F0) * (1 - Fi) * Fi ** (p - 1) * np.exp(-sigma * L)
        np.testing.assert_allclose(ref.wrap_angle(r.phi_diff - phi), 0.0, atol=1e-10)
        np.testing.assert_allclose(r.path_length, L, atol=1e-12)
        np.testing.assert_allclose(r.throughput, A, atol=1e-13)
        np.testing.assert_allclose(res.throughput[p], r.throughput, atol=1e-15)
        np.testing.assert_allclose(res.path_length[p], L, atol=1e-12)
    # residual: geometric series sum_{p >= 5}
    q = Fi * np.exp(-sigma * 2 * np.cos(g_t) / cos_t)
    tail = (1 - F0) * (1 - Fi) * Fi**4 * np.exp(-sigma * 10 * np.cos(g_t) / cos_t) / (1 - q)
    np.testing.assert_allclose(res.residual, tail, atol=1e-13)


def test_ellipse_of_equal_axes_is_circle_and_scaling():
    """Ellipse(1, 1) reproduces Circle(); scaling both semi-axes by s scales all
    lengths by s and leaves directions unchanged (similarity), so sigma / s gives
    the same throughput."""
    wo, h, eta = random_rays(300, seed=7)
    for p in range(4):
        a = ref.trace(wo, h, eta, 0.2, p, shape=ref.Circle())
        b = ref.trace(wo, h, eta, 0.2, p, shape=ref.Ellipse(1.0, 1.0))
        np.testing.assert_array_equal(a.throughput, b.throughput)
        e1 = ref.trace(wo, h, eta, 0.3, p, shape=ref.Ellipse(0.7, 1.0))
        e2 = ref.trace(wo, h, eta, 0.15, p, shape=ref.Ellipse(1.4, 2.0))
        np.testing.assert_allclose(e2.path_length, 2 * e1.path_length, atol=1e-11)
        np.testing.assert_allclose(e2.direction, e1.direction, atol=1e-9)
        np.testing.assert_allclose(e2.throughput, e1.throughput, atol=1e-12)


def test_ellipse_total_internal_reflection_is_reported():
    """An ellipse can trap a ray by TIR: that exit has F = 1, zero throughput and
    no exit direction, while the reflected continuation is still traced."""
    wo, h, eta = random_rays(1000, seed=8)
    shape = ref.Ellipse(0.7, 1.0)
    r1 = ref.trace(wo, h, eta, 0.0, 1, shape=shape)
    r2 = ref.trace(wo, h, eta, 0.0, 2, shape=shape)
    tir = r1.tir
    assert tir.sum() > 10
    assert np.all(r1.throughput[tir] == 0.0)
    assert np.all(r1.fresnel[tir, -1] == 1.0)
    assert np.all(np.isnan(r1.direction[tir]))
    np.testing.assert_array_equal(r2.fresnel[:, 1], r1.fresnel[:, 1])
    cont = tir & ~r2.tir
    assert cont.sum() > 0
    assert np.all(r2.throughput[cont] > 0.0)
    np.testing.assert_allclose(r2.direction[cont, 0], -wo[cont, 0], atol=1e-12)


# ----------------------------------------------------------------------------
# energy
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(SHAPES))
@pytest.mark.parametrize("p_max", [0, 1, 4])
def test_energy_conservation(name, p_max):
    """Lossless dielectric (sigma_a = 0): every interface splits energy into F and
    1 - F, so all paths plus the traced residual sum to 1."""
    wo, h, eta = random_rays(800, seed=9)
    h[:4] = [-1.0, 1.0, 0.0, 0.9999]
    res = ref.trace_all(wo, h, eta, 0.0, p_max, shape=SHAPES[name])
    total = res.throughput.sum(axis=0) + res.residual
    np.testing.assert_allclose(total, 1.0, atol=1e-12)
    assert np.all(res.remaining <= 1e-15)
    assert np.all(res.lost == 0.0)
    assert np.all(res.throughput >= 0) and np.all(res.residual >= 0)


def test_absorption_channels_and_broadcasting():
    """sigma_a with a channel axis (N, C) gives (N, C) throughputs equal to the
    per-channel scalar runs; absorption only removes energy; a single (3,) wo works."""
    wo, h, eta = random_rays(200, seed=10)
    sig = np.array([0.1, 0.5, 2.0])
    res = ref.trace_all(wo, h, eta, np.tile(sig, (200, 1)), 3, shape=SHAPES["ellipse_0.85"])
    assert res.throughput.shape == (3, 200, 3) and res.residual.shape == (200, 3)
    for c, s in enumerate(sig):
        one = ref.trace_all(wo, h, eta, s, 3, shape=SHAPES["ellipse_0.85"])
        np.testing.assert_allclose(res.throughput[..., c], one.throughput, atol=1e-15)
        np.testing.assert_allclose(res.residual[:, c], one.residual, atol=1e-14)
        total = one.throughput.sum(0) + one.residual
        assert np.all(total <= 1 + 1e-12)
    tr = ref.trace(wo, h, eta, np.tile(sig, (200, 1)), 2)
    assert tr.throughput.shape == (200, 3)
    single = ref.trace(wo[0], h[0], eta[0], 0.5, 2)
    np.testing.assert_allclose(single.throughput, tr.throughput[:1, 1], atol=1e-15)


# ----------------------------------------------------------------------------
# cuticle tilt
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("alpha", [0.02, 0.05, 0.1])
def test_tilt_sign_convention(alpha):
    """n = cos(alpha) n0 + sin(alpha) x_hat: for a ray through the axis (h = 0),
    the mirror law gives R exit inclination exactly -theta_o + 2 alpha; TT and
    TRT move the other way."""
    theta = np.linspace(-1.0, 1.0, 9)
    phi = np.linspace(-3.0, 3.0, 9)
    wo = np.stack([np.sin(theta), np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi)], 1)
    r = ref.trace(wo, 0.0, 1.55, 0.0, 0, alpha=alpha)
    np.testing.assert_allclose(r.theta, -theta + 2 * alpha, atol=1e-12)
    np.testing.assert_allclose(r.phi_diff, 0.0, atol=1e-12)  # back-scattered in azimuth
    r_neg = ref.trace(wo, 0.0, 1.55, 0.0, 0, alpha=-alpha)
    np.testing.assert_allclose(r_neg.theta, -theta - 2 * alpha, atol=1e-12)
    for p in (1, 2):
        rp = ref.trace(wo[2:-2], 0.0, 1.55, 0.0, p, alpha=alpha)  # |theta| <= 0.5
        assert np.all(rp.theta < -theta[2:-2])


def test_tilt_per_ray_and_energy():
    """A per-ray alpha equals separate scalar runs; with tilts energy is still
    conserved (each interface splits F / 1 - F) once the energy of rays that drift
    into an inconsistent tilted geometry (``lost``) is counted; alpha = 0 is the
    untilted tracer."""
    wo, h, eta = random_rays(300, seed=11, theta_max=1.0)
    h *= 0.9
    alpha = np.random.default_rng(12).normal(0.0, 0.05, 300)
    res = ref.trace_all(wo, h, eta, 0.0, 3, alpha=alpha)
    assert res.valid.all()
    total = res.throughput.sum(0) + res.residual + res.remaining + res.lost
    np.testing.assert_allclose(total, 1.0, atol=1e-12)
    assert np.all(res.lost >= 0.0)
    for i in range(0, 300, 50):
        for p in range(3):
            one = ref.trace(wo[i], h[i], eta[i], 0.0, p, alpha=alpha[i])
            np.testing.assert_allclose(one.throughput, res.throughput[p, i : i + 1], atol=1e-15)
            np.testing.assert_allclose(one.direction, res.direction[p, i : i + 1], atol=1e-15)
    zero = ref.trace_all(wo, h, eta, 0.0, 3, alpha=np.zeros(300))
    plain = ref.trace_all(wo, h, eta, 0.0, 3)
    np.testing.assert_array_equal(zero.throughput, plain.throughput)


# ----------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------
W0 = np.array([[0.0, 1.0, 0.0]])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(h=1.5), r"h must lie in \[-1, 1\]"),
        (dict(h=-1.0001), r"h must lie in \[-1, 1\]"),
        (dict(h=np.nan), r"h must be finite"),
        (dict(eta=0.9), r"eta must be >= 1"),
        (dict(sigma_a=-0.1), r"sigma_a must be >= 0"),
        (dict(sigma_a=np.array([[0.1, -0.2]])), r"sigma_a must be >= 0"),
        (dict(wo=np.array([[0.0, 2.0, 0.0]])), r"wo must be unit"),
        (dict(wo=np.array([[np.nan, 1.0, 0.0]])), r"wo must be finite"),
        (dict(wo=np.array([[1.0, 0.0, 0.0]])), r"wo must not be parallel"),
        (dict(wo=np.array([[0.0, 1.0]])), r"wo must have shape"),
        (dict(p=-1), r"p must be an integer >= 0"),
        (dict(p=1.5), r"p must be an integer >= 0"),
        (dict(alpha=2.0), r"alpha must lie in \(-pi/2, pi/2\)"),
        (dict(shape="circle"), r"shape must be"),
    ],
)
def test_bad_input_trace(kwargs, match):
    """Invalid arguments raise ValueError naming the argument and its range."""
    args = dict(wo=W0, h=0.3, eta=1.55, sigma_a=0.0, p=1)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ref.trace(**args)
    p = args.pop("p")
    with pytest.raises(
        ValueError, match=match.replace("p must", "p_max must") if "p must" in match else match
    ):
        ref.trace_all(p_max=p, **args)


def test_bad_input_misc():
    """Fresnel and shape arguments are validated too."""
    with pytest.raises(ValueError, match=r"cos_theta_i must lie in \[0, 1\]"):
        ref.fresnel_3d(1.5, 1.5)
    with pytest.raises(ValueError, match=r"eta must be > 0"):
        ref.fresnel_3d(0.5, 0.0)
    with pytest.raises(ValueError, match=r"a must be a finite real number > 0"):
        ref.Ellipse(0.0, 1.0)
    with pytest.raises(ValueError, match=r"b must be a finite real number > 0"):
        ref.Ellipse(1.0, np.inf)
    with pytest.raises(ValueError, match=r"incompatible numbers of rays"):
        ref.trace(np.tile(W0, (3, 1)), np.zeros(2), 1.55, 0.0, 1)
