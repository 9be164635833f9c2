"""The fit pipeline in JAX: screen, solve from every start, pick the best (vmappable)."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._layout import FitProblem, subsample
from ._parameters import ParameterVector
from ._screen import screened_starts
from ._solve import ModelOptions, diagnostics, full_z, linear_scale, quadrature_chi2, solve


class CoreOutcome(NamedTuple):
    """What :func:`fit_core` returns (arrays; batched along a leading axis by ``fit_batch``).

    Fields: the final solve's free and full z, steps, optimistix result code and cost; J^T J
    and J^T r of the robust residual in z; the plain chi^2, normalised residuals and model
    readings (N, C) in the data's order; the physical parameters and their Jacobian in the free
    z (for the delta method); per stage-1 start its cost, final z, result code and steps; the
    screening costs of the grid starts; the number of readings in the subsample; for an
    elliptical section the quadrature error in chi^2 (:func:`._solve.quadrature_chi2`; 0 for
    the circle, whose smooth integrand the verdict checks by its rule of thumb).
    """

    z_free: jnp.ndarray
    z_full: jnp.ndarray
    steps: jnp.ndarray
    result: jnp.ndarray
    cost: jnp.ndarray
    jtj: jnp.ndarray
    jtr: jnp.ndarray
    chi2: jnp.ndarray
    residual: jnp.ndarray
    model: jnp.ndarray
    phys_jac: dict
    phys: dict
    start_costs: jnp.ndarray
    start_values: jnp.ndarray
    start_results: jnp.ndarray
    start_steps: jnp.ndarray
    screen_cost: jnp.ndarray
    sub_readings: jnp.ndarray
    quadrature_chi2: jnp.ndarray


class FitSettings(eqx.Module):
    """The static settings of one fit: parameter vector, model options (full and screening), solver."""

    spec: ParameterVector
    opts: ModelOptions
    screen_opts: ModelOptions
    solver: str = eqx.field(static=True)
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    use_init: bool = eqx.field(static=True)
    init_scale: bool = eqx.field(static=True)  # the start's scale is to be solved linearly
    n_screen: int = eqx.field(static=True)
    screen_samples: int = eqx.field(static=True)


def fit_core(problem: FitProblem, z_start, cfg: FitSettings) -> CoreOutcome:
    """Screen, solve from every start, pick the best; all in JAX (vmappable over problems)."""
    import optimistix as optx  # on first use: importing it costs ~0.1 s

    spec = cfg.spec
    dtype = problem.value.dtype
    g = spec.groups
    starts = []
    if cfg.use_init:
        z0 = z_start
        if cfg.init_scale:
            z0 = z0.at[g["scale"][0]].set(jnp.log(linear_scale(problem, z0, spec, cfg.opts)))
        starts.append(z0[None])
    screen_cost = jnp.zeros((0,), dtype)
    if cfg.n_screen > 0:
        z, screen_cost = screened_starts(
            problem, z_start, spec, cfg.screen_opts, n_screen=cfg.n_screen, screen_samples=cfg.screen_samples
        )
        starts.append(z)
    z_starts = jnp.concatenate(starts, axis=0)
    free_idx = np.asarray(spec.free_index)
    adj = optx.ImplicitAdjoint()
    # Stage 1: every start on the subsample with the cheaper quadrature; stage 2: the best one
    # on all the data.
    sub = subsample(problem, cfg.screen_samples)
    s_opts = cfg.screen_opts

    # Stage 1 only has to reach the basin: 100x looser tolerances (stage 2 converges fully).
    def one(z0):
        return solve(
            sub,
            z0[free_idx],
            z_start,
            spec,
            s_opts,
            cfg.solver,
            100 * cfg.rtol,
            100 * cfg.atol,  # noqa: E731
            cfg.max_steps,
            adj,
        )

    # lax.map, not vmap: the starts run one by one (docs/performance.md, Performance
    # invariants: "fit starts in lax.map").
    stage1 = jax.lax.map(one, z_starts)
    best1 = jnp.argmin(jnp.where(jnp.isfinite(stage1.cost), stage1.cost, jnp.inf))
    final = solve(
        problem,
        stage1.z_free[best1],
        z_start,
        spec,
        cfg.opts,
        cfg.solver,
        cfg.rtol,
        cfg.atol,
        cfg.max_steps,
        adj,
        with_jacobian=True,
        curvature=100.0,
    )
    jtj, jtr, chi2, r_plain, phys_jac, phys, model = diagnostics(
        problem, final.z_free, z_start, spec, cfg.opts, final.residual, final.jacobian
    )
    z_full = full_z(final.z_free, z_start, spec)
    q_chi2 = (
        jnp.zeros((), dtype) if spec.section == "circle" else quadrature_chi2(problem, z_full, spec, cfg.opts)
    )
    return CoreOutcome(
        z_free=final.z_free,
        z_full=z_full,
        steps=final.steps,
        result=final.result,
        cost=final.cost,
        jtj=jtj,
        jtr=jtr,
        chi2=chi2,
        residual=problem.to_samples(r_plain),
        model=problem.to_samples(model),
        phys_jac=phys_jac,
        phys=phys,
        start_costs=stage1.cost,
        start_values=stage1.z_free,
        start_results=stage1.result,
        start_steps=stage1.steps,
        screen_cost=screen_cost,
        sub_readings=jnp.sum(sub.weight > 0),
        quadrature_chi2=q_chi2,
    )


fit_core_jit = eqx.filter_jit(fit_core)
fit_core_batch = eqx.filter_jit(jax.vmap(fit_core, in_axes=(0, None, None)))
