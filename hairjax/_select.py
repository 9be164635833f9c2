"""A model no bigger than the scene needs: the cheapest configuration within a tolerance.

:func:`select_model` measures, on a fixed probe set of direction pairs and the scene's
parameters, the error of every candidate configuration of :func:`hairjax.bcsdf` (near field)
or :func:`hairjax.bcsdf_far` (far field) against a high-accuracy reference, and returns the
cheapest one whose error stays under the tolerance, with its error and measured cost.

Candidates (the knobs that trade accuracy for time):
  p_max (explicit lobes, :data:`P_MAX_CANDIDATES` = 1 to 16, the rest going to the residual),
  the residual lobe on/off, the Bessel function of M_p ("exact", or pbrt's / Mitsuba's cheaper
  approximations), the far-field quadrature order, and the precision (float32 / float64); for
  an elliptical scene (``cross_section``), also the circle of equal area in its place
  (``section="circle"``), which is cheaper and, for a nearly round fiber, within the tolerance
  (docs/cross_sections.md §8).
Reference: for the circle, the converged model (:mod:`hairjax.converged`, docs/models.md), so
that the residual lobe's shape counts as the error it is; for an ellipse, which it does not
cover, the section's own model at p_max = 3 plus the residual (exact trace, 4096 panels), and
candidates up to p_max = 3. Marschner's root sum and the Gaussian M_p / detector are not
candidates.

Error: max over channels, probe pairs and parameter samples of
|f - f_ref| / max(|f_ref|, floor), floor = 1e-3 by default (about 1 % of the uniform bracket
1 / (4 pi)), the measure used by ``docs/stability.md``. The search ranks candidates by a cost
model, evaluates errors (one jitted program per candidate, on a small probe set) from the
cheapest up, and times the cheapest few that pass with ``jit`` on ``time_pairs`` pairs; the
fastest measured wins.
It starts at the fewest lobes, and (far field) the lowest order, at which the most faithful
variant (residual, exact Bessel, highest precision) passes; a failing candidate is rejected at
its first parameter sample over the target (the range's corners come first); the default
rule (``order=None``, chosen from beta_n) is a candidate in every variant.

Precision: the reference is computed in float64 whatever the process's setting, inside a
scoped ``jax.enable_x64(True)`` that leaves the user's global flag as it was. The candidates
are those the caller can run: float32 and float64 with ``jax_enable_x64`` on, float32 alone
without it (a float64 configuration would be truncated to float32 there), and the default
configuration it is compared with is float64 or float32 accordingly.
"""

import functools
import math
import time
from typing import NamedTuple, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _compile, _validate, converged
from ._bcsdf import bcsdf, bcsdf_far
from ._cross_section import Circle, Ellipse, check_cross_section
from ._params import FIELDS, HairParams
from ._tuning import SELECT_PROGRAMS

P_MAX_CANDIDATES = (1, 2, 3, 4, 6, 8, 12, 16)
SECTION_P_MAX = 3  # an elliptical scene's reference and largest candidate (module docstring)
BESSELS = ("exact", "mitsuba", "pbrt")
FAR_ORDERS = (4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256)
DEFAULT_NEAR = dict(p_max=3, residual=True, longitudinal="exact", order=None, dtype="float64")
DEFAULT_FAR = dict(p_max=3, residual=True, longitudinal="exact", order=None, dtype="float64")
# The cost model's node count for order=None, whose rule depends on beta_n (64 Gauss-Legendre
# nodes down to beta_n ~ 0.27, 129 or 257 panel nodes below: hairjax._farfield.FAR_LEVELS).
ADAPTIVE_PROXY_NODES = 128


class ModelConfig(NamedTuple):
    """One configuration: pass ``config.kwargs`` to ``bcsdf`` / ``bcsdf_far`` with inputs in ``config.dtype``."""

    field: str  # "near" (bcsdf) or "far" (bcsdf_far)
    p_max: int
    residual: bool
    longitudinal: str
    # far-field Gauss-Legendre nodes, or None: bcsdf_far's default rule, chosen from beta_n;
    # None for the near field
    order: Optional[int]
    dtype: str
    # "circle", or the scene's elliptical section evaluated exactly: "ellipse" (a fixed
    # rotation) or "random" (random orientation); the section itself is passed at the call.
    section: str = "circle"

    @property
    def kwargs(self) -> dict:
        kw = dict(p_max=self.p_max, residual=self.residual, longitudinal=self.longitudinal)
        if self.field == "far":
            kw["order"] = self.order
        return kw

    def __call__(self, params: HairParams, wo, wi, h=None, cross_section=None):
        """Evaluate this configuration (inputs cast to its precision); ``cross_section`` is the
        scene's section, used unless the configuration is the circle's."""
        if self.dtype == "float64" and not _x64():
            raise ValueError(
                "this configuration computes in float64, which needs jax_enable_x64: call "
                "jax.config.update('jax_enable_x64', True) at startup, or use dtype='float32'"
            )
        cast = lambda x: jnp.asarray(x, self.dtype)  # noqa: E731
        params = jax.tree_util.tree_map(cast, params)
        if self.section == "circle":
            section = Circle()
            if isinstance(cross_section, Ellipse):
                # The circle of equal area: radius sqrt(a b), so sigma_a per that radius.
                radius = cast(jnp.sqrt(cross_section.a * cross_section.b))
                params = eqx.tree_at(lambda p: p.sigma_a, params, params.sigma_a * radius[..., None])
        else:
            section = jax.tree_util.tree_map(cast, check_cross_section(cross_section))
        if self.field == "near":
            return bcsdf(params, cast(wo), cast(wi), cast(h), cross_section=section, **self.kwargs)
        return bcsdf_far(params, cast(wo), cast(wi), cross_section=section, **self.kwargs)


class Selection(NamedTuple):
    """Result of :func:`select_model`: errors relative (floor as given), costs in ns per evaluation."""

    config: ModelConfig
    error: float
    cost_ns: float
    default: ModelConfig
    default_error: float
    default_cost_ns: float


def _x64() -> bool:
    return bool(jax.config.read("jax_enable_x64"))


def _dtypes():
    """The precisions a caller can run in this process (see the module docstring)."""
    return ("float32", "float64") if _x64() else ("float32",)


def _proxy_cost(c: ModelConfig) -> float:
    """Relative cost model used only to order the search (the result is timed)."""
    lobes = c.p_max + int(c.residual)
    m = lobes * (1.0 if c.longitudinal == "exact" else 1.15)
    nodes = 1 if c.field == "near" else (c.order or ADAPTIVE_PROXY_NODES)
    az = nodes * (0.6 + 1.0 * c.p_max + 0.3 * int(c.residual))
    # The exact elliptical trace: ~2.4x the circle near, ~1.6x far; 16 orientations for the
    # random one (docs/cross_sections.md §9).
    section = {"circle": 1.0, "ellipse": 2.0, "random": 30.0}[c.section]
    return (m + az) * section * (0.7 if c.dtype == "float32" else 1.0)


def _p_values(sections):
    return P_MAX_CANDIDATES if sections == ("circle",) else tuple(range(1, SECTION_P_MAX + 1))


def candidates(field: str, dtypes=("float32", "float64"), sections=("circle",)):
    """Every candidate configuration of ``field`` in ``dtypes`` and ``sections``, cheapest (by
    the cost model) first."""
    orders = (None,) if field == "near" else FAR_ORDERS + (None,)
    out = [
        ModelConfig(field, p, r, b, o, d, s)
        for p in _p_values(sections)
        for r in (True, False)
        for b in BESSELS
        for o in orders
        for d in dtypes
        for s in sections
    ]
    return sorted(out, key=_proxy_cost)


@functools.lru_cache(maxsize=SELECT_PROGRAMS)
def _compiled(config: ModelConfig):
    """``config`` as one jitted program (compiled once per configuration and input shape),
    with :func:`hairjax.compiler_options` as the chunked drivers are: the one program that both
    the error search and :func:`measure_cost` run.

    The search evaluates each candidate on a few parameter samples, as one program rather than
    op by op, whose dispatch would compile every primitive anew for each order and precision.

    The input checks are deferred (:func:`hairjax._validate.deferred`), as in the chunked
    drivers, so that the persistent cache can store the programs and the timings carry no host
    callback. ``.program`` is the compiled program itself, returning ``(values, failed)``;
    calling the result raises on bad input.
    """
    program = _compile.jit(
        _validate.deferred(lambda params, wo, wi, h, section: config(params, wo, wi, h, section))
    )

    def run(params, wo, wi, h, section=None):
        section = Circle() if section is None else section
        out, failed = program(params, wo, wi, h, section)
        _validate.raise_failed([failed], lambda _: config(params, wo, wi, h, section))
        return out

    run.program = program
    return run


@functools.lru_cache(maxsize=2)
def _reference_program(field):
    def reference(params, wo, wi, h, section):
        params, section = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), (params, section))
        wo, wi = jnp.asarray(wo, jnp.float64), jnp.asarray(wi, jnp.float64)
        h = jnp.asarray(h, jnp.float64)
        if isinstance(section, Circle):  # the converged model (module docstring)
            return (
                converged.bcsdf(params, wo, wi, h) if field == "near" else converged.bcsdf_far(params, wo, wi)
            )
        if field == "near":
            return bcsdf(params, wo, wi, h, p_max=SECTION_P_MAX, cross_section=section)
        return bcsdf_far(params, wo, wi, p_max=SECTION_P_MAX, azimuthal="reference", cross_section=section)

    return jax.jit(reference)


def probe_pairs(n: int, seed: int = 0):
    """n direction pairs (pbrt frame) and offsets h: uniform on the sphere, h uniform in [-1, 1]."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(2, n, 3))
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    return w[0], w[1], rng.uniform(-1.0, 1.0, n)


def _params_from_ranges(ranges: dict, pick):
    """HairParams with ``pick(name, lo, hi)`` for every field in ``ranges`` (bounds as float
    arrays, broadcast together) and ``HairParams()``'s value for the others."""
    base = HairParams()
    kw = {}
    for name in FIELDS:
        if name in ranges:
            lo, hi = np.broadcast_arrays(*(np.asarray(b, float) for b in ranges[name]))
            kw[name] = pick(name, lo, hi)
        else:
            kw[name] = np.asarray(getattr(base, name))
    return HairParams(**kw)


def sample_params(ranges: dict, n: int, seed: int = 0):
    """n HairParams drawn uniformly from ``ranges`` (field -> (lo, hi); sigma_a may give (3,) bounds)."""
    rng = np.random.default_rng(seed)
    return [
        _params_from_ranges(ranges, lambda _, lo, hi: lo + (hi - lo) * rng.random(lo.shape)) for _ in range(n)
    ]


def corner_params(ranges: dict):
    """The range's low-roughness corners: lowest beta_m and beta_n, with the lowest and the
    highest sigma_a (other fields at their midpoints). Narrow lobes are where a fixed
    quadrature order aliases, and light fibers where high p_max matters: random draws can
    miss them (a far-field choice made without them failed its tolerance on held-out draws,
    experiments/select_examples.py)."""

    def corner(sigma_end):
        def pick(name, lo, hi):
            if name in ("beta_m", "beta_n"):
                return lo
            if name == "sigma_a":
                return lo if sigma_end == 0 else hi
            return 0.5 * (lo + hi)

        return _params_from_ranges(ranges, pick)

    return [corner(0), corner(1)] if "sigma_a" in ranges else [corner(0)]


def _stack(params_list):
    """Parameter samples stacked on a leading axis, with a unit axis to broadcast over the pairs."""
    arrs = {k: np.stack([np.asarray(getattr(p, k), np.float64) for p in params_list]) for k in FIELDS}
    arrs = {k: (a[:, None] if k != "sigma_a" else a[:, None, :]) for k, a in arrs.items()}
    return HairParams(**arrs)


def reference_values(field, params_list, wo, wi, h, cross_section=None):
    """Reference values in float64, (samples, pairs, C), whatever ``jax_enable_x64`` says
    (computed under a scoped ``jax.enable_x64(True)``), for the scene's ``cross_section``
    (default the circle)."""
    wo, wi, h = (np.asarray(x, np.float64) for x in (wo, wi, h))
    arrays = [{k: np.asarray(getattr(p, k), np.float64) for k in FIELDS} for p in params_list]
    section = Circle() if cross_section is None else cross_section
    leaves, treedef = jax.tree_util.tree_flatten(section)
    leaves = [np.asarray(x, np.float64) for x in leaves]
    with jax.enable_x64(True):
        params_list = [HairParams(**a) for a in arrays]  # float64 leaves: built inside the scope
        section = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in leaves])
        if field == "near":
            return np.asarray(
                _reference_program(field)(_stack(params_list), wo[None], wi[None], h[None], section)
            )
        return np.stack([np.asarray(_reference_program(field)(p, wo, wi, h, section)) for p in params_list])


def _cast(config: ModelConfig, params, wo, wi, h):
    """The inputs in the configuration's precision, cast before the call (the configuration
    casts them again, a no-op), so that the error search and :func:`measure_cost` call one
    program where the shapes agree."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, config.dtype), (params, wo, wi, h))


def model_error(
    config: ModelConfig,
    params_list,
    wo,
    wi,
    h,
    refs=None,
    *,
    floor: float = 1e-3,
    stop_above=None,
    cross_section=None,
) -> float:
    """Max relative error (with ``floor``) of ``config`` against the reference over the samples.

    Near field: all samples in one call (parameters stacked on a leading axis). Far field:
    one call per sample, in the order given; with ``stop_above``, the loop stops at the first
    sample whose error exceeds it and returns that error (a lower bound of the max, enough to
    reject the candidate: most candidates fail on the range's corners, which
    :func:`select_model` puts first).
    """
    section = Circle() if cross_section is None else cross_section
    ref = refs if refs is not None else reference_values(config.field, params_list, wo, wi, h, section)
    ref = np.asarray(ref)

    def error(v, r):
        e = np.abs(v - r) / np.maximum(np.abs(r), floor)
        return float(np.max(np.where(np.isfinite(v), e, np.inf)))

    if config.field == "near":
        args = _cast(config, _stack(params_list), wo[None], wi[None], h[None])
        return error(np.asarray(_compiled(config)(*args, section), np.float64), ref)
    # The far field one sample at a time, so that a failing candidate stops at its first one over.
    worst = 0.0
    for p, r in zip(params_list, ref):
        value = _compiled(config)(*_cast(config, p, wo, wi, h), section)
        worst = max(worst, error(np.asarray(value, np.float64), r))
        if stop_above is not None and worst > stop_above:
            break
    return worst


def measure_cost(
    config: ModelConfig, params: HairParams, *, pairs: int = 1 << 16, reps: int = 5, cross_section=None
) -> float:
    """ns per evaluation of the jitted configuration on ``pairs`` random pairs (best of ``reps``:
    on a shared machine the minimum is the least disturbed figure), compiled with
    :func:`hairjax.compiler_options` as the chunked drivers are."""
    wo, wi, h = probe_pairs(pairs, seed=123)
    section = Circle() if cross_section is None else cross_section
    args = (*_cast(config, params, wo, wi, h), section)
    run = _compiled(config)  # inputs already in the configuration's precision: its casts are no-ops
    run(*args)  # warm-up; raises on bad input
    fn = run.program  # timed without the host's read of the check flag
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.min(ts)) / pairs * 1e9


def _as_list(params):
    """A list of unbatched HairParams from a list, or from one HairParams with a leading batch axis."""
    if not isinstance(params, HairParams):
        return list(params)
    batched = {k: np.ndim(getattr(params, k)) >= (2 if k == "sigma_a" else 1) for k in FIELDS}
    sizes = {np.shape(getattr(params, k))[0] for k, b in batched.items() if b}
    if not sizes:
        return [params]
    if len(sizes) > 1:
        raise ValueError(f"params has inconsistent batch sizes {sorted(sizes)}")
    n = sizes.pop()
    return [
        HairParams(**{k: (getattr(params, k)[i] if b else getattr(params, k)) for k, b in batched.items()})
        for i in range(n)
    ]


def select_model(
    tolerance: float,
    *,
    params=None,
    field: str = "near",
    samples: int = 6,
    pairs: int = 256,
    floor: float = 1e-3,
    safety: float = 0.5,
    time_best: int = 3,
    time_pairs: int = 1 << 16,
    seed: int = 0,
    cross_section=None,
) -> Selection:
    """The cheapest configuration whose error against the reference stays under ``tolerance``.

    Args:
      tolerance: target relative error (with ``floor``), e.g. 1e-2.
      params: the scene's parameters: a :class:`HairParams` (optionally with a leading batch
        axis), a list of them, or a dict of ranges ``{"beta_m": (0.1, 0.3), "sigma_a":
        ((1, 2, 4), (3, 5, 8)), ...}`` (fields left out keep ``HairParams()`` defaults) from
        which ``samples`` parameter sets are drawn, plus the range's low-roughness corners
        (:func:`corner_params`). ``None``: the defaults.
      field: "near" (:func:`hairjax.bcsdf`) or "far" (:func:`hairjax.bcsdf_far`).
      pairs: probe direction pairs (random on the sphere, h uniform) per parameter sample.
      floor: absolute floor of the relative error (bracket units).
      safety: a candidate must reach ``safety * tolerance`` on the probe set, a margin for
        parameters and directions it has not seen.
      time_best: how many of the cheapest passing candidates are timed (jit, ``time_pairs``).
      cross_section: the scene's section, :class:`hairjax.Circle` (``None``, the default) or
        :class:`hairjax.Ellipse`. The reference is that section, exact; for an ellipse the
        candidates are the section itself (``config.section`` "ellipse" or "random") and the
        circle of equal area (``"circle"``: radius sqrt(a b), sigma_a per that radius), which
        wins where the fiber is round enough for the tolerance.

    Returns a :class:`Selection`: the configuration, its probe error and measured ns per
    evaluation, and the same for the library's default configuration. If no candidate passes
    (tolerance below what float64 and the largest order reach), raises ``ValueError``.

    The reference is float64 in any case; float64 candidates (and a float64 default) are
    considered only with ``jax_enable_x64`` on, since they cannot run without it (module
    docstring).
    """
    if field not in ("near", "far"):
        raise ValueError(f"field must be 'near' or 'far', got {field!r}")
    if not tolerance > 0:
        raise ValueError(f"tolerance must be > 0, got {tolerance!r}")
    if params is None:
        params_list = [HairParams()]
    elif isinstance(params, dict):
        params_list = corner_params(params) + sample_params(
            params, samples, seed
        )  # corners first: see model_error
    else:
        params_list = _as_list(params)
    section = Circle() if cross_section is None else check_cross_section(cross_section)
    kind = (
        "circle" if isinstance(section, Circle) else ("random" if section.random_orientation else "ellipse")
    )
    sections = ("circle",) if kind == "circle" else ("circle", kind)
    wo, wi, h = probe_pairs(pairs, seed)
    refs = reference_values(field, params_list, wo, wi, h, section)
    dtypes = _dtypes()
    target = safety * tolerance
    passing = []
    best_proxy = math.inf
    errors = {}
    pool = candidates(field, dtypes, sections)

    def faithful_error(p_max, order):
        """The most faithful variant's error at (p_max, order); kept in ``errors`` if it passed."""
        c = ModelConfig(field, p_max, True, "exact", order, dtypes[-1], kind)
        if c not in errors:
            e = model_error(
                c, params_list, wo, wi, h, refs, floor=floor, stop_above=target, cross_section=section
            )
            if e > target:
                return e
            errors[c] = e  # passed on every sample: its error is complete, reused by the search
        return errors[c]

    # The lobe count and (far field) the order set the error floors (the residual lobe's shape,
    # aliasing): no cruder variant passes where the most faithful one fails, so the search skips
    # those p_max and orders, most of the candidates (each a compile and call or more).
    p_floor = next((p for p in _p_values(sections) if faithful_error(p, None) <= target), None)
    pool = [c for c in pool if p_floor is not None and c.p_max >= p_floor]
    if field == "far" and p_floor is not None:
        floor_order = next((o for o in FAR_ORDERS if faithful_error(p_floor, o) <= target), None)
        pool = [c for c in pool if c.order is None or (floor_order is not None and c.order >= floor_order)]
    for c in pool:
        if len(passing) >= time_best or _proxy_cost(c) > 2.0 * best_proxy:
            break
        e = (
            errors[c]
            if c in errors
            else model_error(
                c, params_list, wo, wi, h, refs, floor=floor, stop_above=target, cross_section=section
            )
        )
        if e <= target:  # evaluated on every sample (a rejected candidate's error may be partial)
            errors[c] = e
            passing.append(c)
            best_proxy = min(best_proxy, _proxy_cost(c))
    if not passing:
        hint = (
            ""
            if _x64()
            else (
                "; float64 candidates need jax_enable_x64 "
                "(jax.config.update('jax_enable_x64', True) at startup)"
            )
        )
        raise ValueError(
            f"no candidate reaches {target:.2e} (safety * tolerance) on these parameters, up to "
            f"p_max = {_p_values(sections)[-1]} explicit lobes{hint}; for lighter fibers than that "
            "allows, use the converged model itself (hairjax.converged)"
        )
    # The library's default: its default options on the scene's own section.
    dflt = ModelConfig(
        field, **dict(DEFAULT_NEAR if field == "near" else DEFAULT_FAR, dtype=dtypes[-1]), section=kind
    )
    timed = sorted(
        (measure_cost(c, params_list[0], pairs=time_pairs, cross_section=section), c) for c in passing
    )
    cost, best = timed[0]
    d_err = errors.get(dflt)
    if d_err is None:
        d_err = model_error(dflt, params_list, wo, wi, h, refs, floor=floor, cross_section=section)
    d_cost = next((t for t, c in timed if c == dflt), None)
    if d_cost is None:
        d_cost = measure_cost(dflt, params_list[0], pairs=time_pairs, cross_section=section)
    return Selection(best, errors[best], cost, dflt, d_err, d_cost)
