"""Fitting the cross-section: elliptical fibers in hairjax.fit, the CSV rotation column, results, export.

Expected values: the fit's model on its row layout must reproduce ``bcsdf_far`` with the
same ``hairjax.Ellipse`` (rounding); its custom Jacobian must equal autodiff of the plain
model; the "lobes" tracer source (NumPy 3D tracer, published roughness formulas; no code
shared with the kernels) must equal the model where both are exact; fits must return the
aspect and rotation the synthetic data were made with; the CSV and result formats are those
documented in docs/fitting.md (angles in degrees, 1-based line numbers in errors); the
renderers named as circle-only (pbrt-v4, Mitsuba 3) get a warning.
"""

import json
import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hairjax
from hairjax import _fit as F
from hairjax import _simulate as S
from hairjax import cli, export, io
from hairjax._tracer_data import lobe_values

TRUTH = hairjax.HairParams.from_degrees(
    eta=1.55, sigma_a=(0.545, 0.906, 1.781), beta_m=0.25, beta_n=0.3, alpha_deg=2.5
)
ASPECT, ROTATION_DEG = 0.7, 30.0
_far = eqx.filter_jit(hairjax.bcsdf_far)
_rows = jax.jit(F.far_field_rows, static_argnums=(6, 7, 8, 9, 11))


def _ellipse(aspect=ASPECT, rotation_deg=ROTATION_DEG, **kw):
    rotation = None if rotation_deg is None else math.radians(rotation_deg)
    return hairjax.Ellipse(aspect**-0.5, aspect**0.5, rotation, **kw)


def _turned(w, angle):
    c, s = np.cos(angle), np.sin(angle)
    w = np.asarray(w)
    return np.stack([w[..., 0], c * w[..., 1] - s * w[..., 2], s * w[..., 1] + c * w[..., 2]], -1)


# --- The model on the row layout -----------------------------------------------------------


def test_layout_model_equals_bcsdf_far_for_ellipses():
    """far_field_rows with an elliptical section equals bcsdf_far with that Ellipse, sample by sample.

    Fixed rotation, with the rig's per-row rotations added to the mounting rotation; the
    random orientation, whose rule the fit places relative to the detector's azimuth, equals
    bcsdf_far on the directions turned so that the detector's azimuth is 0.
    """
    g = S.scan_geometry(theta_i_deg=(-30.0, 20.0), n_phi=8, n_theta=4, rotations_deg=(0.0, 50.0))
    d = S.add_noise(np.ones((g["theta_i"].size, 3)), geometry=g)
    k, r0 = ASPECT, math.radians(ROTATION_DEG)
    prob = F.fit_problem(d, cross_section="ellipse")
    assert (
        prob.by_azimuth and prob.value.shape[0] < d.num_samples
    )  # rows shared where (theta_o, phi_o - rotation) are
    f = _rows(
        TRUTH.eta,
        TRUTH.sigma_a,
        TRUTH.beta_m,
        TRUTH.beta_n,
        TRUTH.alpha,
        prob.geometry,
        16,
        3,
        "exact",
        "logistic",
        (jnp.asarray(k), jnp.asarray(r0)),
        "ellipse",
    )
    section = hairjax.Ellipse(k**-0.5, k**0.5, r0 + jnp.asarray(g["rotation"]))
    ref = _far(TRUTH, d.wo, d.wi, cross_section=section, order=16)
    np.testing.assert_allclose(np.asarray(prob.to_samples(f)), np.asarray(ref), rtol=1e-12, atol=1e-13)

    prob = F.fit_problem(d, cross_section="random")
    f = _rows(
        TRUTH.eta,
        TRUTH.sigma_a,
        TRUTH.beta_m,
        TRUTH.beta_n,
        TRUTH.alpha,
        prob.geometry,
        16,
        3,
        "exact",
        "logistic",
        (jnp.asarray(k),),
        "random",
    )
    phi_o = np.asarray(d.phi_o)
    wo, wi = _turned(d.wo, -phi_o), _turned(d.wi, -phi_o)
    ref = _far(TRUTH, wo, wi, cross_section=hairjax.Ellipse(k**-0.5, k**0.5, None), order=16)
    np.testing.assert_allclose(np.asarray(prob.to_samples(f)), np.asarray(ref), rtol=1e-12, atol=1e-13)


def test_structured_jacobian_equals_autodiff_in_the_shape():
    """The custom JVP equals forward-mode autodiff of the plain model in all parameters, aspect and rotation too."""
    g = S.scan_geometry(theta_i_deg=(30.0,), n_phi=6, n_theta=3, cone_offsets_deg=(0.0,))
    d = S.add_noise(np.ones((g["theta_i"].size, 3)), geometry=g)
    prob = F.fit_problem(d, cross_section="ellipse")
    args = (
        jnp.asarray(1.55),
        jnp.asarray([0.5, 0.9, 1.7]),
        jnp.asarray(0.25),
        jnp.asarray(0.3),
        jnp.asarray(0.04),
        jnp.asarray(0.7),
        jnp.asarray(0.5),
    )

    def model(f):
        return lambda e, s, bm, bn, al, k, r: f(
            e, s, bm, bn, al, prob.geometry, 8, 3, "exact", "logistic", (k, r), "ellipse"
        )

    fwd = jax.jit(lambda f: jax.jacfwd(model(f), argnums=range(7))(*args), static_argnums=0)
    for jc, jp in zip(fwd(F.far_field_rows), fwd(F._far_field_rows_plain)):
        np.testing.assert_allclose(np.asarray(jc), np.asarray(jp), rtol=1e-11, atol=1e-12)


# --- The tracer source with the model's lobes ----------------------------------------------


@pytest.mark.parametrize("section", ["circle", "ellipse", pytest.param("random", marks=pytest.mark.slow)])
def test_lobe_tracer_data_equal_the_model(section):
    """The "lobes" tracer readings (3D tracer paths, NumPy roughness lobes) equal bcsdf_far.

    Both compute sum_p M_p (1/2) int A_p D dh with the same lobes; the tracer's A_p and exit
    azimuths are exact, its h-rule (1024 midpoints) converges as n^-1.5 where total internal
    reflection sets in; the model is evaluated with the 4096-node reference rule (circle,
    ellipse) or 512 nodes and 64 orientations (random, the tracer's own orientation count,
    on the directions turned to the detector's azimuth 0 as the tracer places them).
    """
    g = S.scan_geometry(theta_i_deg=(-30.0,), n_phi=10, n_theta=4, rotations_deg=(0.0, 50.0))
    d = S.add_noise(np.ones((g["theta_i"].size, 3)), geometry=g)
    if section == "circle":
        cs, tol = hairjax.Circle(), 1e-5
        model = _far(TRUTH, d.wo, d.wi, azimuthal="reference")
    elif section == "ellipse":
        cs, tol = _ellipse(), 3e-4
        turned = hairjax.Ellipse(cs.a, cs.b, cs.rotation + jnp.asarray(g["rotation"]))
        model = _far(TRUTH, d.wo, d.wi, azimuthal="reference", cross_section=turned)
    else:
        cs, tol = _ellipse(rotation_deg=None), 3e-4
        phi_o = np.asarray(d.phi_o)
        model = _far(
            TRUTH,
            _turned(d.wo, -phi_o),
            _turned(d.wi, -phi_o),
            order=512,
            cross_section=_ellipse(rotation_deg=None, orientations=64),
        )
    traced = lobe_values(TRUTH, g, rays=1024, cross_section=cs, orientations=64)
    model = np.asarray(model)
    assert np.max(np.abs(traced - model)) < tol * np.max(model)


@pytest.mark.slow
def test_spread_tracer_marginal_of_an_ellipse_matches_the_model():
    """The "spreads" tracer with an ellipse (aspect 0.7 at 30 deg): its phi-marginal of exit
    densities equals the model's far field with the light as the incident direction.

    As tests/test_simulate.py's circular test (zero mean tilt, 1 deg tilt spread, the
    Gaussian detector, no residual lobe), with the reading turned back into the density of
    exit directions, reading cos(theta_o) H(phi_o) / (cos(theta_i) H(phi_i)), H the half-width
    of the ellipse's shadow: this checks the turn of the directions into the section's axes
    and the width factor of the reading. Remaining differences: the Monte Carlo error (~1 %).
    """
    theta_l, phi_l = math.radians(30.0), math.radians(10.0)
    p = hairjax.HairParams(1.55, (0.4, 0.8, 1.6), 0.3, 0.3, 0.0)
    section = _ellipse()
    n_theta, n_phi = 240, 24
    s = -1.0 + (np.arange(n_theta) + 0.5) * 2.0 / n_theta
    ph = -np.pi + (np.arange(n_phi) + 0.5) * 2.0 * np.pi / n_phi
    ss, pp = np.meshgrid(s, ph, indexing="ij")
    g = {
        "theta_i": np.full(ss.size, theta_l),
        "phi_i": np.full(ss.size, phi_l),
        "theta_o": np.arcsin(ss.ravel()),
        "phi_o": pp.ravel(),
    }
    value, _, _ = S.tracer_values(
        p, g, aperture_deg=1.0, rays=200_000, p_max=4, tilt_std_deg=1.0, seed=2, cross_section=section
    )
    a, b, r = float(section.a), float(section.b), float(section.rotation)
    width = lambda phi: np.sqrt((a * np.sin(phi - r)) ** 2 + (b * np.cos(phi - r)) ** 2)  # noqa: E731
    factor = np.cos(g["theta_o"]) * width(g["phi_o"]) / (math.cos(theta_l) * width(phi_l))
    tracer = (value * factor[:, None]).reshape(ss.shape + (3,)).sum(0) * (2.0 / n_theta)
    s_grid = -1.0 + (np.arange(200) + 0.5) * 2.0 / 200
    wd = hairjax.io.direction(
        jnp.asarray(np.arcsin(s_grid))[:, None] + jnp.zeros((1, n_phi)),
        jnp.zeros((200, 1)) + jnp.asarray(ph)[None, :],
    )
    wl = hairjax.io.direction(jnp.full(wd.shape[:-1], theta_l), jnp.full(wd.shape[:-1], phi_l))
    f = hairjax.bcsdf_far(
        p, wl, wd, detector="gaussian", order=512, p_max=4, residual=False, cross_section=section
    )
    model = np.asarray(f).sum(0) * (2.0 / 200)
    assert np.max(np.abs(tracer - model) / model.max(0)) < 0.03


# --- Fits ----------------------------------------------------------------------------------

GEOMETRY = S.scan_geometry(theta_i_deg=(-30.0, 0.0, 30.0), n_phi=24, n_theta=12)


def _model_data(section, seed=3, geometry=GEOMETRY):
    """2 % noise: the fits below run at order 256, whose quadrature error for this ellipse (0.4 %
    rms, docs/fitting.md §3) the verdict would flag against 1 % noise."""
    clean = S.model_values(TRUTH, geometry, aperture_deg=0.0, order=1024, cross_section=section)
    return S.add_noise(clean, geometry=geometry, scale=2.0, seed=seed, noise_relative=0.02)


def _start(**shape):
    return dict(eta=1.55 * 1.05, sigma_a=[0.5, 1.0, 1.6], beta_m=0.27, beta_n=0.28, alpha_deg=2.0, **shape)


@pytest.mark.slow
def test_elliptical_fit_recovers_the_shape_from_model_data():
    """From bcsdf_far data of the equal-area ellipse (aspect 0.7 at 30 deg, 2 % noise) and no
    initial guess: eta within 0.5 %, aspect within 2 %, rotation within 3 deg, trustworthy."""
    d = _model_data(_ellipse())
    r = hairjax.fit(d, cross_section="ellipse", order=256)
    assert abs(float(r.params.eta) / 1.55 - 1) < 0.005
    assert abs(r.aspect / ASPECT - 1) < 0.02
    assert abs(math.degrees(r.rotation) - ROTATION_DEG) < 3.0
    assert r.trustworthy, r.warnings
    assert r.section.aspect == pytest.approx(r.aspect)


@pytest.mark.slow
def test_canonical_form_and_the_rig_rotation_column():
    """Aspect > 1 at rotation rho is reported as 1 / aspect at rho + 90 deg; a rig rotation
    column (the same fiber at 0 and 60 deg) is added to the fitted mounting rotation."""
    g = S.scan_geometry(theta_i_deg=(-30.0, 30.0), n_phi=24, n_theta=8, rotations_deg=(0.0, 60.0))
    d = _model_data(_ellipse(), geometry=g)
    # A start on the other branch of the parameterisation: aspect 1 / 0.7 at 30 + 90 deg.
    r = hairjax.fit(
        d, _start(aspect=1.0 / 0.75, rotation_deg=115.0), starts=1, cross_section="ellipse", order=256
    )
    assert r.aspect <= 1.0 and abs(r.aspect / ASPECT - 1) < 0.02
    assert abs(math.degrees(r.rotation) - ROTATION_DEG) < 3.0
    d2 = r.to_dict()
    assert d2["cross_section"] == "ellipse" and d2["params"]["rotation_deg"] == pytest.approx(
        math.degrees(r.rotation)
    )


@pytest.mark.slow
def test_the_verdict_tells_a_circular_fit_of_an_elliptical_fiber():
    """Lobe-tracer data of the ellipse (aspect 0.7, 30 deg; 2 % noise and a floor of 0.1 % of the
    peak): the circular fit is not trustworthy (chi^2), the elliptical fit is, with eta within
    1 %, aspect within 2 %, rotation within 3 deg. (The floor: the model's residual lobe of an
    ellipse is approximate, docs/fitting.md §7, up to 20 % off in readings 1e-5 of the peak.)"""
    d = S.simulate(
        TRUTH,
        GEOMETRY,
        source="reference",
        roughness="lobes",
        rays=1024,
        aperture_deg=0.0,
        scale=2.0,
        seed=5,
        noise_relative=0.02,
        noise_additive=1e-3,
        cross_section=_ellipse(),
    )
    circle = hairjax.fit(d)
    assert not circle.trustworthy and any("chi2/dof" in w for w in circle.warnings)
    ellipse = hairjax.fit(d, cross_section="ellipse", order=256)
    assert ellipse.trustworthy, ellipse.warnings
    assert abs(float(ellipse.params.eta) / 1.55 - 1) < 0.01
    assert abs(ellipse.aspect / ASPECT - 1) < 0.02
    assert abs(math.degrees(ellipse.rotation) - ROTATION_DEG) < 3.0
    assert ellipse.chi2 < 0.1 * circle.chi2


@pytest.mark.slow
def test_random_orientation_fit_recovers_the_aspect():
    """Data of the randomly oriented ellipse (bcsdf_far, 64 orientations): the aspect within 3 %."""
    g = S.scan_geometry(theta_i_deg=(-30.0, 30.0), n_phi=24, n_theta=8)
    d = _model_data(_ellipse(rotation_deg=None, orientations=64), geometry=g)
    r = hairjax.fit(d, _start(aspect=0.8), starts=1, cross_section="random", order=128)
    assert r.rotation is None and r.to_dict()["cross_section"] == "random"
    assert abs(r.aspect / ASPECT - 1) < 0.03
    assert abs(float(r.params.eta) / 1.55 - 1) < 0.01


def test_shape_options_are_checked():
    """Unknown sections, shape entries for a section without them, a fixed aspect without a value."""
    d = S.add_noise(np.ones((GEOMETRY["theta_i"].size, 3)), geometry=GEOMETRY)
    with pytest.raises(ValueError, match="cross_section must be one of"):
        hairjax.fit(d, cross_section="square")
    with pytest.raises(ValueError, match="free entries must be among"):
        hairjax.fit(d, free=("eta", "rotation"), init=_start(), cross_section="random")
    with pytest.raises(ValueError, match="init gives aspect, which cross_section='circle' does not have"):
        hairjax.fit(d, init=_start(aspect=0.7))
    with pytest.raises(ValueError, match="parameter 'aspect' is fixed"):
        hairjax.fit(d, free=("eta", "rotation"), init=_start(), cross_section="ellipse")
    with pytest.raises(ValueError, match="init aspect must be finite and in"):
        hairjax.fit(d, init=_start(aspect=-1.0), cross_section="ellipse")
    with pytest.raises(ValueError, match="fit_problem\\(data, cross_section='ellipse'\\)"):
        hairjax.fit(F.fit_problem(d), cross_section="ellipse")


@pytest.mark.slow
def test_circular_fit_ignores_the_rotation_column():
    """A circle is unchanged by turning it: the rotation column changes no value of a circular fit."""
    g = S.scan_geometry(theta_i_deg=(-30.0, 30.0), n_phi=16, n_theta=6)
    d = S.add_noise(S.model_values(TRUTH, g, aperture_deg=0.0), geometry=g, scale=2.0, seed=1)
    turned = hairjax.Measurements(
        d.theta_i,
        d.phi_i,
        d.theta_o,
        d.phi_o,
        d.value,
        d.sigma,
        channels=d.channels,
        rotation=np.linspace(0.0, 1.0, d.num_samples),
    )
    a, b = hairjax.fit(d), hairjax.fit(turned)
    np.testing.assert_array_equal(a.model, b.model)
    assert a.to_dict()["params"] == b.to_dict()["params"] and "aspect" not in a.to_dict()["params"]


# --- CSV, result files, export -------------------------------------------------------------

HEADER = "theta_i,phi_i,theta_o,phi_o,rotation_deg,value_r,sigma_r\n"


def test_csv_rotation_column_round_trip(tmp_path):
    """rotation_deg is read in degrees into Measurements.rotation (radians) and written back."""
    g = S.scan_geometry(theta_i_deg=(20.0,), n_phi=4, n_theta=2, rotations_deg=(0.0, 35.0, -120.5))
    d = S.add_noise(np.ones((g["theta_i"].size, 2)), geometry=g, channels=("r", "g"))
    path = tmp_path / "rot.csv"
    io.write_measurements(path, d)
    assert (
        path.read_text().splitlines()[0]
        == "theta_i,phi_i,theta_o,phi_o,rotation_deg,value_r,value_g,sigma_r,sigma_g"
    )
    back = io.read_measurements(path)
    np.testing.assert_allclose(np.asarray(back.rotation), g["rotation"], rtol=0, atol=1e-14)
    assert io.read_measurements(path).take([0, 2]).rotation.shape == (2,)
    plain = io.parse_measurements("theta_i,phi_i,theta_o,phi_o,value_r\n1,2,3,4,5\n")
    assert plain.rotation is None


@pytest.mark.parametrize(
    "text, messages",
    [
        (HEADER + "10,0,-10,170,abc,0.5,0.01\n", ["line 2, column 5 'rotation_deg': 'abc' is not a number"]),
        (
            "# c\n" + HEADER + "10,0,-10,170,0,0.5,0.01\n10,0,-10,170,inf,0.5,0.01\n",
            ["line 4, column 5 'rotation_deg': inf is not finite"],
        ),
        (
            HEADER.replace("rotation_deg", "rotation_deg,rotation_deg") + "1,2,3,4,5,6,7,8\n",
            ["column 6 'rotation_deg' repeats column 5"],
        ),
        (
            HEADER.replace("rotation_deg", "rotation") + "1,2,3,4,5,6,7\n",
            ["column 5 'rotation' is not one of"],
        ),
    ],
)
def test_csv_rotation_column_errors_name_line_and_column(text, messages):
    with pytest.raises(io.MeasurementFileError) as e:
        io.parse_measurements(text, source="f.csv")
    for m in messages:
        assert m in str(e.value)


ELLIPSE_RESULT = {
    "cross_section": "ellipse",
    "params": {
        "eta": 1.55,
        "sigma_a": [0.5, 0.9, 1.7],
        "beta_m": 0.25,
        "beta_n": 0.3,
        "alpha_deg": 2.5,
        "scale": 2.0,
        "aspect": 0.7,
        "rotation_deg": 30.0,
    },
    "channels": ["r", "g", "b"],
}


def test_result_file_with_the_shape_round_trip(tmp_path):
    """A result with an elliptical section is written and read back with its section; bad shapes are named."""
    path = tmp_path / "r.json"
    io.write_result(path, ELLIPSE_RESULT)
    back = io.read_result(path)
    p = io.result_params(back)
    assert p["aspect"] == 0.7 and p["rotation_deg"] == 30.0
    e = io.section_from_result(back)
    assert float(e.a * e.b) == pytest.approx(1.0) and float(e.aspect) == pytest.approx(0.7)
    assert float(e.rotation) == pytest.approx(math.radians(30.0))
    random = dict(ELLIPSE_RESULT, cross_section="random")
    random["params"] = {k: v for k, v in ELLIPSE_RESULT["params"].items() if k != "rotation_deg"}
    assert io.section_from_result(random).random_orientation
    assert isinstance(io.section_from_result({"params": ELLIPSE_RESULT["params"]}), hairjax.Circle)
    bad = dict(ELLIPSE_RESULT, params={**ELLIPSE_RESULT["params"], "aspect": 0.0})
    del bad["params"]["rotation_deg"]
    with pytest.raises(io.MeasurementFileError) as err:
        io.check_result(bad)
    assert "params.aspect must be finite and in (0, inf)" in str(err.value)
    assert "params.rotation_deg is missing" in str(err.value)
    with pytest.raises(io.MeasurementFileError, match="cross_section must be one of"):
        io.check_result(dict(ELLIPSE_RESULT, cross_section="oval"))
    # A fit may start from it (hairjax fit --init RESULT.json).
    assert set(io.START_KEYS) >= {"aspect", "rotation_deg"}


def test_export_warns_that_circle_only_renderers_drop_the_section(tmp_path, capsys):
    """pbrt and Mitsuba exports of an elliptical result warn (Python warning; the CLI on stderr);
    a circular result exports without a warning."""
    for fn in (export.to_pbrt, export.to_mitsuba):
        with pytest.warns(UserWarning, match="cross-section \\(ellipse\\) is dropped"):
            fn(ELLIPSE_RESULT)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            fn({k: v for k, v in ELLIPSE_RESULT.items() if k != "cross_section"})
    path = tmp_path / "r.json"
    io.write_result(path, ELLIPSE_RESULT)
    assert cli.main(["--quiet", "export", str(path), "--to", "mitsuba"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["type"] == "hair"
    assert "hairjax export: warning: the fitted cross-section (ellipse) is dropped" in out.err


@pytest.mark.slow
def test_cli_simulate_fit_export_of_an_elliptical_fiber(tmp_path, capsys, monkeypatch):
    """hairjax simulate --aspect/--rotation-deg/--rotations writes the rotation column and the truth;
    hairjax fit --cross-section ellipse writes the shape; export to pbrt warns on stderr."""
    monkeypatch.setenv("HAIRJAX_CACHE", jax.config.jax_compilation_cache_dir or "off")
    csv, res = tmp_path / "d.csv", tmp_path / "r.json"
    assert (
        cli.main(
            [
                "--quiet",
                "simulate",
                "--out",
                str(csv),
                "--source",
                "reference",
                "--roughness",
                "lobes",
                "--rays",
                "512",
                "--aspect",
                "0.7",
                "--rotation-deg",
                "30",
                "--rotations",
                "0,60",
                "--theta-i=-30,30",
                "--n-phi",
                "16",
                "--n-theta",
                "6",
                "--scale",
                "2",
            ]
        )
        == 0
    )
    text = csv.read_text()
    assert (
        '"cross_section": "ellipse", "aspect": 0.7, "rotation_deg": 30.0' in text and ",rotation_deg," in text
    )
    assert (
        cli.main(
            [
                "--quiet",
                "fit",
                str(csv),
                "--out",
                str(res),
                "--cross-section",
                "ellipse",
                "--order",
                "128",
                "--init",
                "aspect=0.75,rotation_deg=33",
                "--starts",
                "2",
            ]
        )
        == 0
    )
    assert "rotation (deg)" in capsys.readouterr().out
    r = json.loads(res.read_text())
    assert r["cross_section"] == "ellipse" and abs(r["params"]["aspect"] / 0.7 - 1) < 0.03
    assert abs(r["params"]["rotation_deg"] - 30.0) < 3.0 and r["stderr"]["rotation_deg"] > 0
    assert cli.main(["--quiet", "export", str(res), "--to", "pbrt"]) == 0
    out = capsys.readouterr()
    assert out.out.startswith('Material "hair"') and "cross-section (ellipse) is dropped" in out.err


def test_optimality_is_verified_on_the_model():
    """hairjax._fit._result.verified_optimality on costs whose optimum is known in closed form:
    a quadratic with its minimum at the full Gauss-Newton step keeps the predicted distance;
    one with its minimum a quarter of the way keeps a quarter of it; a cost that rises in every
    direction (the predicted optimum is not the model's) gives 0."""
    from hairjax._fit._result import verified_optimality

    z, step = np.array([0.3, -1.0]), np.array([2e-3, -1e-3])

    def quadratic(minimum):
        return lambda zs: 0.5 * np.sum((zs - minimum) ** 2, axis=-1) * 1e6

    cost = float(quadratic(z + step)(z[None])[0])
    assert verified_optimality(0.8, step, z, cost, quadratic(z + step)) == pytest.approx(0.8)
    cost = float(quadratic(z + 0.25 * step)(z[None])[0])
    assert verified_optimality(0.8, step, z, cost, quadratic(z + 0.25 * step)) == pytest.approx(0.2)
    assert verified_optimality(0.8, step, z, 0.0, lambda zs: 1.0 + np.sum(zs**2, axis=-1)) == 0.0
