"""hairjax.select_model: the selected configuration meets the target on held-out parameters,
and is cheaper than the default when the scene allows (dark hair: fewer bounces)."""

import numpy as np
import pytest

from hairjax._select import (
    ModelConfig,
    _proxy_cost,
    model_error,
    probe_pairs,
    reference_values,
    sample_params,
    select_model,
)

DARK = dict(sigma_a=((3.0, 5.0, 8.0), (5.0, 8.0, 12.0)), beta_m=(0.2, 0.4), beta_n=(0.2, 0.4))
BLOND = dict(sigma_a=((0.05, 0.1, 0.2), (0.1, 0.2, 0.4)), beta_m=(0.15, 0.3), beta_n=(0.2, 0.4))


def _held_out_error(config, ranges):
    params = sample_params(ranges, 3, seed=99)  # different draws from the same range
    wo, wi, h = probe_pairs(256, seed=7)  # different directions
    refs = reference_values(config.field, params, wo, wi, h)
    return model_error(config, params, wo, wi, h, refs)


@pytest.mark.parametrize("ranges", [DARK, BLOND], ids=["dark", "blond"])
def test_selection_meets_target_on_held_out_parameters(ranges):
    """Expected: the error of the selected configuration against the float64 exact-Bessel
    reference, re-measured on parameters and directions not used in the selection, <= tol."""
    tol = 1e-2
    sel = select_model(tol, params=ranges, samples=3, pairs=128, time_best=1, time_pairs=1 << 12)
    assert sel.error <= 0.5 * tol
    assert _held_out_error(sel.config, ranges) <= tol


def test_dark_hair_needs_fewer_bounces_and_is_cheaper():
    """Dark fibers absorb the higher paths, so fewer explicit lobes meet the target. Cheaper is
    judged by the operation-count model, not by a wall-clock time (speed lives in benchmarks)."""
    sel = select_model(1e-2, params=DARK, samples=3, pairs=128, time_best=1, time_pairs=1 << 12)
    assert sel.config.p_max < sel.default.p_max or not sel.config.residual
    assert _proxy_cost(sel.config) < _proxy_cost(sel.default)


def test_rough_far_field_needs_fewer_nodes():
    """Wide azimuthal lobes are resolved by fewer Gauss-Legendre nodes than the default 64."""
    rough = dict(beta_m=(0.5, 0.7), beta_n=(0.6, 0.8))
    sel = select_model(1e-2, params=rough, field="far", samples=2, pairs=64, time_best=1, time_pairs=1 << 10)
    assert sel.config.order < sel.default.order
    assert _held_out_error(sel.config, rough) <= 1e-2


def test_config_is_callable_and_validates():
    cfg = ModelConfig("near", 2, True, "exact", None, "float32")
    wo, wi, h = probe_pairs(4)
    assert cfg(sample_params({}, 1)[0], wo, wi, h).dtype == np.float32
    with pytest.raises(ValueError):
        select_model(0.0)
    with pytest.raises(ValueError):
        select_model(1e-2, field="sideways")


BROWN = dict(sigma_a=((0.4, 0.7, 1.3), (0.7, 1.1, 2.2)), beta_m=(0.25, 0.4), beta_n=(0.25, 0.45))


def test_far_field_selection_probes_the_low_roughness_corner():
    """Expected: held-out error (reference quadrature, parameters not used in the selection)
    <= tol. Regression: from random draws alone the selection chose 32 nodes for this range
    and missed the tolerance on held-out draws (1.3e-2, experiments/select_examples.py); the
    probe set now includes the range's low-roughness corners, where fixed orders alias."""
    tol = 1e-2
    sel = select_model(tol, params=BROWN, field="far", samples=4, pairs=192, time_best=1, time_pairs=1 << 10)
    assert sel.error <= 0.5 * tol
    assert _held_out_error(sel.config, BROWN) <= tol
