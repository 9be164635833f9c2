"""hairjax.fit: recovery, honest uncertainties, failure modes, solvers, gradients, batches.

Expected values: the parameters the synthetic data were made with (``hairjax.simulate`` from
the model, or from the independent 3D tracer); the model the fit uses, ``bcsdf_far``
(the row layout must reproduce it to rounding); finite differences for the implicit
gradients; a standard normal for the normalised errors (coverage of 1-sigma intervals).

Targets (issue 5): from 1 % noise data of the model, with no init or starting 20 % off,
eta within 0.5 %, sigma_a within 3 % per channel, roughness within 5 %, tilt within
0.3 deg; 1-sigma intervals cover the truth in about 68 % of seeded repeats; from 3D-tracer
data eta within 2 % and a verdict on the fit's quality.

Repeat counts are kept modest for CI time: the coverage test uses 24 seeded data sets
(24 x 8 = 192 intervals; the binomial standard deviation of the pooled coverage is ~0.034
and the bound below is its 3-sigma band).
"""

import functools
import json
import math
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hairjax
from hairjax import _fit as F
from hairjax import _simulate as S

TRUTH = hairjax.HairParams.from_degrees(
    eta=1.55, sigma_a=(0.545, 0.906, 1.781), beta_m=0.25, beta_n=0.3, alpha_deg=2.5
)
SCALE = 2.0
# Five light inclinations; on- and near-cone azimuthal scans and incidence-plane scans (1028 samples).
GEOMETRY = S.scan_geometry(n_phi=48, n_theta=32)


@functools.lru_cache(maxsize=None)
def _clean(kind="default"):
    if kind == "default":
        return S.model_values(TRUTH, GEOMETRY, aperture_deg=0.0)
    raise ValueError(kind)


def _data(seed, **kw):
    opts = dict(noise_relative=0.01, scale=SCALE, seed=seed)
    opts.update(kw)
    return S.add_noise(_clean(), geometry=GEOMETRY, **opts)


def _vector(params, scale):
    return np.array(
        [
            float(params.eta),
            *np.asarray(params.sigma_a),
            float(params.beta_m),
            float(params.beta_n),
            float(params.alpha),
            float(scale),
        ]
    )


def _stderr_vector(r):
    se = r.stderr
    return np.array(
        [
            float(se["eta"]),
            *np.asarray(se["sigma_a"]),
            float(se["beta_m"]),
            float(se["beta_n"]),
            float(se["alpha"]),
            float(se["scale"]),
        ]
    )


def _assert_targets(r, truth=TRUTH):
    """The issue's accuracy targets."""
    assert abs(float(r.params.eta) / float(truth.eta) - 1) < 0.005
    np.testing.assert_array_less(np.abs(np.asarray(r.params.sigma_a) / np.asarray(truth.sigma_a) - 1), 0.03)
    assert abs(float(r.params.beta_m) / float(truth.beta_m) - 1) < 0.05
    assert abs(float(r.params.beta_n) / float(truth.beta_n) - 1) < 0.05
    assert abs(math.degrees(float(r.params.alpha) - float(truth.alpha))) < 0.3


# --- The model on the row layout -----------------------------------------------------------


def test_layout_model_equals_bcsdf_far(dtype):
    """far_field_rows reproduces bcsdf_far(params, wo, wi) at every sample, in float32 and float64."""
    d = _data(0)
    d = hairjax.Measurements(
        *(
            jnp.asarray(getattr(d, k), dtype)
            for k in ("theta_i", "phi_i", "theta_o", "phi_o", "value", "sigma")
        ),
        channels=d.channels,
    )
    prob = F.fit_problem(d)
    p = jax.tree.map(lambda x: jnp.asarray(x, dtype), TRUTH)
    f = F.far_field_rows(
        p.eta, p.sigma_a, p.beta_m, p.beta_n, p.alpha, prob.geometry, 64, 3, "exact", "logistic"
    )
    ref = hairjax.bcsdf_far(p, d.wo, d.wi)
    assert f.dtype == jnp.dtype(dtype)
    tol = 1e-12 if dtype == "float64" else 2e-5
    np.testing.assert_allclose(
        np.asarray(prob.to_samples(f)), np.asarray(ref), rtol=tol, atol=tol * float(jnp.max(ref))
    )
    # The layout holds every sample once and pads with zero weight.
    assert prob.index.shape == (d.num_samples,)
    assert int(jnp.sum(prob.weight[..., 0] > 0)) == d.num_samples


def test_structured_jacobian_equals_autodiff():
    """The custom JVP (five unbatched JVPs) equals forward and reverse autodiff of the plain model."""
    g = S.scan_geometry(theta_i_deg=(-20.0, 30.0), n_phi=10, n_theta=6)
    d = S.add_noise(S.model_values(TRUTH, g, aperture_deg=0.0, order=64), geometry=g, seed=1)
    prob = F.fit_problem(d)
    args = (
        jnp.asarray(1.55),
        jnp.asarray([0.5, 0.9, 1.7]),
        jnp.asarray(0.25),
        jnp.asarray(0.3),
        jnp.asarray(0.04),
    )
    custom = lambda *a: F.far_field_rows(*a, prob.geometry, 32, 3, "exact", "logistic")  # noqa: E731
    plain = lambda *a: F._far_field_rows_plain(*a, prob.geometry, 32, 3, "exact", "logistic")  # noqa: E731
    fwd = jax.jit(lambda f: jax.jacfwd(f, argnums=range(5))(*args), static_argnums=0)
    for jc, jp in zip(fwd(custom), fwd(plain)):
        np.testing.assert_allclose(np.asarray(jc), np.asarray(jp), rtol=1e-12, atol=1e-12)
    loss = lambda f: lambda *a: jnp.sum(f(*a) ** 2)  # noqa: E731
    rev = jax.jit(lambda f: jax.grad(loss(f), argnums=range(5))(*args), static_argnums=0)
    for gc, gp in zip(rev(custom), rev(plain)):
        np.testing.assert_allclose(np.asarray(gc), np.asarray(gp), rtol=1e-11)
    # Second derivatives (used by the implicit function theorem) through the custom rule.
    hess = jax.jit(
        lambda f: jax.hessian(lambda e, s: loss(f)(e, s, *args[2:]), argnums=(0, 1))(*args[:2]),
        static_argnums=0,
    )
    for hc, hp in zip(jax.tree.leaves(hess(custom)), jax.tree.leaves(hess(plain))):
        np.testing.assert_allclose(np.asarray(hc), np.asarray(hp), rtol=1e-10)


# --- Recovery ------------------------------------------------------------------------------


def test_recovers_parameters_with_no_initial_guess():
    """No init: grid screening + LM meet every target, converge, and say the fit is trustworthy."""
    r = hairjax.fit(_data(11))
    _assert_targets(r)
    assert r.converged and r.trustworthy, r.warnings
    assert abs(r.chi2_per_dof - 1) < 5 * math.sqrt(2 / r.dof)
    assert abs(r.scale / SCALE - 1) < 0.01
    assert r.optimality < 0.01


def test_recovers_parameters_from_twenty_percent_off():
    """Every parameter 20 % off (alternating up and down; scale unknown): the targets are met."""
    init = {
        "eta": 1.55 * 1.2,
        "sigma_a": [0.545 * 0.8, 0.906 * 1.2, 1.781 * 0.8],
        "beta_m": 0.25 * 1.2,
        "beta_n": 0.3 * 0.8,
        "alpha_deg": 2.5 * 1.2,
    }
    r = hairjax.fit(_data(12), init)
    _assert_targets(r)
    assert r.converged and r.trustworthy, r.warnings


def test_result_dict_has_the_documented_layout():
    """RESULT.json keys of the issue; JSON-serialisable; fixed parameters have null stderr."""
    r = hairjax.fit(_data(11))
    d = r.to_dict()
    for k in ("params", "stderr", "converged", "chi2_per_dof", "steps", "solver", "seconds"):
        assert k in d
    for k in ("eta", "sigma_a", "beta_m", "beta_n", "alpha_deg", "scale"):
        assert k in d["params"] and k in d["stderr"]
    assert isinstance(d["params"]["sigma_a"], list) and len(d["params"]["sigma_a"]) == 3
    assert math.isclose(d["params"]["alpha_deg"], math.degrees(float(r.params.alpha)))
    json.dumps(d, allow_nan=False)
    assert "eta" in r.table(TRUTH, SCALE) and "off/sigma" in r.table(TRUTH, SCALE)


@pytest.mark.slow
def test_coverage_of_one_sigma_intervals():
    """24 seeded data sets (1 % noise, unknown scale): pooled 1-sigma coverage 0.68 +- 0.10, targets in every one.

    Observed when written (24 repeats, 192 intervals): reported in docs/fitting.md. Also the
    mean chi^2/dof is 1 within 3 / sqrt(24 dof) and every fit is trustworthy.
    """
    data = [_data(1000 + k) for k in range(24)]
    results = hairjax.fit_batch(data)
    truth = _vector(TRUTH, SCALE)
    z = np.stack([(_vector(r.params, r.scale) - truth) / _stderr_vector(r) for r in results])
    coverage = float(np.mean(np.abs(z) < 1))
    print("coverage per parameter", np.mean(np.abs(z) < 1, axis=0), "pooled", coverage)
    assert 0.58 <= coverage <= 0.78, coverage
    assert np.all(np.abs(z) < 5)
    for r in results:
        _assert_targets(r)
        assert r.trustworthy, r.warnings
    chi2 = np.array([r.chi2_per_dof for r in results])
    assert abs(chi2.mean() - 1) < 3 * math.sqrt(2 / results[0].dof / len(results))


# --- Failure modes are reported ------------------------------------------------------------


@pytest.mark.slow
def test_incidence_plane_only_is_not_a_confident_wrong_answer():
    """Only incidence-plane scans (no azimuthal scans): the azimuthal shape is barely seen.

    The fit must either warn (poorly constrained / degenerate / untrustworthy) or have every
    parameter within 4 of its standard errors of the truth: never small errors around a
    wrong value.
    """
    g = S.scan_geometry(cone_offsets_deg=(), n_theta=40)
    d = S.add_noise(
        S.model_values(TRUTH, g, aperture_deg=0.0), geometry=g, noise_relative=0.01, scale=SCALE, seed=5
    )
    r = hairjax.fit(d)
    z = (_vector(r.params, r.scale) - _vector(TRUTH, SCALE)) / _stderr_vector(r)
    print(r.table(TRUTH, SCALE), r.warnings)
    confident_and_wrong = r.trustworthy and np.any(np.abs(z) > 4)
    assert not confident_and_wrong, (z, r.warnings)
    assert (not r.trustworthy and r.warnings) or np.all(np.abs(z) < 4)


@pytest.mark.slow
def test_undetermined_parameter_is_reported():
    """One azimuthal scan on the cone at theta_i = 0: the tilt moves every lobe off the cone by
    the same amount either way, so alpha is not determined (zero curvature at alpha = 0). The
    fit must say so, and must not call itself trustworthy."""
    g = S.scan_geometry(theta_i_deg=(0.0,), cone_offsets_deg=(0.0,), plane=False, n_phi=90)
    d = S.add_noise(
        S.model_values(TRUTH, g, aperture_deg=0.0), geometry=g, noise_relative=0.01, scale=SCALE, seed=5
    )
    r = hairjax.fit(d)
    assert not r.trustworthy
    assert any("alpha is not determined" in w for w in r.warnings), r.warnings
    assert not math.isfinite(float(r.stderr["alpha"]))
    assert r.to_dict()["stderr"]["alpha_deg"] is None


def test_start_on_the_edge_of_the_valid_range_is_accepted():
    """init eta = 1 and sigma_a = 0 are valid HairParams, so valid starts (they were refused).

    A single start there stays at the edge (the fit's map eta = 1 + e^z has no slope at
    z -> -inf), but the default fit adds grid starts and meets the targets (same targets as
    the other recovery tests: the simulated truth of ``_data``).
    """
    r = hairjax.fit(_data(14), {"eta": 1.0, "sigma_a": 0.0})
    _assert_targets(r)
    assert r.converged and r.trustworthy, r.warnings


def test_fixed_parameters_stay_fixed():
    """free without alpha and scale: they keep their init values; their stderr is NaN (null in JSON)."""
    init = {"alpha_deg": 2.5, "scale": SCALE, "eta": 1.5}
    r = hairjax.fit(_data(13), init, free=("eta", "sigma_a", "beta_m", "beta_n"), starts=1)
    assert float(r.params.alpha) == pytest.approx(math.radians(2.5), rel=1e-12)
    assert r.scale == pytest.approx(SCALE, rel=1e-12)
    assert math.isnan(float(r.stderr["alpha"])) and math.isnan(float(r.stderr["scale"]))
    assert r.to_dict()["stderr"]["alpha_deg"] is None
    _assert_targets(r)
    assert r.free == ("eta", "sigma_a", "beta_m", "beta_n")


@pytest.mark.slow
def test_robust_loss_resists_outliers():
    """3 % of readings multiplied by 2..5: least squares is flagged; the Cauchy loss meets the targets."""
    d = _data(14, outlier_fraction=0.03)
    plain = hairjax.fit(d)
    assert not plain.trustworthy and any("chi2/dof" in w for w in plain.warnings)
    robust = hairjax.fit(d, loss="cauchy")
    _assert_targets(robust)
    assert robust.converged


@pytest.mark.slow
def test_melanin_parameterisation():
    """Data of eumelanin 1.3 and pheomelanin 0.2 (pbrt's RGB coefficients): both recovered within 3 %."""
    truth = hairjax.HairParams(1.55, hairjax.sigma_a_from_melanin(1.3, 0.2), 0.25, 0.3, math.radians(2.5))
    clean = S.model_values(truth, GEOMETRY, aperture_deg=0.0)
    d = S.add_noise(clean, geometry=GEOMETRY, noise_relative=0.01, scale=SCALE, seed=15)
    r = hairjax.fit(d, absorption="melanin")
    assert r.melanin["eumelanin"] == pytest.approx(1.3, rel=0.03)
    assert r.melanin["pheomelanin"] == pytest.approx(0.2, rel=0.03)
    _assert_targets(r, truth)
    assert "eumelanin" in r.to_dict()["params"]


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["gn", "dogleg", "bfgs"])
def test_other_solvers_reach_the_same_optimum(solver):
    """Gauss-Newton, Dogleg and BFGS from the same start end within 0.1 standard errors of LM's optimum."""
    d = _data(16)
    init = {"eta": 1.5, "sigma_a": [0.6, 0.8, 1.7], "beta_m": 0.27, "beta_n": 0.28, "alpha_deg": 2.0}
    lm = hairjax.fit(d, init, starts=1)
    other = hairjax.fit(d, init, starts=1, solver=solver, max_steps=2000)
    assert other.converged, other.result
    dz = (_vector(other.params, other.scale) - _vector(lm.params, lm.scale)) / _stderr_vector(lm)
    assert np.max(np.abs(dz)) < 0.1, dz


@pytest.mark.slow
def test_aperture_model_removes_the_aperture_bias():
    """Data through a 1 deg aperture: modelling it lowers chi^2 and brings beta_m closer to the truth."""
    g = S.scan_geometry(n_phi=48, n_theta=32)
    d = S.add_noise(
        S.model_values(TRUTH, g, aperture_deg=1.0), geometry=g, noise_relative=0.01, scale=SCALE, seed=17
    )
    point = hairjax.fit(d)
    disc = hairjax.fit(d, aperture_deg=1.0)
    assert disc.chi2 < point.chi2
    assert abs(float(disc.params.beta_m) - 0.25) < abs(float(point.params.beta_m) - 0.25)


def test_bad_values_and_options_are_errors_naming_them():
    d = _data(0)
    bad = hairjax.Measurements(
        d.theta_i, d.phi_i, d.theta_o, d.phi_o, d.value.at[3, 1].set(jnp.nan), d.sigma, channels=d.channels
    )
    with pytest.raises(ValueError, match="data.value must be finite"):
        hairjax.fit(bad)
    with pytest.raises(ValueError, match="solver must be one of"):
        hairjax.fit(d, solver="newton")
    with pytest.raises(ValueError, match="loss must be one of"):
        hairjax.fit(d, loss="l1")
    with pytest.raises(ValueError, match="order must be a Python int >= 2"):
        hairjax.fit(d, order=1)
    with pytest.raises(ValueError, match="free entries must be among"):
        hairjax.fit(d, free=("eta", "colour"))
    with pytest.raises(ValueError, match="parameter 'alpha' is fixed"):
        hairjax.fit(d, free=("eta", "sigma_a", "beta_m", "beta_n", "scale"))
    with pytest.raises(ValueError, match=r"init eta must be finite and in \[1, inf\), got 0.9"):
        hairjax.fit(d, {"eta": 0.9})
    with pytest.raises(
        ValueError, match=r"init beta_n must be finite and in \(0, 1\], got 0.0; init scale must be"
    ):
        hairjax.fit(d, {"beta_n": 0.0, "scale": -1.0})
    with pytest.raises(ValueError, match="init has unknown key"):
        hairjax.fit(d, {"ior": 1.5})
    with pytest.raises(ValueError, match="absorption='melanin' needs 3"):
        hairjax.fit(
            hairjax.Measurements(
                d.theta_i, d.phi_i, d.theta_o, d.phi_o, d.value[:, :2], None, channels=("a", "b")
            ),
            absorption="melanin",
        )
    with pytest.raises(ValueError, match="aperture_deg must be in"):
        hairjax.fit(d, aperture_deg=-1.0)


# --- Differentiable, batched ---------------------------------------------------------------


@pytest.mark.slow
def test_implicit_gradient_matches_finite_differences():
    """d eta / d(readings) through the solver (ImplicitAdjoint) equals central differences of re-solves."""
    d = _data(3)
    prob = hairjax.fit_problem(d)
    start = hairjax.fit(prob)  # the configuration the recovery tests compile
    values = jnp.asarray(d.value)

    def eta_of(v):
        return hairjax.fit_solve(prob.with_values(v), start)["eta"]

    grad = jax.grad(eta_of)(values)
    rng = np.random.default_rng(0)
    for _ in range(2):
        u = jnp.asarray(rng.standard_normal(values.shape)) * jnp.asarray(d.sigma)
        # A step of 0.3 sigma per reading: eta moves ~1e-5, far above the solver's ~1e-10
        # accuracy, and the fit is linear in the data to ~1e-4 over such a step.
        eps = 0.3
        fd = (eta_of(values + eps * u) - eta_of(values - eps * u)) / (2 * eps)
        an = jnp.sum(grad * u)
        assert float(jnp.abs(an - fd)) <= 2e-3 * float(jnp.abs(fd)), (an, fd)
    assert np.all(np.isfinite(np.asarray(grad)))


@pytest.mark.slow
def test_batch_equals_one_by_one():
    """fit_batch (vmap over fibers) returns what fit returns for each fiber."""
    data = [_data(21), _data(22)]
    batch = hairjax.fit_batch(data)
    for d, b in zip(data, batch):
        one = hairjax.fit(d)
        np.testing.assert_allclose(_vector(b.params, b.scale), _vector(one.params, one.scale), rtol=1e-7)
        np.testing.assert_allclose(_stderr_vector(b), _stderr_vector(one), rtol=1e-5)


@pytest.mark.slow
def test_batch_shards_over_devices():
    """With two (forced host) devices the fiber axis is sharded, and the results equal one device's."""
    code = textwrap.dedent(
        """
        import os, sys, json
        import jax
        jax.config.update("jax_enable_x64", True)
        if os.environ.get("HAIRJAX_TEST_CACHE"):
            jax.config.update("jax_compilation_cache_dir", os.environ["HAIRJAX_TEST_CACHE"])
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        import numpy as np, hairjax
        from hairjax import _simulate as S
        assert len(jax.devices()) == 2, jax.devices()
        truth = hairjax.HairParams.from_degrees(eta=1.55, sigma_a=(0.545, 0.906, 1.781), beta_m=0.25, beta_n=0.3, alpha_deg=2.5)
        g = S.scan_geometry(theta_i_deg=(-30.0, 0.0, 30.0), n_phi=16, n_theta=8)
        clean = S.model_values(truth, g, aperture_deg=0.0, order=64)
        data = [S.add_noise(clean, geometry=g, scale=2.0, seed=s) for s in range(3)]
        kw = dict(order=32, starts=2)
        sharded = hairjax.fit_batch(data, **kw)
        single = hairjax.fit_batch(data, devices=jax.devices()[:1], **kw)
        out = [[float(a.params.eta), float(b.params.eta)] for a, b in zip(sharded, single)]
        print(json.dumps(out))
        """
    )
    env = dict(
        os.environ,
        XLA_FLAGS="--xla_force_host_platform_device_count=2",
        JAX_PLATFORMS="cpu",
        HAIRJAX_TEST_CACHE=jax.config.jax_compilation_cache_dir or "",
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    pairs = json.loads(proc.stdout.strip().splitlines()[-1])
    for a, b in pairs:
        assert a == pytest.approx(b, rel=1e-9)


# --- Without the inverse crime -------------------------------------------------------------


@pytest.mark.slow
def test_fit_to_3d_tracer_data():
    """Readings from hairjax.reference (3D rays, tilt-distribution roughness): eta within 2 %, quality reported.

    The tracer's roughness is not the model's (Gaussian tilt and azimuthal spreads, not
    d'Eon's lobes and the logistic), so the residuals exceed the noise: the result must say
    so (chi^2/dof warning, not trustworthy) rather than claim a perfect fit.
    """
    g = S.scan_geometry(n_phi=48, n_theta=32)
    d = hairjax.simulate(
        TRUTH, g, source="reference", rays=200_000, scale=SCALE, noise_relative=0.01, seed=7, aperture_deg=0.5
    )
    r = hairjax.fit(d, aperture_deg=0.5)
    print(r.table(TRUTH, SCALE), r.chi2_per_dof, r.warnings)
    assert abs(float(r.params.eta) / 1.55 - 1) < 0.02
    assert r.converged
    assert r.chi2_per_dof > 2 and not r.trustworthy
    assert any("chi2/dof" in w for w in r.warnings)


# --- Convergence basin (experiments/fit_basin.py) ------------------------------------------


def test_single_starts_inside_the_mapped_basin_recover_the_truth():
    """Poor single starts inside the basin of docs/figures/stability_fit_basin.png recover the truth.

    Data as in experiments/fit_basin.py (expected values: the simulated truth, brown hair eta
    1.55, sigma_a = sigma_a_from_melanin(1.3), beta_m 0.3, beta_n 0.3, tilt 2 deg, scale 2.5;
    scan_geometry() defaults, model data, 1 % noise, seed 7, point detector). Starts are
    single (``starts=1``: no grid screen), each a corner cell that the map (5 x 5 and 9 x 9,
    noise ``rel``) classes "truth" for ``fit``: eta_0 2.2 with beta_m_0 0.05 (slice A),
    beta_n_0 0.9 with sigma_a_0 = 0.1 x truth (slice B), eta_0 1.2 with tilt_0 10 deg
    (slice C); the others at the truth. All three must meet the issue's targets, converge, be
    trustworthy and end in one minimum (equal to within 0.01 standard errors).

    Outside: sigma_a_0 = 10 x truth (slice B's top row, "elsewhere" in the map). The blue
    channel is then opaque (TT and TRT ~exp(-35)), only R is seen there and R does not depend
    on sigma_a, so the solver stops on that plateau with blue sigma_a still ~10x. The library
    must not present this as a good answer: it says "converged" (LM's test is met on a
    plateau; not asserted) but not trustworthy, with the chi2 and "not determined" warnings,
    at a cost far above the basin's.
    """
    sig = np.asarray(hairjax.sigma_a_from_melanin(1.3), float)
    truth = hairjax.HairParams.from_degrees(
        eta=1.55, sigma_a=tuple(sig), beta_m=0.3, beta_n=0.3, alpha_deg=2.0
    )
    d = hairjax.simulate(truth, S.scan_geometry(), scale=2.5, noise_relative=0.01, aperture_deg=0.0, seed=7)
    prob = hairjax.fit_problem(d)
    base = dict(eta=1.55, sigma_a=sig, beta_m=0.3, beta_n=0.3, alpha_deg=2.0)
    inside = [dict(eta=2.2, beta_m=0.05), dict(beta_n=0.9, sigma_a=0.1 * sig), dict(eta=1.2, alpha_deg=10.0)]
    fits = [hairjax.fit(prob, {**base, **start}, starts=1) for start in inside]
    for r in fits:
        _assert_targets(r, truth)
        assert abs(r.scale / 2.5 - 1) < 0.01
        assert r.converged and r.trustworthy, r.warnings
    v0, s0 = _vector(fits[0].params, fits[0].scale), _stderr_vector(fits[0])
    for r in fits[1:]:
        np.testing.assert_array_less(np.abs(_vector(r.params, r.scale) - v0), 0.01 * s0)
    out = hairjax.fit(prob, {**base, "sigma_a": 10.0 * sig}, starts=1)
    assert float(np.asarray(out.params.sigma_a)[2]) > 5 * sig[2]
    assert not out.trustworthy
    assert any("chi2/dof" in w for w in out.warnings) and any("not determined" in w for w in out.warnings)
    assert out.cost > fits[0].cost + 1e5
