"""The fit's entry points: :func:`fit`, :func:`fit_batch`, :func:`fit_solve`, :func:`fit_objective`."""

from __future__ import annotations

import dataclasses
import inspect
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._azimuthal import DETECTORS
from .._cross_section import ORIENTATIONS
from .._longitudinal import LONGITUDINAL
from .._params import FIELDS, HairParams, value_problems
from .._validate import choice_option, int_option
from ._core import FitSettings, fit_core_batch, fit_core_jit
from ._layout import FitProblem, fit_problem, row_keys, row_layout, stack_problems
from ._parameters import MELANIN, SECTIONS, SHAPE_PARAMETERS, parameter_names, parameter_vector
from ._result import FitResult, result_from_core
from ._solve import LOSSES, SOLVERS, ModelOptions, full_z, linear_scale, residual, solve, trial_costs


def _parse_init(init, spec):
    """Physical start values (dict) from None, HairParams, a FitResult or a dict."""
    if init is None:
        return {}
    if isinstance(init, FitResult):
        d = {k: getattr(init.params, k) for k in FIELDS}
        d["scale"] = init.scale
        if init.melanin is not None:
            d.update(init.melanin)
        d.update({k: v for k, v in (("aspect", init.aspect), ("rotation", init.rotation)) if v is not None})
        return {k: np.asarray(v) for k, v in d.items()}
    if isinstance(init, HairParams):
        return {k: np.asarray(getattr(init, k)) for k in FIELDS}
    if isinstance(init, dict):
        allowed = set(parameter_names("sigma_a", "ellipse")) | {"alpha_deg", "rotation_deg", *MELANIN}
        out = {}
        for k, v in init.items():
            if k not in allowed:
                raise ValueError(f"init has unknown key {k!r}; allowed: {sorted(allowed)}")
            if k in ("alpha_deg", "rotation_deg"):
                out[k[:-4]] = np.deg2rad(np.asarray(v, dtype=float))
            else:
                out[k] = np.asarray(v, dtype=float)
        return out
    raise TypeError(f"init must be None, HairParams, FitResult or dict, got {type(init).__name__}")


def _check_init_values(start):
    # The same ranges as HairParams (hairjax._params.VALUE_RANGES). A start on the open edge
    # of the fit's unconstrained map (eta = 1, sigma_a = 0) begins a step inside it
    # (ParameterVector.from_physical).
    problems = value_problems(start, "init ")
    if problems:
        raise ValueError("; ".join(problems))


def _check_options(
    solver, loss, loss_scale, order, p_max, longitudinal, detector, starts, max_steps, rtol, atol
):
    choice_option("solver", solver, SOLVERS)
    choice_option("loss", loss, LOSSES)
    if not (isinstance(loss_scale, (int, float)) and loss_scale > 0 and math.isfinite(loss_scale)):
        raise ValueError(f"loss_scale must be a finite number > 0, got {loss_scale!r}")
    for name, v, lo in (
        ("order", order, 2),
        ("p_max", p_max, 1),
        ("starts", starts, 1),
        ("max_steps", max_steps, 1),
    ):
        int_option(name, v, lo)
    choice_option("longitudinal", longitudinal, LONGITUDINAL)
    choice_option("detector", detector, DETECTORS)
    for name, v in (("rtol", 1e-5 if rtol is None else rtol), ("atol", atol)):
        if not (isinstance(v, (int, float)) and v > 0):
            raise ValueError(f"{name} must be a number > 0, got {v!r}")


def orientations_for(order):
    """The random orientation's rule over the rotation in a fit of ``order`` nodes over h:
    max(16, order / 4) orientations, so that ``order`` is the one accuracy knob."""
    return max(ORIENTATIONS, order // 4)


def _check_section(problem: FitProblem, cross_section):
    choice_option("cross_section", cross_section, SECTIONS)
    if cross_section == "ellipse" and not problem.by_azimuth:
        raise ValueError(
            "cross_section='ellipse' needs rows keyed by the detector's azimuth: build the problem with "
            "fit_problem(data, cross_section='ellipse')"
        )


def _prepare(
    problem_channels,
    dtype,
    init,
    *,
    free,
    solver,
    loss,
    loss_scale,
    absorption,
    wavelengths,
    order,
    p_max,
    longitudinal,
    detector,
    starts,
    screen_samples,
    screen_order,
    max_steps,
    rtol,
    atol,
    cross_section,
):
    _check_options(
        solver, loss, loss_scale, order, p_max, longitudinal, detector, starts, max_steps, rtol, atol
    )
    c = len(problem_channels)
    choice_option("cross_section", cross_section, SECTIONS)
    names = parameter_names(absorption, cross_section)
    spec = parameter_vector(
        c,
        free=names if free is None else free,
        absorption=absorption,
        wavelengths=None if wavelengths is None else tuple(float(w) for w in wavelengths),
        section=cross_section,
    )
    start = _parse_init(init, spec)
    _check_init_values(start)
    if "sigma_a" in start and absorption == "sigma_a" and np.size(start["sigma_a"]) not in (1, c):
        raise ValueError(f"init sigma_a must have 1 or {c} channels, got {np.size(start['sigma_a'])}")
    for name in names:
        if name not in spec.free and name not in start and name not in ("scale", "rotation"):
            raise ValueError(f"parameter {name!r} is fixed (not in free) but init gives no value for it")
    use_init = init is not None
    default = {
        "eta": 1.55,
        "sigma_a": np.full(c, 0.5),
        "beta_m": 0.3,
        "beta_n": 0.3,
        "alpha": math.radians(2.0),
        "scale": 1.0,
        "eumelanin": 1.3,
        "pheomelanin": 0.1,
        "aspect": 1.0,
        "rotation": 0.0,
    }
    unused = sorted(set(start) & {"aspect", "rotation"} - set(SHAPE_PARAMETERS[cross_section]))
    if unused:
        raise ValueError(
            f"init gives {', '.join(unused)}, which cross_section={cross_section!r} does not have"
        )
    full = {**default, **start}
    z_start = spec.from_physical(full, dtype)
    init_scale = "scale" in spec.free and "scale" not in start
    n_screen = starts - (1 if use_init else 0)
    opts = ModelOptions(
        order, p_max, longitudinal, detector, loss, float(loss_scale), cross_section, orientations_for(order)
    )
    screen_order = min(order, screen_order)
    screen_opts = ModelOptions(
        screen_order,
        p_max,
        longitudinal,
        detector,
        loss,
        float(loss_scale),
        cross_section,
        orientations_for(screen_order),
    )
    if rtol is None:
        rtol = 1e-5 if cross_section == "circle" else 1e-6
    cfg = FitSettings(
        spec,
        opts,
        screen_opts,
        solver,
        float(rtol),
        float(atol),
        max_steps,
        use_init,
        init_scale,
        n_screen,
        int(screen_samples),
    )
    return cfg, z_start


def fit(
    data,
    init=None,
    *,
    free=None,
    solver: str = "lm",
    loss: str = "linear",
    loss_scale: float = 3.0,
    absorption: str = "sigma_a",
    wavelengths=None,
    order: int = 64,
    p_max: int = 3,
    longitudinal: str = "exact",
    detector: str = "logistic",
    starts: int = 3,
    screen_samples: int = 1024,
    screen_order: int = 32,
    max_steps: int = 256,
    rtol: float | None = None,
    atol: float = 1e-7,
    cross_section: str = "circle",
    aperture_deg: float = 0.0,
) -> FitResult:
    """Fit fiber parameters to far-field readings (``docs/fitting.md``).

    Args:
      data: :class:`hairjax.io.Measurements` (or a :class:`FitProblem` from :func:`fit_problem`).
      init: None (a coarse grid search finds the starts), :class:`HairParams`, a previous
        :class:`FitResult`, or a dict with any of eta, sigma_a, beta_m, beta_n, alpha
        (radians) or alpha_deg, scale, eumelanin, pheomelanin, and for an elliptical section
        aspect and rotation (radians) or rotation_deg. Fixed parameters take their value from
        here (scale defaults to 1, aspect to 1, rotation to 0).
      free: names of the fitted parameters (default all): among eta, sigma_a, beta_m, beta_n,
        alpha, scale; with absorption="melanin" eumelanin and pheomelanin replace sigma_a;
        with cross_section="ellipse" also aspect and rotation, with "random" aspect. A
        comma-separated string works too.
      solver: "lm" (Levenberg-Marquardt, default), "gn" (Gauss-Newton), "dogleg", "bfgs".
      loss: "linear" (least squares), "huber" or "cauchy" (robust to outliers), on
        normalised residuals with ``loss_scale`` (in sigmas) as the soft threshold.
      absorption: "sigma_a" (one coefficient per channel) or "melanin" (eumelanin and
        pheomelanin concentrations; RGB with pbrt's coefficients, or spectral with
        ``wavelengths`` in nm, one per channel).
      order: Gauss-Legendre nodes over h of the far-field model (64 is accurate to ~2e-5
        relative for beta_n >= 0.2; see docs/fitting.md for the measurement).
      p_max, longitudinal, detector: model options as in :func:`hairjax.bcsdf_far`.
      starts: number of solver starts (the init, if given, and the best grid points).
      screen_samples, screen_order: size of the subsample and quadrature order of the grid search.
      max_steps, rtol, atol: solver limits and tolerances (optimistix's Cauchy test on the
        change of z and of the residuals, in the RMS norm). The step left at the end is
        measured and reported (``optimality``). rtol None: 1e-5, or 1e-6 for an elliptical
        section (whose cost is rougher in the parameters: its traced rule's kinks move with
        them; at 1e-5 an elliptical fit ends about 0.1 standard errors from its optimum).
      cross_section: "circle" (default), "ellipse" (the equal-area ellipse
        ``Ellipse(aspect ** -0.5, aspect ** 0.5, rotation)`` at one unknown mounting rotation,
        plus the rows' ``Measurements.rotation``) or "random" (that ellipse in the random
        orientation: no rotation). sigma_a stays per radius of the circle of equal area.
        Reported in the canonical form aspect = minor / major <= 1, rotation the major axis's
        (docs/fitting.md §3).
      aperture_deg: angular radius of the detector aperture, modelled by a four-point ring
        (second order in the radius; costs 4x). 0: point detector.

    Returns a :class:`FitResult`. A fit that does not converge, does not match the noise,
    or leaves a parameter undetermined says so in ``warnings`` and ``trustworthy``.
    """
    t0 = time.perf_counter()
    choice_option("cross_section", cross_section, SECTIONS)
    problem = (
        data
        if isinstance(data, FitProblem)
        else fit_problem(data, aperture_deg=aperture_deg, cross_section=cross_section)
    )
    _check_section(problem, cross_section)
    cfg, z_start = _prepare(
        problem.channels,
        problem.value.dtype,
        init,
        free=free,
        solver=solver,
        loss=loss,
        loss_scale=loss_scale,
        absorption=absorption,
        wavelengths=wavelengths,
        order=order,
        p_max=p_max,
        longitudinal=longitudinal,
        detector=detector,
        starts=starts,
        screen_samples=screen_samples,
        screen_order=screen_order,
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        cross_section=cross_section,
    )
    core = fit_core_jit(problem, z_start, cfg)
    core = jax.device_get(core)
    n_readings = problem.num_samples * problem.num_channels
    trial_cost = None
    if cfg.spec.section != "circle":  # the optimality is checked on the model (verified_optimality)

        def trial_cost(z_free_trials):
            return trial_costs(problem, jnp.asarray(z_free_trials), core.z_full, cfg.spec, cfg.opts)

    result = result_from_core(
        core, cfg.spec, cfg, problem.channels, problem.sigma_given, n_readings, 0.0, trial_cost
    )
    return dataclasses.replace(result, seconds=time.perf_counter() - t0)


# fit's options and their defaults, read from its signature (so the batch and objective
# entry points cannot drift from it); aperture_deg belongs to the problem, not the fit.
_FIT_DEFAULTS = {
    name: p.default
    for name, p in inspect.signature(fit).parameters.items()
    if p.kind is inspect.Parameter.KEYWORD_ONLY and name != "aperture_deg"
}


def fit_batch(datasets, init=None, *, devices=None, **kwargs):
    """Fit many fibers at once: ``vmap`` over data sets of equal shape, sharded over devices.

    Args:
      datasets: a list of :class:`hairjax.io.Measurements` with the same number of samples and
        channels (their geometries may differ; they are padded to one layout).
      init: as :func:`fit`, shared by all fibers.
      devices: the devices to shard the fibers over (default ``jax.devices()``); with more
        than one, the fiber axis is split over a 1-D mesh.
      kwargs: the options of :func:`fit`.

    Returns a list of :class:`FitResult` (``seconds`` is the wall time of the whole batch).
    """
    t0 = time.perf_counter()
    datasets = list(datasets)
    if not datasets:
        raise ValueError("datasets must hold at least one Measurements")
    kwargs = dict(kwargs)
    aperture_deg = kwargs.pop("aperture_deg", 0.0)
    opts = {**_FIT_DEFAULTS, **kwargs}
    unknown = set(kwargs) - set(_FIT_DEFAULTS)
    if unknown:
        raise TypeError(f"fit_batch got unexpected options {sorted(unknown)}")
    section = opts["cross_section"]
    choice_option("cross_section", section, SECTIONS)
    first = fit_problem(datasets[0], aperture_deg=aperture_deg, cross_section=section)
    row_length = first.value.shape[1]
    layouts = [row_layout(row_keys(d, first.by_azimuth), row_length=row_length)[0].shape[0] for d in datasets]
    rows = max(layouts)
    problems = [
        fit_problem(d, aperture_deg=aperture_deg, row_length=row_length, rows=rows, cross_section=section)
        for d in datasets
    ]
    for k, p in enumerate(problems):
        if p.num_samples != first.num_samples:
            raise ValueError(
                f"datasets[{k}] has {p.num_samples} samples, datasets[0] {first.num_samples}: "
                "batches need equal shapes"
            )
    batch = stack_problems(problems)
    cfg, z_start = _prepare(first.channels, first.value.dtype, init, **opts)
    devices = jax.devices() if devices is None else list(devices)
    n = len(problems)
    if len(devices) > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        pad = (-n) % len(devices)
        if pad:
            batch = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:1], pad, axis=0)]), batch)
        mesh = Mesh(np.asarray(devices), ("fiber",))
        batch = jax.device_put(batch, NamedSharding(mesh, PartitionSpec("fiber")))
    core = jax.device_get(fit_core_batch(batch, z_start, cfg))
    seconds = time.perf_counter() - t0
    n_readings = first.num_samples * first.num_channels
    out = []
    for k in range(n):
        ck = jax.tree.map(lambda x: x[k], core)
        out.append(
            result_from_core(ck, cfg.spec, cfg, first.channels, first.sigma_given, n_readings, seconds)
        )
    return out


def fit_solve(problem: FitProblem, init, **kwargs):
    """The solver alone, differentiable with respect to the data (implicit differentiation).

    ``problem`` from :func:`fit_problem` (replace readings with :meth:`FitProblem.with_values`);
    ``init`` as in :func:`fit` (a previous :class:`FitResult` is a good start). Options as
    :func:`fit`, but no grid search (``starts`` is ignored) and tighter default tolerances.
    Returns a dict of physical parameters (eta, sigma_a, beta_m, beta_n, alpha, scale, and
    melanin concentrations, aspect and rotation if so fitted; the shape as parameterised,
    not in the canonical form of :class:`FitResult`). Its derivatives with respect to ``problem.value``
    (or ``problem.weight``) come from the implicit function theorem at the optimum
    (``optimistix.ImplicitAdjoint``), not from unrolling the iterations.
    """
    opts = {**_FIT_DEFAULTS, "rtol": 1e-8, "atol": 1e-10, **kwargs, "starts": 1}
    unknown = set(kwargs) - set(_FIT_DEFAULTS)
    if unknown:
        raise TypeError(f"fit_solve got unexpected options {sorted(unknown)}")
    if init is None:
        raise ValueError("fit_solve needs init (e.g. the FitResult of hairjax.fit)")
    _check_section(problem, opts["cross_section"])
    cfg, z_start = _prepare(problem.channels, problem.value.dtype, init, **opts)
    return _fit_solve_jit(problem, z_start, cfg)


@eqx.filter_jit
def _fit_solve_jit(problem, z_start, cfg):
    import optimistix as optx  # on first use: importing it costs ~0.1 s

    spec = cfg.spec
    z0 = z_start
    if cfg.init_scale:
        scale = jax.lax.stop_gradient(linear_scale(problem, z0, spec, cfg.opts))
        z0 = z0.at[spec.groups["scale"][0]].set(jnp.log(scale))
    free_idx = np.asarray(spec.free_index)
    outcome = solve(
        problem,
        z0[free_idx],
        z_start,
        spec,
        cfg.opts,
        cfg.solver,
        cfg.rtol,
        cfg.atol,
        cfg.max_steps,
        optx.ImplicitAdjoint(),
        curvature=100.0,
    )
    out = spec.to_physical(full_z(outcome.z_free, z_start, spec))
    out["steps"], out["result"] = outcome.steps, outcome.result
    return out


class FitObjective:
    """The fit's residuals and Jacobian as plain functions, for other optimisers (e.g. SciPy).

    Built by :func:`fit_objective`. ``residual(z)`` and ``jacobian(z)`` take the free entries
    of the fit's internal vector z (see the module docstring) and return NumPy arrays of
    shape (K,) and (K, n_free), K = readings (padding included, with zero residual);
    ``z0`` is the start from ``init``; ``physical(z)`` maps back to named parameters. These
    are exactly the residuals :func:`fit` minimises (same layout, model and weights).
    """

    def __init__(self, problem, cfg, z_start):
        self.problem, self.cfg, self.z_start = problem, cfg, z_start
        spec, opts = cfg.spec, cfg.opts
        idx = np.asarray(spec.free_index)
        z0 = z_start
        if cfg.init_scale:
            z0 = z0.at[spec.groups["scale"][0]].set(jnp.log(linear_scale(problem, z0, spec, opts)))
        self.z0 = np.asarray(z0[idx])
        self.labels = [spec.labels()[i] for i in idx]

    def _z(self, z):
        return jnp.asarray(z, self.problem.value.dtype)

    def residual(self, z):
        return np.asarray(_objective_residual(self._z(z), self.problem, self.z_start, self.cfg))

    def jacobian(self, z):
        return np.asarray(_objective_jacobian(self._z(z), self.problem, self.z_start, self.cfg))

    def physical(self, z):
        return {k: np.asarray(v) for k, v in _objective_physical(self._z(z), self.z_start, self.cfg).items()}


# Module-level and taking the problem as an argument: every FitObjective of one shape and
# configuration shares one compilation, and the data are not baked into the program.
@eqx.filter_jit
def _objective_residual(zf, problem, z_start, cfg):
    return residual(zf, (problem, z_start, cfg.spec, cfg.opts)).reshape(-1)


@eqx.filter_jit
def _objective_jacobian(zf, problem, z_start, cfg):
    return jax.jacfwd(residual)(zf, (problem, z_start, cfg.spec, cfg.opts)).reshape(-1, zf.shape[0])


@eqx.filter_jit
def _objective_physical(zf, z_start, cfg):
    return cfg.spec.to_physical(full_z(zf, z_start, cfg.spec))


def fit_objective(data, init=None, **kwargs) -> FitObjective:
    """:class:`FitObjective` for ``data`` (Measurements or FitProblem) with :func:`fit`'s options."""
    kwargs = dict(kwargs)
    aperture_deg = kwargs.pop("aperture_deg", 0.0)
    unknown = set(kwargs) - set(_FIT_DEFAULTS)
    if unknown:
        raise TypeError(f"fit_objective got unexpected options {sorted(unknown)}")
    opts = {**_FIT_DEFAULTS, **kwargs}
    choice_option("cross_section", opts["cross_section"], SECTIONS)
    problem = (
        data
        if isinstance(data, FitProblem)
        else fit_problem(data, aperture_deg=aperture_deg, cross_section=opts["cross_section"])
    )
    _check_section(problem, opts["cross_section"])
    cfg, z_start = _prepare(problem.channels, problem.value.dtype, init, **opts)
    return FitObjective(problem, cfg, z_start)
