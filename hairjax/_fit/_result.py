"""The fit's outcome: standard errors, the verdict in words, and :class:`FitResult`."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .._azimuthal import azimuthal_scale
from .._cross_section import Circle, Ellipse
from .._params import FIELDS, HairParams
from .._thirdparty import result_names
from ._parameters import MELANIN, PARAMETERS, SHAPE_PARAMETERS, canonical_shape, canonical_z


@dataclasses.dataclass
class FitResult:
    """The outcome of :func:`fit`.

    Attributes:
      params: fitted :class:`HairParams` (tilt in radians).
      scale: fitted (or fixed) calibration factor.
      stderr: standard errors, a dict with keys eta, sigma_a, beta_m, beta_n, alpha, scale
        (and eumelanin, pheomelanin with absorption="melanin"; aspect, and rotation in
        radians, with an elliptical section); NaN for fixed parameters, inf where the data do
        not determine the parameter at all.
      melanin: {"eumelanin", "pheomelanin"} when fitted so, else None.
      covariance: covariance of the free entries of z (the fit's internal vector), with
        ``labels``.
      cost: final value of the (robust) objective, 1/2 sum rho(r^2).
      chi2, dof, chi2_per_dof: sum of squared normalised residuals (plain, outliers included).
      residuals: (N, C) normalised residuals (model - value) / sigma, in the data's order.
      model: (N, C) fitted readings, scale * bcsdf_far.
      steps, result, converged: solver steps, optimistix status, and whether it succeeded.
      solver, loss, free: the settings used.
      seconds: wall time of the whole fit (including compilation on a first call).
      warnings: why the fit may not be trustworthy, in words; trustworthy: no warning of the
        serious kind (not converged, chi^2 inconsistent with the noise, poorly constrained or
        degenerate parameters, a second minimum).
      starts: (cost, steps, result) of every start (stage 1, on the subsample).
      optimality: the Gauss-Newton step still left at the end, in standard errors (max over
        the free parameters); above 0.1 the verdict says the solver stopped early. For an
        elliptical section the step is tried on the model first (:func:`verified_optimality`).
      cross_section: "circle", "ellipse" or "random" (the fit's ``cross_section``).
      aspect: the equal-area ellipse's minor / major axis ratio (<= 1), or None for the circle.
      rotation: the major axis's mounting rotation in radians, in [-pi/2, pi/2), from y toward
        z (None for the circle and the random orientation). :attr:`section` is the ellipse.
    """

    params: HairParams
    scale: float
    stderr: dict
    melanin: dict | None
    covariance: np.ndarray
    labels: list
    cost: float
    chi2: float
    dof: int
    chi2_per_dof: float
    residuals: np.ndarray
    model: np.ndarray
    steps: int
    result: str
    converged: bool
    solver: str
    loss: str
    free: tuple
    channels: tuple
    sigma_given: bool
    seconds: float
    warnings: list
    trustworthy: bool
    starts: list
    optimality: float = 0.0
    cross_section: str = "circle"
    aspect: float | None = None
    rotation: float | None = None

    @property
    def section(self):
        """The fitted cross-section: :class:`hairjax.Circle`, or the equal-area
        :class:`hairjax.Ellipse` ``(aspect ** -0.5, aspect ** 0.5, rotation)`` (rotation None for
        the random orientation), as :func:`hairjax.bcsdf_far` takes it."""
        if self.cross_section == "circle":
            return Circle()
        return Ellipse(self.aspect**-0.5, self.aspect**0.5, self.rotation)

    def to_dict(self):
        """The JSON layout of ``hairjax fit --out`` (docs/fitting.md)."""

        def num(x):
            x = float(x)
            return x if math.isfinite(x) else None

        p = self.params
        params = {
            "eta": float(p.eta),
            "sigma_a": [float(x) for x in np.asarray(p.sigma_a)],
            "beta_m": float(p.beta_m),
            "beta_n": float(p.beta_n),
            "alpha_deg": math.degrees(float(p.alpha)),
            "scale": float(self.scale),
        }
        se = self.stderr
        stderr = {
            "eta": num(se["eta"]),
            "sigma_a": [num(x) for x in np.asarray(se["sigma_a"])],
            "beta_m": num(se["beta_m"]),
            "beta_n": num(se["beta_n"]),
            "alpha_deg": num(math.degrees(float(se["alpha"]))),
            "scale": num(se["scale"]),
        }
        if self.melanin is not None:
            for k in MELANIN:
                params[k] = float(self.melanin[k])
                stderr[k] = num(se[k])
        if self.aspect is not None:
            params["aspect"], stderr["aspect"] = float(self.aspect), num(se["aspect"])
        if self.rotation is not None:
            params["rotation_deg"] = math.degrees(float(self.rotation))
            stderr["rotation_deg"] = num(math.degrees(float(se["rotation"])))
        from .. import __version__

        return {
            "cross_section": self.cross_section,
            "params": params,
            "stderr": stderr,
            "converged": bool(self.converged),
            "trustworthy": bool(self.trustworthy),
            "warnings": list(self.warnings),
            "chi2_per_dof": num(self.chi2_per_dof),
            "chi2": num(self.chi2),
            "dof": int(self.dof),
            "cost": num(self.cost),
            "steps": int(self.steps),
            "solver": self.solver,
            "result": self.result,
            "loss": self.loss,
            "free": list(self.free),
            "channels": list(self.channels),
            "sigma_given": bool(self.sigma_given),
            "seconds": float(self.seconds),
            "optimality": num(self.optimality),
            "starts": [{"cost": num(c), "steps": int(s), "result": r} for c, s, r in self.starts],
            "hairjax_version": __version__,
        }

    def table(self, truth=None, truth_scale=None):
        """A text table of the fitted values with 1-sigma errors (and the truth, if given)."""
        rows = [
            ("eta", float(self.params.eta), self.stderr["eta"], None if truth is None else float(truth.eta))
        ]
        sig = np.asarray(self.params.sigma_a)
        for k, ch in enumerate(self.channels):
            rows.append(
                (
                    f"sigma_a[{ch}]",
                    sig[k],
                    np.asarray(self.stderr["sigma_a"])[k],
                    None if truth is None else float(np.asarray(truth.sigma_a)[k]),
                )
            )
        for name in ("beta_m", "beta_n"):
            rows.append(
                (
                    name,
                    float(getattr(self.params, name)),
                    self.stderr[name],
                    None if truth is None else float(getattr(truth, name)),
                )
            )
        rows.append(
            (
                "alpha (deg)",
                math.degrees(float(self.params.alpha)),
                math.degrees(float(self.stderr["alpha"])),
                None if truth is None else math.degrees(float(truth.alpha)),
            )
        )
        rows.append(("scale", float(self.scale), self.stderr["scale"], truth_scale))
        if self.aspect is not None:
            rows.append(("aspect", float(self.aspect), self.stderr["aspect"], None))
        if self.rotation is not None:
            rows.append(
                (
                    "rotation (deg)",
                    math.degrees(float(self.rotation)),
                    math.degrees(float(self.stderr["rotation"])),
                    None,
                )
            )
        head = f"{'parameter':<14}{'fitted':>12}{'1-sigma':>11}" + (
            "" if truth is None else f"{'true':>11}{'off/sigma':>11}"
        )
        lines = [head, "-" * len(head)]
        for name, v, e, t in rows:
            e = float(e)
            es = "fixed" if math.isnan(e) else f"{e:.3g}"
            line = f"{name:<14}{v:>12.5g}{es:>11}"
            if truth is not None:
                tv = "" if t is None else f"{t:.5g}"
                z = "" if (t is None or not e > 0 or not math.isfinite(e)) else f"{(v - t) / e:+.2f}"
                line += f"{tv:>11}{z:>11}"
            lines.append(line)
        return "\n".join(lines)


_RELATIVE_LIMIT = {
    "sigma_a": 0.25,
    "beta_m": 0.25,
    "beta_n": 0.25,
    "scale": 0.25,
    "eumelanin": 0.25,
    "aspect": 0.05,
}
# Beyond these standard errors an angle is "poorly constrained" (radians).
_ANGLE_LIMIT = {"alpha": math.radians(1.0), "rotation": math.radians(5.0)}


def _assess(
    spec,
    phys,
    se,
    corr,
    labels,
    chi2,
    dof,
    sigma_given,
    loss,
    robust_chi2,
    converged,
    result,
    others,
    order,
    quadrature=(0.0, 1),
):
    """Warnings, in words, and whether none of them is serious."""
    warn, serious = [], False
    if not converged:
        warn.append(f"the solver did not converge ({result}); the values are where it stopped")
        serious = True
    if dof <= 0:
        warn.append(f"no degrees of freedom left ({dof}): more free parameters than readings")
        serious = True
    else:
        x2 = (robust_chi2 if loss != "linear" else chi2) / dof
        if sigma_given:
            z = (x2 * dof - dof) / math.sqrt(2.0 * dof)
            if z > 5.0:
                warn.append(
                    f"chi2/dof = {x2:.3g} is inconsistent with the stated sigma (expected 1 +- {math.sqrt(2.0 / dof):.2g}): "
                    "the model does not describe these data to within their noise (model error, outliers or "
                    "underestimated sigma); standard errors were scaled by sqrt(chi2/dof) and are then only indicative"
                )
                serious = True
            elif z < -5.0:
                warn.append(
                    f"chi2/dof = {x2:.3g} is well below 1: the stated sigma seem overestimated (standard errors too large)"
                )
        else:
            warn.append(
                "the data carry no sigma columns: chi2 cannot be checked against the noise; standard errors assume "
                "relative weights of 1 % plus 0.1 % of the peak and are scaled by sqrt(chi2/dof)"
            )
    for name in spec.free:
        v, e = np.asarray(phys[name], float), np.asarray(se[name], float)
        if not np.all(np.isfinite(e)):
            warn.append(f"{name} is not determined by these data (its standard error is infinite)")
            serious = True
            continue
        if name == "eta":
            bad = e > 0.02 * v
        elif name in _ANGLE_LIMIT:
            bad = e > _ANGLE_LIMIT[name]
        elif name == "pheomelanin":
            bad = e > 0.25 * max(float(phys["eumelanin"]), float(v), 1e-3)
        else:
            bad = np.any(e > _RELATIVE_LIMIT[name] * np.abs(v))
        if np.any(bad):
            shown = (
                f"{math.degrees(float(e)):.2g} deg"
                if name in _ANGLE_LIMIT
                else np.array2string(e, precision=2)
            )
            warn.append(f"{name} is poorly constrained by these data (standard error {shown})")
            serious = True
    if (
        "rotation" in spec.free
        and float(phys["aspect"]) > 0.9
        and any(w.startswith("rotation") for w in warn)
    ):
        warn.append(
            f"the fitted section is nearly round (aspect {float(phys['aspect']):.3g}), so its rotation is "
            "hardly seen: fix the rotation, or fit cross_section='circle' or 'random'"
        )
    for name in ("beta_m", "beta_n"):
        if name in spec.free and not 0.02 < float(phys[name]) < 0.95:
            warn.append(
                f"{name} = {float(phys[name]):.3g} is at the edge of its range: the data may not determine it"
            )
            serious = True
    if "sigma_a" in spec.free and np.any(np.asarray(phys["sigma_a"]) < 1e-3):
        warn.append("some sigma_a is ~0 (< 1e-3): the fit pushed it to the bound of its range")
    if corr is not None and corr.shape[0] > 1:
        iu = np.triu_indices(corr.shape[0], 1)
        c = np.abs(corr[iu])
        if c.size and np.nanmax(c) > 0.999:
            k = int(np.nanargmax(c))
            warn.append(
                f"{labels[iu[0][k]]} and {labels[iu[1][k]]} are nearly degenerate (correlation {corr[iu][k]:+.4f})"
            )
            serious = True
    # Quadrature over h: the error of the order-n rule grows fast once the azimuthal logistic
    # scale s is below ~4 node spacings (measured against the reference rule, docs/fitting.md:
    # order 64 gives < 5e-4 of the peak for beta_n >= 0.2, order 96 for beta_n >= 0.15).
    s = float(azimuthal_scale(float(phys["beta_n"])))
    if order * s < 4.0:
        warn.append(
            f"beta_n = {float(phys['beta_n']):.3g} is narrow for order={order} (order x s = {order * s:.2g} < 4): the "
            f"model's quadrature error may bias the fit; refit with order >= {int(math.ceil(4.0 / s))}"
        )
        serious = True
    # A traced section's quadrature error, measured against the refined rule: serious beyond a
    # tenth of the noise variance per reading (chi^2 / dof then 10 % high from it alone).
    q_chi2, n_readings = quadrature
    if q_chi2 > 0.1 * n_readings:
        more = " and orientations" if spec.section == "random" else ""
        warn.append(
            f"the model's quadrature error at order={order} is {math.sqrt(q_chi2 / n_readings):.2g} sigma rms (against "
            f"twice the nodes over h{more}): it may bias the fit; refit with order >= {2 * order}"
        )
        serious = True
    for note in others:
        warn.append(note)
        serious = True
    return warn, not serious


def _covariance(jtj):
    """Inverse of J^T J by eigen-decomposition; directions with ~0 curvature get infinite variance."""
    jtj = np.asarray(jtj, dtype=float)
    lam, vec = np.linalg.eigh(jtj)
    lam_max = max(float(np.max(lam)), 1e-300)
    null = lam <= lam_max * 1e3 * np.finfo(float).eps * jtj.shape[0]
    inv = np.where(null, 0.0, 1.0 / np.where(null, 1.0, lam))
    cov = (vec * inv) @ vec.T
    undetermined = (
        np.any(np.abs(vec[:, null]) > 1e-3, axis=1) if np.any(null) else np.zeros(jtj.shape[0], bool)
    )
    return cov, undetermined


STEP_FRACTIONS = (0.25, 0.5, 1.0)  # of the Gauss-Newton step, tried by verified_optimality


def verified_optimality(optimality, step, z_free, cost, trial_cost):
    """The distance to the optimum in standard errors, checked on the model itself.

    ``optimality``: the Gauss-Newton step ``step`` left at ``z_free``, in standard errors,
    as the linearisation predicts it. ``trial_cost(z)`` gives the cost at the rows of z. The
    step is tried at :data:`STEP_FRACTIONS`; the distance left is ``optimality`` times the
    fraction whose cost is lowest, or 0 if none is below ``cost``: where the model is not
    smooth at the scale of a standard error (an elliptical fit's cost has square-root cusps
    where a kink of the near field in h crosses a quadrature node, docs/fitting.md §7), the
    linear prediction points at an optimum that the model does not have.
    """
    fractions = np.asarray(STEP_FRACTIONS)
    trials = np.asarray(z_free, float)[None, :] + fractions[:, None] * np.asarray(step, float)[None, :]
    costs = np.asarray(trial_cost(trials), float)
    best = int(np.argmin(costs))
    return float(optimality * fractions[best]) if costs[best] < cost else 0.0


def result_from_core(core, spec, cfg, problem_channels, sigma_given, n_readings, seconds, trial_cost=None):
    free_idx = list(spec.free_index)
    nf = len(free_idx)
    labels_all = spec.labels()
    labels = [labels_all[i] for i in free_idx]
    chi2 = float(core.chi2)
    dof = n_readings - nf
    cov, undetermined = _covariance(core.jtj)
    robust_chi2 = 2.0 * float(core.cost)
    x2 = (robust_chi2 if cfg.opts.loss != "linear" else chi2) / max(dof, 1)
    inflate = math.sqrt(x2) if not sigma_given else max(1.0, math.sqrt(x2))
    cov = cov * inflate**2
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    sd = np.where(undetermined, np.inf, sd)
    corr = cov / np.outer(np.where(sd > 0, sd, 1), np.where(sd > 0, sd, 1)) if nf > 1 else None
    phys = {k: np.asarray(v) for k, v in core.phys.items()}
    phys_jac = {k: np.asarray(v) for k, v in core.phys_jac.items()}
    canonical_shape(phys, phys_jac)
    se = {}
    for k, jac in phys_jac.items():
        jac = np.asarray(jac, dtype=float)  # (..., nf)
        j2 = jac.reshape(-1, nf)
        var = np.einsum("ij,jk,ik->i", j2, cov, j2)
        touched = np.any(np.abs(j2) > 0, axis=1)
        inf_hit = np.any((np.abs(j2) > 0) & undetermined[None, :], axis=1)
        out = np.where(touched, np.sqrt(np.maximum(var, 0.0)), np.nan)
        out = np.where(inf_hit, np.inf, out)
        se[k] = out.reshape(jac.shape[:-1])
    # Distance to the optimum: the Gauss-Newton step that is left, in standard errors.
    # (In the determined subspace only: undetermined directions are reported on their own.)
    sd0 = sd / inflate
    step = -(cov / inflate**2) @ np.asarray(core.jtr, float)
    ok = np.isfinite(sd0) & (sd0 > 0)
    optimality = float(np.max(np.abs(step[ok]) / sd0[ok])) if np.any(ok) else 0.0
    if optimality > 0.1 and trial_cost is not None:
        optimality = verified_optimality(optimality, step, core.z_free, float(core.cost), trial_cost)
    # Other starts (stage 1, on the subsample) that ended in a different minimum of
    # statistically equal cost: parameters apart by > 3 of their subsample standard errors.
    others = []
    costs = np.asarray(core.start_costs, float)
    vals, rot_at = canonical_z(spec, core.start_values)
    best = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
    sub_scale = math.sqrt(n_readings / max(int(core.sub_readings), 1))
    sd_sub = np.where(np.isfinite(sd) & (sd > 0), sd * sub_scale, np.inf)
    for k in range(costs.shape[0]):
        if k == best or not np.isfinite(costs[k]):
            continue
        apart = vals[k] - vals[best]
        if rot_at is not None:  # the same ellipse at rotations pi apart
            apart[rot_at] -= math.pi * np.round(apart[rot_at] / math.pi)
        if costs[k] - costs[best] < max(1.0, 1e-3 * costs[best]) * inflate**2 and np.any(
            np.abs(apart) > 3 * sd_sub
        ):
            others.append(
                f"start {k} reached a different minimum of nearly the same cost ({costs[k]:.6g} vs {costs[best]:.6g} "
                "on the subsample): the data do not single out one solution"
            )
            break
    if optimality > 0.1:
        others.append(
            f"the solver stopped {optimality:.2g} standard errors from the optimum (a Gauss-Newton step away)"
        )
    names = result_names()
    code = int(core.result)
    result = names.get(code, str(code))
    converged = code == 0
    warnings, trustworthy = _assess(
        spec,
        phys,
        se,
        corr,
        labels,
        chi2,
        dof,
        sigma_given,
        cfg.opts.loss,
        robust_chi2,
        converged,
        result,
        others,
        cfg.opts.order,
        (float(core.quadrature_chi2), n_readings),
    )
    params = HairParams(*(phys[k] for k in FIELDS))
    melanin = None
    if spec.absorption == "melanin":
        melanin = {k: float(phys[k]) for k in MELANIN}
    for k in PARAMETERS + MELANIN + SHAPE_PARAMETERS["ellipse"]:
        if k in phys and k not in se:
            se[k] = np.full(np.shape(phys[k]), np.nan)
    starts = [
        (float(c), int(s), names.get(int(r), str(int(r))))
        for c, s, r in zip(costs, np.asarray(core.start_steps), np.asarray(core.start_results))
    ]
    return FitResult(
        params=params,
        scale=float(phys["scale"]),
        stderr=se,
        melanin=melanin,
        covariance=cov,
        labels=labels,
        cost=float(core.cost),
        chi2=chi2,
        dof=dof,
        chi2_per_dof=chi2 / dof if dof > 0 else float("nan"),
        residuals=np.asarray(core.residual),
        model=np.asarray(core.model),
        steps=int(core.steps),
        result=result,
        converged=converged,
        solver=cfg.solver,
        loss=cfg.opts.loss,
        free=spec.free,
        channels=tuple(problem_channels),
        sigma_given=sigma_given,
        seconds=seconds,
        warnings=warnings,
        trustworthy=trustworthy,
        starts=starts,
        optimality=optimality,
        cross_section=spec.section,
        aspect=float(phys["aspect"]) if "aspect" in phys else None,
        rotation=float(phys["rotation"]) if "rotation" in phys else None,
    )
