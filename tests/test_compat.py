"""hairjax.compat against the peers' own numbers.

- pbrt-v3: its ``Hair.Values`` table (``tests/data/pbrt-v3-hair-values.csv``, described in
  ``tests/data/README.md``): 140 evaluations of pbrt-v3's float32 ``HairBSDF`` (eta = 1.55,
  alpha = 0, grey sigma_a) of f, Pdf and Sample_f, which pbrt's test checked to 1e-5.
- Mitsuba 3: the installed ``hair`` plugin through ``tests/peers.py`` (float32, in a child
  process), skipped with the reason and the install hint when it is missing or cannot run
  (the ``mitsuba_llvm`` fixture, tests/conftest.py).
"""

import functools
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import peers
import pytest

import hairjax
from hairjax import compat

_HERE = Path(__file__).resolve().parent
_CSV_NAME = "pbrt-v3-hair-values.csv"
_CSV_CANDIDATES = [
    Path(os.environ["HAIRJAX_PBRT_CSV"]) if "HAIRJAX_PBRT_CSV" in os.environ else None,
    _HERE / "data" / _CSV_NAME,
    _HERE.parent / "hairjax" / "data" / _CSV_NAME,
    _HERE.parent / "shared" / "data" / _CSV_NAME,
    _HERE.parent.parent / "shared" / "data" / _CSV_NAME,
]
CSV_PATH = next((p for p in _CSV_CANDIDATES if p is not None and p.is_file()), None)
needs_csv = pytest.mark.skipif(CSV_PATH is None, reason=f"{_CSV_NAME} not found (set HAIRJAX_PBRT_CSV)")
needs_mitsuba = pytest.mark.usefixtures("mitsuba_llvm")

mitsuba_eval = jax.jit(compat.mitsuba_eval, static_argnames="bessel")


def _relative(a, b):
    return np.abs(np.asarray(a, np.float64) / np.asarray(b, np.float64) - 1.0)


@pytest.fixture(scope="module")
def pbrt_table():
    """The CSV as arrays, with every input in pbrt's float32 values (printed with 9 digits)."""
    d = np.genfromtxt(CSV_PATH, delimiter=",", names=True)
    vec = lambda k: np.stack([d[f"{k}_x"], d[f"{k}_y"], d[f"{k}_z"]], axis=-1)  # noqa: E731
    return {
        "params": dict(
            eta=1.55, sigma_a=d["sigma_a"][:, None], beta_m=d["beta_m"], beta_n=d["beta_n"], alpha=0.0
        ),
        "h": d["h"],
        "wo": vec("wo"),
        "wi": vec("wi"),
        # pbrt's u is a float32; its demux depends on every bit, so round-trip through float32.
        "u2": np.stack([d["u0"], d["u1"]], axis=-1).astype(np.float32),
        "f": d["f"],
        "pdf": d["pdf"],
        "sampled_wi": vec("sampled_wi"),
        "sampled_f": d["sampled_f"],
        "sampled_pdf": d["sampled_pdf"],
    }


def _params(table, dtype):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), hairjax.HairParams(**table["params"]))


def _pbrt_outputs(params, wo, wi, h, u2, *, checks):
    """What the pbrt tests compare, in one compiled function per dtype (compiles dominate)."""
    sampled_wi, sampled_f, sampled_pdf = compat.pbrt_sample_f(params, wo, h, u2, bessel="pbrt")
    out = {
        "f": compat.pbrt_f(params, wo, wi, h, bessel="pbrt")[:, 0],
        "pdf": compat.pbrt_pdf(params, wo, wi, h, bessel="pbrt"),
        "sampled_wi": sampled_wi,
        "sampled_f": sampled_f[:, 0],
        "sampled_pdf": sampled_pdf,
    }
    if checks:
        out["f_exact"] = compat.pbrt_f(params, wo, wi, h, bessel="exact")[:, 0]
        out["pdf_at_sampled_wi"] = compat.pbrt_pdf(params, wo, sampled_wi, h, bessel="pbrt")
    return out


@pytest.fixture(scope="module")
def pbrt_ours(pbrt_table):
    """_pbrt_outputs of the table's rows per dtype ("float32": computed in float32 as pbrt was)."""
    t = pbrt_table
    out = {}
    for dtype in ("float32", "float64"):
        args = [jnp.asarray(t[k], dtype) for k in ("wo", "wi", "h", "u2")]  # u2: float32 values, widened
        fn = jax.jit(functools.partial(_pbrt_outputs, checks=(dtype == "float64")))
        out[dtype] = fn(_params(t, dtype), *args)
    return out


@needs_csv
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_pbrt_f_and_pdf_match_pbrt_table(pbrt_table, pbrt_ours, dtype):
    """f and Pdf of all 140 rows of pbrt-v3's value table, bessel="pbrt", to 1e-5 relative.

    Expected values: columns f and pdf of pbrt-v3-hair-values.csv (pbrt-v3 ``Hair.Values``,
    commit 905ce07). Measured: f max 5.4e-6, median 3.3e-7; pdf max 5.6e-6, median 2.9e-7
    (float64); float32 max 4.1e-6 (f), 3.9e-6 (pdf).
    """
    ours = pbrt_ours[dtype]
    assert ours["f"].shape == (140,) and ours["f"].dtype == jnp.dtype(dtype)
    assert _relative(ours["f"], pbrt_table["f"]).max() < 1e-5
    assert _relative(ours["pdf"], pbrt_table["pdf"]).max() < 1e-5


@needs_csv
def test_pbrt_exact_bessel_differs_from_pbrt_by_under_two_percent(pbrt_table, pbrt_ours):
    """With the exact I0 the same rows move by up to ~0.5 % (docs/models.md, "The I0 approximations of pbrt and Mitsuba": pbrt's
    series and halved asymptotic correction put f up to ~2 % off); the lower bound checks
    that ``bessel`` is not ignored. Expected values: column f of the table."""
    r = _relative(pbrt_ours["float64"]["f_exact"], pbrt_table["f"])
    assert 1e-4 < r.max() < 0.02


@needs_csv
def test_pbrt_sample_f_matches_pbrt_table_float32(pbrt_table, pbrt_ours):
    """Sample_f of all 140 rows, computed in float32 as pbrt was.

    Expected values: columns sampled_wi_*, sampled_f, sampled_pdf of pbrt-v3-hair-values.csv,
    from Sample_f(wo, (u0, u1)). Measured (float32): wi max abs 1.3e-6 (median 6e-8); pdf max
    7.3e-6 (median 1.6e-7); f max 3.5e-5 (median 3.2e-7), above 1e-5 only in rows 19, 85 and
    122, whose sampled wi is nearly tangent to the surface (|wi.z| = 0.024, 0.018, 0.009):
    f divides by |wi.z|, which multiplies float32 rounding of wi.z by 1 / |wi.z|.
    """
    t, ours = pbrt_table, pbrt_ours["float32"]
    assert ours["sampled_wi"].dtype == ours["sampled_f"].dtype == ours["sampled_pdf"].dtype == jnp.float32
    assert np.abs(np.asarray(ours["sampled_wi"], np.float64) - t["sampled_wi"]).max() < 5e-6
    r_f = _relative(ours["sampled_f"], t["sampled_f"])
    r_pdf = _relative(ours["sampled_pdf"], t["sampled_pdf"])
    assert r_pdf.max() < 2e-5 and np.median(r_pdf) < 1e-6
    assert r_f.max() < 1e-4 and np.median(r_f) < 1e-6
    grazing = np.abs(t["sampled_wi"][:, 2]) < 0.03
    assert r_f[~grazing].max() < 1e-5


@needs_csv
def test_pbrt_sample_f_matches_pbrt_table_float64(pbrt_table, pbrt_ours):
    """The same in float64: pbrt's own float32 rounding then shows in a few sensitive rows.

    Expected values as above. Measured (float64): wi max abs 1.4e-5 (row 65, median 1.1e-7);
    f max 4.7e-5, median 4.6e-7, above 1e-5 in 5 rows (the three grazing ones above, 65, 91);
    pdf max 5.7e-5 (row 65 the only one above 1e-5). Row 65 samples the far tail of the
    logistic (demuxed u = 0.9988), where pbrt's float32 rounding of 1 / y - 1 is amplified;
    the float32 run above lands on pbrt's value there.
    """
    t, ours = pbrt_table, pbrt_ours["float64"]
    assert np.abs(np.asarray(ours["sampled_wi"]) - t["sampled_wi"]).max() < 3e-5
    r_f = _relative(ours["sampled_f"], t["sampled_f"])
    r_pdf = _relative(ours["sampled_pdf"], t["sampled_pdf"])
    assert r_f.max() < 1e-4 and np.median(r_f) < 1e-6 and (r_f > 1e-5).sum() <= 7
    assert r_pdf.max() < 1e-4 and np.median(r_pdf) < 1e-6 and (r_pdf > 1e-5).sum() <= 2


@needs_csv
def test_pbrt_sample_f_pdf_is_pdf_at_the_sampled_direction(pbrt_ours):
    """Sample_f's pdf (evaluated at the sampled angles, as pbrt does) equals pbrt_pdf(wo, wi)
    recomputed from the returned wi, to rounding (float64), as pbrt's disabled CHECK_NEAR
    expects. Expected values: pbrt_pdf itself."""
    ours = pbrt_ours["float64"]
    np.testing.assert_allclose(ours["sampled_pdf"], ours["pdf_at_sampled_wi"], rtol=1e-9)


def test_demux_float_matches_pbrt_bit_spreading():
    """DemuxFloat spreads the even / odd bits of floor(f 2^32) into two 16-bit uniforms.

    Expected values: worked by hand from pbrt-v3's definition. f = 0.5 -> v = 2^31 (bit 31,
    odd) -> (0, 2^15 / 2^16 = 0.5); f = 2^-32 -> v = 1 (bit 0, even) -> (2^-16, 0);
    f = 3 * 2^-32 -> v = 0b11 -> (2^-16, 2^-16); f = 1 - 2^-24 (largest float32 < 1) ->
    v = 2^32 - 2^8, all bits from 8 up -> (1 - 2^-12, 1 - 2^-12).
    """
    f = np.array([0.5, 2.0**-32, 3 * 2.0**-32, 1 - 2.0**-24], np.float64)
    even, odd = compat.demux_float(f)
    np.testing.assert_array_equal(np.asarray(even), [0.0, 2.0**-16, 2.0**-16, 1 - 2.0**-12])
    np.testing.assert_array_equal(np.asarray(odd), [0.5, 0.0, 2.0**-16, 1 - 2.0**-12])
    even32, odd32 = compat.demux_float(f.astype(np.float32))
    assert even32.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(even32), np.asarray(even))
    np.testing.assert_array_equal(np.asarray(odd32), np.asarray(odd))


def test_pbrt_f_divides_by_abs_cos_and_keeps_zero_cos():
    """pbrt_f = bcsdf / |wi.z| for |wi.z| > 0 and = bcsdf at wi.z = 0 (pbrt's ``f``); and with
    bessel="exact" pbrt_pdf is hairjax.pdf (pbrt's Pdf with the exact lobe is the density).
    Expected values: hairjax.bcsdf and hairjax.pdf at exactly unit float64 directions."""
    params = hairjax.HairParams(sigma_a=(0.3, 0.6, 1.2), beta_m=0.25, beta_n=0.4)
    wo = np.array([0.3, np.sqrt(1 - 0.09), 0.0])
    wi = np.array([[0.2, 0.6, -np.sqrt(1 - 0.4)], [-0.5, np.sqrt(0.75), 0.0]])

    @jax.jit
    def both(params):
        return (
            hairjax.bcsdf(params, wo, wi, 0.4),
            compat.pbrt_f(params, wo, wi, 0.4),
            hairjax.pdf(params, wo, wi, 0.4),
            compat.pbrt_pdf(params, wo, wi, 0.4),
        )

    s, f, pdf, pbrt_pdf = both(params)
    np.testing.assert_allclose(f[0], s[0] / np.sqrt(0.6), rtol=1e-13)
    np.testing.assert_allclose(f[1], s[1], rtol=1e-13)
    np.testing.assert_allclose(pbrt_pdf, pdf, rtol=1e-13)


def test_compat_option_errors():
    """Unknown Bessel modes raise at trace time, naming the option."""
    params = hairjax.HairParams()
    w = np.array([0.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="bessel"):
        compat.pbrt_f(params, w, w, 0.0, bessel="mitsuba")
    with pytest.raises(ValueError, match="bessel"):
        compat.mitsuba_eval(params, w, w, bessel="pbrt")
    with pytest.raises(ValueError, match="u2"):
        compat.pbrt_sample_f(params, w, 0.0, np.zeros(3))


# ----------------------------------------------------------------------------
# Mitsuba 3
# ----------------------------------------------------------------------------
MITSUBA_CASES = [
    dict(eta=1.55, sigma_a=(0.2, 0.4, 0.8), beta_m=0.3, beta_n=0.3, alpha_deg=2.0),
    dict(eta=1.55, sigma_a=(0.05, 0.1, 0.2), beta_m=0.1, beta_n=0.05, alpha_deg=-3.0),
    dict(eta=1.33, sigma_a=(1.0, 2.0, 3.0), beta_m=0.7, beta_n=0.9, alpha_deg=5.0),
    dict(eta=1.8, sigma_a=(0.5, 0.5, 0.5), beta_m=0.05, beta_n=0.15, alpha_deg=0.0),
    dict(eta=1.55, sigma_a=(0.0, 0.3, 3.0), beta_m=0.5, beta_n=0.02, alpha_deg=10.0),
]


def _mitsuba_params(case):
    return hairjax.HairParams.from_degrees(**case)


def _random_pairs(seed, n):
    """Unit directions on the whole sphere (both signs of wi.z), exactly float32 as Mitsuba sees them."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(2, n, 3))
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    w = w.astype(np.float32).astype(np.float64)
    return w[0], w[1]


@needs_mitsuba
@pytest.mark.parametrize("case", range(len(MITSUBA_CASES)))
def test_mitsuba_eval_matches_mitsuba(case):
    """2000 random (wi, wo) pairs on the whole sphere per parameter set, incl. tilt of both
    signs and beta_n down to 0.02: mitsuba_eval(bessel="mitsuba") vs Mitsuba 3's eval.

    Expected values: peers.mitsuba_hair_eval (Mitsuba 3 ``hair``, float32). Tolerance follows
    Mitsuba's float32 arithmetic: |ours - mi| <= 2e-3 |mi| + 1e-5 max|mi|, median relative
    error below 1e-4 on values above 1e-3 max|mi|. Measured over the first four sets: relative
    error max 4.5e-4, median 2e-6 .. 3e-5 (beta_m = 0.05, where Mitsuba's cancellation of
    kappa ~ 680 in float32 dominates).
    """
    kw = MITSUBA_CASES[case]
    wi, wo = _random_pairs(100 + case, 2000)
    ref = peers.mitsuba_hair_eval(wi, wo, **kw)
    ours = np.asarray(mitsuba_eval(_mitsuba_params(kw), wi, wo, bessel="mitsuba"))
    assert ours.shape == ref.shape == (2000, 3)
    scale = np.abs(ref).max()
    assert np.all(np.abs(ours - ref) <= 2e-3 * np.abs(ref) + 1e-5 * scale)
    big = np.abs(ref) > 1e-3 * scale
    assert np.median(np.abs(ours[big] / ref[big] - 1)) < 1e-4


@needs_mitsuba
def test_mitsuba_gamma_i_quirk_matters():
    """For viewers with wi.z < 0 Mitsuba's gamma_i = atan2(-wi.x, wi.z) is not asin(h); the
    shift is needed: without it (plain bcsdf at Mitsuba's h) those rows disagree by O(1),
    while rows with wi.z > 0 agree. Expected values: peers.mitsuba_hair_eval."""
    kw = MITSUBA_CASES[0]
    wi, wo = _random_pairs(100, 2000)
    ref = peers.mitsuba_hair_eval(wi, wo, **kw)
    h = -wi[:, 0] / np.sqrt(wi[:, 0] ** 2 + wi[:, 2] ** 2)
    bcsdf = jax.jit(hairjax.bcsdf, static_argnames="longitudinal")
    plain = np.asarray(
        bcsdf(_mitsuba_params(kw), wi[:, [1, 0, 2]], wo[:, [1, 0, 2]], h, longitudinal="mitsuba")
    )
    err = np.abs(plain - ref).max(axis=-1) / np.abs(ref).max()
    assert err[wi[:, 2] > 0].max() < 1e-4
    assert err[wi[:, 2] < 0].max() > 0.1


@pytest.mark.parametrize("case", range(len(MITSUBA_CASES)))
def test_mitsuba_exact_bessel_within_two_percent(case):
    """bessel="exact" (d'Eon's lobe, exact I0) vs "mitsuba" (11-term series, halved asymptotic
    correction): at most 2 % apart (docs/models.md, "The I0 approximations of pbrt and Mitsuba"). Measured: max 0.55 %."""
    kw = MITSUBA_CASES[case]
    wi, wo = _random_pairs(100 + case, 2000)
    params = _mitsuba_params(kw)
    exact = np.asarray(mitsuba_eval(params, wi, wo, bessel="exact"))
    mitsuba = np.asarray(mitsuba_eval(params, wi, wo, bessel="mitsuba"))
    big = mitsuba > 1e-6 * np.abs(mitsuba).max()
    assert np.abs(exact[big] / mitsuba[big] - 1).max() < 0.02


def _sum_eval(params, wi, wo):
    return jnp.sum(compat.mitsuba_eval(params, wi, wo, bessel="mitsuba"))


_grad_sum_eval = jax.jit(jax.grad(_sum_eval))
LOW_BETA_N = (0.01, 0.05, 0.1)
GRAD_BASE = dict(eta=1.55, sigma_a=(0.2, 0.4, 0.8), beta_m=0.2, alpha_deg=2.0)


@pytest.mark.parametrize("dtype", ["float32", pytest.param("float64", marks=pytest.mark.slow)])
def test_mitsuba_eval_gradients_finite_at_low_beta_n(dtype):
    """d(sum eval)/d(params) is finite and nonzero for beta_n in {0.01, 0.05, 0.1}, in float32
    and float64, including the axial viewers wi = +-y (h and gamma_i undefined, taken as 0).
    docs/stability.md item 9: the logistic normaliser must not overflow there."""
    wi, wo = _random_pairs(11, 256)
    wi[:2] = [[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]
    wi, wo = jnp.asarray(wi, dtype), jnp.asarray(wo, dtype)
    for beta_n in LOW_BETA_N:
        params = jax.tree_util.tree_map(
            lambda x: jnp.asarray(x, dtype), _mitsuba_params(dict(GRAD_BASE, beta_n=beta_n))
        )
        g = _grad_sum_eval(params, wi, wo)
        for leaf in jax.tree_util.tree_leaves(g):
            assert leaf.dtype == jnp.dtype(dtype)
            assert np.all(np.isfinite(np.asarray(leaf))), (beta_n, g)
        assert np.abs(float(g.beta_n)) > 0


@pytest.mark.slow
@needs_mitsuba
def test_mitsuba_gradients_against_mitsuba_autodiff():
    """Gradients of sum(eval) w.r.t. every parameter vs Mitsuba's own Dr.Jit AD
    (peers.mitsuba_hair_grad, float32) at beta_n in {0.01, 0.05, 0.1}.

    docs/stability.md item 9 says Mitsuba's beta_n gradient is NaN for beta_n <= 0.14;
    the installed Mitsuba 3.9.1 / Dr.Jit 1.5.0 gives finite, correct gradients there on these
    inputs (it agrees with central differences of its own eval). The contrast is kept: where
    Mitsuba's gradient is NaN ours must still be finite; where it is finite the two agree.
    Measured: relative difference at most 2.7e-4 (beta_n at 0.05), 4e-5 elsewhere.
    """
    wi, wo = _random_pairs(11, 256)
    for beta_n in LOW_BETA_N:
        ours = _grad_sum_eval(_mitsuba_params(dict(GRAD_BASE, beta_n=beta_n)), wi, wo)
        theirs = peers.mitsuba_hair_grad(wi, wo, beta_n=beta_n, **GRAD_BASE)
        for name in ("eta", "sigma_a", "beta_m", "beta_n", "alpha"):
            ours_g = np.asarray(getattr(ours, name))
            assert np.all(np.isfinite(ours_g))
            if np.any(np.isnan(theirs[name])):  # the documented Mitsuba failure: nothing to compare
                continue
            np.testing.assert_allclose(ours_g, theirs[name], rtol=2e-3, err_msg=f"{name} at beta_n={beta_n}")
