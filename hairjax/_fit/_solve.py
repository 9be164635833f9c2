"""The fit's residuals and one solve (optimistix least squares)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._cross_section import ORIENTATIONS
from .._thirdparty import result_code
from ._model import far_field_rows
from ._parameters import SHAPE_PARAMETERS

SOLVERS = ("lm", "gn", "dogleg", "bfgs")
LOSSES = ("linear", "huber", "cauchy")


class ModelOptions(eqx.Module):
    """The static options of the fit's model and loss: quadrature order, lobes, loss function,
    cross-section ("circle", "ellipse" or "random") and the random orientation's rule."""

    order: int = eqx.field(static=True)
    p_max: int = eqx.field(static=True)
    longitudinal: str = eqx.field(static=True)
    detector: str = eqx.field(static=True)
    loss: str = eqx.field(static=True)
    loss_scale: float = eqx.field(static=True)
    section: str = eqx.field(static=True, default="circle")
    orientations: int = eqx.field(static=True, default=ORIENTATIONS)

    def refined(self):
        """The same model with twice the quadrature nodes (over h, and over the rotation for the
        random orientation): the measure of the quadrature error (:func:`quadrature_chi2`)."""
        return dataclasses.replace(self, order=2 * self.order, orientations=2 * self.orientations)


def robust(r, loss, c):
    """sign(r) sqrt(rho(r^2)), so that the sum of squares is sum rho(r^2) (scipy's losses)."""
    if loss == "linear":
        return r
    s = r * r
    c2 = c * c
    small = s < 1e-12 * c2
    safe_s = jnp.where(small, 1.0, s)
    if loss == "cauchy":
        ratio = jnp.where(small, 1.0, c2 * jnp.log1p(safe_s / c2) / safe_s)
    else:  # huber
        ratio = jnp.where(s <= c2, 1.0, (2.0 * c * jnp.sqrt(safe_s) - c2) / safe_s)
    return r * jnp.sqrt(ratio)


def full_z(z_free, z_fixed, spec):
    idx = np.asarray(spec.free_index)
    return z_fixed.at[..., idx].set(z_free)


def model(ph, problem, opts):
    """bcsdf_far on the layout, (R, M, C): at the detector, or averaged over the aperture stencil."""
    shape = tuple(ph[k] for k in SHAPE_PARAMETERS[opts.section])

    def f(g):
        return far_field_rows(
            ph["eta"],
            ph["sigma_a"],
            ph["beta_m"],
            ph["beta_n"],
            ph["alpha"],
            g,  # noqa: E731
            opts.order,
            opts.p_max,
            opts.longitudinal,
            opts.detector,
            shape,
            opts.section,
            opts.orientations,
        )

    if problem.stencil is None:
        return f(problem.geometry)
    return jnp.mean(jax.vmap(f)(problem.stencil), axis=0)


def plain_residual(z_free, problem, z_fixed, spec, opts):
    ph = spec.to_physical(full_z(z_free, z_fixed, spec))
    return (ph["scale"] * model(ph, problem, opts) - problem.value) * problem.weight


def residual(z_free, args):
    problem, z_fixed, spec, opts = args
    return robust(plain_residual(z_free, problem, z_fixed, spec, opts), opts.loss, opts.loss_scale)


def _make_solver(solver, rtol, atol):
    import lineax as lx  # lineax and optimistix on first use: importing them costs ~0.1 s
    import optimistix as optx

    # The RMS norm in the termination test: with optimistix's default max norm every one of
    # thousands of residuals must stop moving to atol + rtol |r_k|, which near zero residuals
    # only happens after the trust region has shrunk through rounding noise (~15 wasted steps).
    # The final Gauss-Newton step is reported as ``optimality`` and checked in the verdict.
    # Linear steps by Cholesky of the (damped) normal equations: the parameter count is small
    # and the z-parameterisation keeps J^T J well conditioned (condition ~1e3 for typical
    # scans), so the small normal equations are cheaper than a QR of the tall Jacobian
    # (docs/performance.md, Performance invariants: "fit normal equations").
    kw = dict(rtol=rtol, atol=atol, norm=optx.rms_norm)
    normal = lx.Normal(lx.Cholesky())
    if solver == "lm":
        return optx.LevenbergMarquardt(**kw, linear_solver=normal)
    if solver == "gn":
        return optx.GaussNewton(**kw, linear_solver=normal)
    if solver == "dogleg":
        return optx.Dogleg(**kw, linear_solver=normal)
    if solver == "bfgs":
        return optx.BFGS(**kw)
    raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")


def _residual_scale(problem, n_free, curvature=1.0):
    """A constant c making c^2 J^T J ~ ``curvature``: sqrt(curvature n_free / sum (value / sigma)^2).

    optimistix's LM damps with J^T J + lambda I and starts at lambda = 1; the normalised
    residuals of 1 %-noise readings give J^T J ~ 1e4 per reading, so undamped first steps
    overshoot and ~10 steps are wasted shrinking the trust region. For parameters in log-like
    coordinates d model / dz ~ model, so sum (value / sigma)^2 tracks the size of J^T J.
    ``curvature`` ~1 gives damped first steps (far from the optimum); ~100 nearly undamped
    Gauss-Newton steps (close to it). The minimiser does not depend on c; c is held constant
    (no gradient).
    """
    total = jnp.sum((problem.value * problem.weight) ** 2)
    return jax.lax.stop_gradient(jnp.sqrt(curvature * n_free / jnp.where(total > 0, total, 1.0)))


def _scaled_residual(z_free, args):
    *inner, c = args
    return c * residual(z_free, tuple(inner))


class SolveOutcome(NamedTuple):
    """One optimistix solve: the free entries of z, the steps taken, optimistix's result code,
    the final cost 1/2 sum r^2, the residuals r and their Jacobian in z (or None), unscaled."""

    z_free: jnp.ndarray
    steps: jnp.ndarray
    result: jnp.ndarray
    cost: jnp.ndarray
    residual: jnp.ndarray
    jacobian: jnp.ndarray | None


def solve(
    problem,
    z0_free,
    z_fixed,
    spec,
    opts,
    solver,
    rtol,
    atol,
    max_steps,
    adjoint,
    *,
    with_jacobian=False,
    curvature=1.0,
) -> SolveOutcome:
    """One optimistix solve from ``z0_free``.

    The solver sees the residuals times :func:`_residual_scale`; cost, residual and Jacobian
    are returned unscaled. For the Gauss-Newton family they are taken from the solver's final
    state (its linearisation at the last accepted point), so that they cost neither a new
    evaluation nor a second compiled copy of the Jacobian.
    """
    import optimistix as optx  # on first use: importing it costs ~0.1 s

    nf = z0_free.shape[-1]
    c = _residual_scale(problem, nf, curvature)
    args = (problem, z_fixed, spec, opts, c)
    sol = optx.least_squares(
        _scaled_residual,
        _make_solver(solver, rtol, atol),
        z0_free,
        args=args,
        max_steps=max_steps,
        throw=False,
        adjoint=adjoint,
    )
    f_info = getattr(sol.state, "f_info", None)
    if isinstance(f_info, optx.FunctionInfo.ResidualJac):
        r = f_info.residual / c
        jac = f_info.jac.as_matrix().reshape(-1, nf) / c if with_jacobian else None
    else:
        r = residual(sol.value, args[:-1])
        jac = jax.jacfwd(residual)(sol.value, args[:-1]).reshape(-1, nf) if with_jacobian else None
    return SolveOutcome(
        sol.value, sol.stats["num_steps"], result_code(sol.result), 0.5 * jnp.sum(r * r), r, jac
    )


@eqx.filter_jit
def trial_costs(problem, z_free_trials, z_fixed, spec, opts):
    """The solver's cost 1/2 sum r^2 at each row of ``z_free_trials`` (T, n_free), one program."""

    def cost(z_free):
        return 0.5 * jnp.sum(jnp.square(residual(z_free, (problem, z_fixed, spec, opts))))

    return jax.vmap(cost)(z_free_trials)


def diagnostics(problem, z_free, z_fixed, spec, opts, r, jac):
    """J^T J and J^T r of the (robust) residual in z, plain chi^2, plain residuals, the fitted model."""
    r_plain = r if opts.loss == "linear" else plain_residual(z_free, problem, z_fixed, spec, opts)
    jtj = jac.T @ jac
    jtr = jac.T @ r.reshape(-1)
    chi2 = jnp.sum(r_plain * r_plain)
    # Jacobian of the physical parameters in z (for the delta method).
    phys_jac = jax.jacfwd(lambda zf: spec.to_physical(full_z(zf, z_fixed, spec)))(z_free)
    phys = spec.to_physical(full_z(z_free, z_fixed, spec))
    w = problem.weight
    model = problem.value + r_plain / jnp.where(w > 0, w, 1.0)
    return jtj, jtr, chi2, r_plain, phys_jac, phys, model


def quadrature_chi2(problem, z_full, spec, opts):
    """sum ((m_refined - m) / sigma)^2 at z: the model's quadrature error in the readings' noise.

    The traced far field of an elliptical section converges slowly in the order (its A_p have
    square-root kinks where total internal reflection sets in; docs/fitting.md §3), so the
    fit measures the error against the refined rule (:meth:`ModelOptions.refined`) instead of
    trusting a rule of thumb.
    """
    ph = spec.to_physical(z_full)
    diff = ph["scale"] * (model(ph, problem, opts.refined()) - model(ph, problem, opts)) * problem.weight
    return jnp.sum(diff * diff)


def linear_scale(problem, z, spec, opts):
    ph = spec.to_physical(z)
    return best_scale(model(ph, problem, opts), problem.value, problem.weight**2)


def best_scale(model_values, value, weight2):
    """Linear least-squares scale for fixed shape (over the last three axes), kept > 0."""
    num = jnp.sum(weight2 * model_values * value, axis=(-3, -2, -1))
    den = jnp.sum(weight2 * model_values * model_values, axis=(-3, -2, -1))
    s = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 1.0)
    return jnp.maximum(s, 1e-30)
