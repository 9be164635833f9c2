"""The library's defaults have no failures anywhere in the valid domain (a modest grid).

A failure (as in ``experiments/stability.py`` and ``docs/stability.md``): a non-finite value,
a non-finite gradient w.r.t. the five parameters (and h), or an error above 1e-2 relative
(floor 1e-3) against the float64 value of the same default model; checked in float32 and
float64, at the edges of every parameter's range: theta_o to +-90 deg, h = +-1, beta down to
0.01 and up to 1, sigma_a from 0 to 1e3, eta from 1.01 to 2.5.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hairjax

TOL, FLOOR = 1e-2, 1e-3

# Parameter corners: each field at both ends of its range, plus the hard combinations
# (smooth, clear, high index: the grazing residual; smooth, clear: TRT caustic at eta' ~ 2).
BASE = dict(eta=1.55, sigma_a=0.5, beta_m=0.3, beta_n=0.3, alpha=math.radians(2.0))
CASES = (
    [BASE]
    + [
        dict(BASE, **{k: v})
        for k, vs in {
            "eta": (1.01, 2.0, 2.5),
            "sigma_a": (0.0, 1e3),
            "beta_m": (0.01, 1.0),
            "beta_n": (0.01, 1.0),
            "alpha": (0.0, math.radians(-8.0)),
        }.items()
        for v in vs
    ]
    + [
        dict(BASE, beta_m=0.01, beta_n=0.01, sigma_a=0.0),
        dict(BASE, beta_m=0.01, beta_n=0.01, sigma_a=0.0, eta=2.5),
        dict(BASE, beta_m=1.0, beta_n=1.0, sigma_a=1e3, eta=1.01),
    ]
)
THETA_O = np.radians([-90.0, -60.0, -5.0, 0.0, 30.0, 89.9, 90.0])
H = np.array([-1.0, -0.7, 0.0, 0.5, 0.999, 1.0])


def _unit(theta, phi):
    return np.stack([np.sin(theta), np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi)], -1)


def _directions():
    """wo on THETA_O; wi on the specular cone, backwards, sideways, grazing and axial."""
    wo, wi = [], []
    for t in THETA_O:
        for ti, ph in [(-t, 0.0), (-t, math.pi), (-t, 2.3), (0.0, 1.0), (math.pi / 2, 0.0), (-1.4, -2.0)]:
            wo.append(_unit(t, 0.0))
            wi.append(_unit(ti, ph))
    return np.array(wo), np.array(wi)


def _params(case, dtype):
    return hairjax.HairParams(
        *(jnp.asarray(case[k], dtype) for k in ("eta", "sigma_a", "beta_m", "beta_n", "alpha"))
    )


def _check(fn, with_h, dtype):
    wo, wi = _directions()
    if with_h:
        wo = np.repeat(wo, len(H), 0)
        wi = np.repeat(wi, len(H), 0)
        h = np.tile(H, len(wo) // len(H))
    else:
        h = np.zeros(len(wo))
    wo32, wi32, h32 = (jnp.asarray(x, dtype) for x in (wo, wi, h))
    value = jax.jit(fn)
    grad = jax.jit(jax.grad(lambda p, a, b, c: fn(p, a, b, c).sum(), argnums=(0, 3)))
    for case in CASES:
        prm = _params(case, dtype)
        v = np.asarray(value(prm, wo32, wi32, h32), np.float64)
        assert np.all(np.isfinite(v)), f"non-finite value at {case}"
        gp, gh = grad(prm, wo32, wi32, h32)
        for name, leaf in zip(("eta", "sigma_a", "beta_m", "beta_n", "alpha"), jax.tree_util.tree_leaves(gp)):
            assert np.all(np.isfinite(np.asarray(leaf))), f"non-finite d/d{name} at {case}"
        if with_h:
            assert np.all(np.isfinite(np.asarray(gh))), f"non-finite d/dh at {case}"
        ref = np.asarray(value(_params(case, jnp.float64), *(jnp.asarray(x) for x in (wo, wi, h))))
        err = np.max(np.abs(v - ref) / np.maximum(np.abs(ref), FLOOR))
        assert err <= TOL, f"{dtype} error {err:.2e} against float64 at {case}"


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_bcsdf_defaults_never_fail(dtype):
    _check(lambda p, wo, wi, h: hairjax.bcsdf(p, wo, wi, h), True, dtype)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_bcsdf_far_defaults_never_fail(dtype):
    _check(lambda p, wo, wi, h: hairjax.bcsdf_far(p, wo, wi), False, dtype)


@pytest.mark.parametrize("section", ["circle", "ellipse"])
def test_far_default_matches_reference(section):
    """The default far field is within 1e-2 of the reference at every case, beta_n = 0.01 included.

    The reference is 256 panels of 16 Gauss-Legendre nodes (4,096 nodes, converged to ~1e-4
    at beta_n = 0.01: tests/test_bcsdf.py::test_reference_is_converged_at_low_roughness); the
    default picks its rule from beta_n (hairjax._farfield.FAR_LEVELS, TRACED_LEVELS), and the
    64-node Gauss rule alone fails this below beta_n ~ 0.2 (docs/stability.md item 8). The
    ellipse is the stability map's, aspect 0.7 at 30 deg.
    """
    wo, wi = _directions()
    wo, wi = jnp.asarray(wo), jnp.asarray(wi)
    cs = hairjax.Circle() if section == "circle" else hairjax.Ellipse(0.7**-0.5, 0.7**0.5, math.radians(30.0))
    far = jax.jit(lambda p, a, b: hairjax.bcsdf_far(p, a, b, cross_section=cs))
    ref = jax.jit(lambda p, a, b: hairjax.bcsdf_far(p, a, b, azimuthal="reference", cross_section=cs))
    for case in CASES if section == "circle" else CASES[:1] + CASES[-3:]:
        prm = _params(case, jnp.float64)
        v, r = np.asarray(far(prm, wo, wi)), np.asarray(ref(prm, wo, wi))
        err = np.max(np.abs(v - r) / np.maximum(np.abs(r), FLOOR))
        assert err <= TOL, f"far-field error {err:.2e} at {case}"
