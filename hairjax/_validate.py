"""Value checks at the public boundary.

Structural misuse (shapes, unknown options) raises ``ValueError`` at trace time. Bad
*values* go through ``equinox.error_if``, which raises eagerly outside ``jit`` and at run
time inside it, with a message that names the argument and its allowed range. Kernels
themselves never check: they are called only from validated drivers.

Each rule returns ``(bad, message)``. ``check_*`` applies one rule to its argument;
:func:`checked` applies many at once to a driver's *result*: one reduction and one
``error_if`` for all arguments, rather than a check on each input (docs/performance.md,
Performance invariants: "one check on the output").

A program that holds an ``error_if`` (a host callback) is never stored by jax's persistent
compilation cache, and calls of it dispatched back to back run slower on CPU, whether the
check fails or not (docs/performance.md, Performance invariants: "deferred checks").
hairjax's own compiled drivers therefore trace their function under :func:`deferred`, which
returns the checks as one boolean output; the host raises afterwards with the same error
(:func:`raise_failed`).

Static options (ints, names) are checked at trace time by :func:`int_option` and
:func:`choice_option`, so that every entry point words the error the same way.
"""

import functools
import math
import threading
from typing import Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._thirdparty import current_trace

_HALF_PI = 1.5707963267948966


def _message(name, allowed):
    return f"{name} must be {allowed}"


class Range(NamedTuple):
    """An allowed range: ``inside(x)`` (elementwise, works on NumPy and JAX arrays) and its text.

    Every value check of the package reads one of these: the run-time rules below (under
    ``jit``) and the host-side checks of fit starts, result files and command-line values
    (:func:`range_problem`), so the four cannot disagree.
    """

    inside: Callable
    allowed: str


ETA = Range(lambda x: x >= 1.0, "finite and in [1, inf)")
NONNEGATIVE = Range(lambda x: x >= 0.0, "finite and in [0, inf)")
POSITIVE = Range(lambda x: x > 0.0, "finite and in (0, inf)")
BETA = Range(lambda x: (x > 0.0) & (x <= 1.0), "finite and in (0, 1]")
FINITE = Range(lambda x: x == x, "finite")
UNIT_INTERVAL = Range(lambda x: (x >= 0.0) & (x <= 1.0), "finite and in [0, 1]")
COLOR = Range(lambda x: (x > 0.0) & (x <= 1.0), "in (0, 1] (linear, 1 = white)")


def int_option(name, value, lo):
    """A static integer option: a Python int (not a bool) >= ``lo``, or ValueError."""
    if not isinstance(value, int) or isinstance(value, bool) or value < lo:
        raise ValueError(f"{name} must be a Python int >= {lo}, got {value!r}")
    return value


def nonnegative_number(value, name):
    """A finite number >= 0 given by the user (as a float), or ValueError naming it."""
    x = float(value)
    if not (math.isfinite(x) and x >= 0.0):
        raise ValueError(f"{name} must be finite and >= 0, got {x!r}")
    return x


def choice_option(name, value, choices):
    """A static option that names one of ``choices``, or ValueError."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value


def range_rule(rng: Range):
    """The run-time rule ``(bad, message)`` of a :class:`Range`."""

    def rule(x, name):
        return ~(jnp.isfinite(x) & rng.inside(x)), _message(name, rng.allowed)

    return rule


def range_problem(value, rng: Range, name):
    """Host-side check (NumPy): None if every element of ``value`` is in ``rng``, else the message."""
    v = np.asarray(value, dtype=float)
    if np.all(np.isfinite(v) & rng.inside(v)):
        return None
    shown = v.tolist() if v.ndim else float(v)
    return f"{_message(name, rng.allowed)}, got {shown}"


def eta_rule(eta, name="eta"):
    return range_rule(ETA)(eta, name)


def sigma_a_rule(sigma_a, name="sigma_a"):
    return range_rule(NONNEGATIVE)(sigma_a, name)


def h_rule(h, name="h"):
    return ~(jnp.abs(h) <= 1.0), _message(name, "finite and in [-1, 1]")


def theta_rule(theta, name="theta"):
    # One ulp of slack so that jnp.pi / 2 in float32 is accepted.
    limit = _HALF_PI * (1.0 + jnp.finfo(jnp.result_type(theta, 1.0)).eps)
    return ~(jnp.abs(theta) <= limit), _message(name, "finite and in [-pi/2, pi/2]")


beta_rule = range_rule(BETA)
finite_rule = range_rule(FINITE)


def unit_length_fails(norm2):
    """Where |w|^2 = ``norm2`` fails the unit-length rule (|w| = 1 to 1e-3, i.e. |w|^2 to 2e-3),
    NaN and Inf included: the elementwise predicate of :func:`direction_rule`."""
    return ~(jnp.abs(norm2 - 1.0) <= 2e-3)


def flag_failed_direction(value, norm2):
    """``value`` with NaN where ``norm2`` = |w|^2 fails :func:`unit_length_fails`.

    For an array of the direction's decode that the kernels read anyway: it then carries the
    check, and the validation reads it instead of w (:func:`direction_rule` with ``flagged``).
    Apply it before an expensive op of the decode (a sqrt), not after (docs/performance.md,
    Performance invariants: "flagged direction decode").
    """
    return jnp.where(unit_length_fails(norm2), jnp.nan, value)


def direction_rule(w, name, flagged=None):
    """A direction: finite, last axis of length 3, unit length to 1e-3 (|w|^2 to 2e-3).

    ``flagged``: a decode of w made with :func:`flag_failed_direction` (NaN exactly where w
    fails), read instead of w.
    """
    if w.ndim < 1 or w.shape[-1] != 3:
        raise ValueError(f"{name} must have a trailing axis of length 3, got shape {w.shape}")
    if flagged is not None:
        bad = jnp.isnan(flagged)
    else:  # written out rather than jnp.sum: a reduction would be its own kernel and array
        bad = unit_length_fails(w[..., 0] * w[..., 0] + w[..., 1] * w[..., 1] + w[..., 2] * w[..., 2])
    return bad, _message(name, "a finite unit vector (|w| = 1 to 1e-3)")


unit_interval_rule = range_rule(UNIT_INTERVAL)


def check(x, rule, *args):
    """``x`` with a run-time check of ``rule(x, *args)`` (raises its message eagerly or under jit)."""
    x = jnp.asarray(x)
    bad, message = rule(x, *args)
    bad = jnp.any(bad)
    if _record(bad):
        return x
    return eqx.error_if(x, bad, message)


def check_eta(eta, name="eta"):
    return check(eta, eta_rule, name)


def check_sigma_a(sigma_a, name="sigma_a"):
    return check(sigma_a, sigma_a_rule, name)


def check_h(h, name="h"):
    return check(h, h_rule, name)


def check_theta(theta, name="theta"):
    return check(theta, theta_rule, name)


def check_beta(beta, name):
    return check(beta, beta_rule, name)


def check_finite(x, name):
    return check(x, finite_rule, name)


def check_direction(w, name):
    return check(w, direction_rule, name)


def check_unit_interval(u, name):
    return check(u, unit_interval_rule, name)


def checked(out, rules):
    """``out``, raising (eagerly or under jit) with the message of the first failing rule.

    ``rules`` is a list of ``(bad, message)`` pairs, e.g. ``[h_rule(h), direction_rule(wo, "wo")]``.
    """
    # Rules of one shape (e.g. wo, wi and h, per sample) are merged elementwise into the index
    # of the first failing rule, so there is one reduction per shape rather than per rule.
    count = len(rules)
    by_shape = {}
    for k, (bad, _) in enumerate(rules):
        by_shape.setdefault(jnp.shape(bad), []).append((k, bad))
    # int8 codes: a quarter of the bytes of int32 for the per-sample code array (rules number
    # far fewer than 127).
    code_dtype = jnp.int8 if count < 127 else jnp.int32
    firsts = []
    for items in by_shape.values():
        code = jnp.asarray(count, code_dtype)
        for k, bad in reversed(items):
            code = jnp.where(bad, jnp.asarray(k, code_dtype), code)
        firsts.append(jnp.min(code))
    first = jnp.min(jnp.stack(firsts))
    if _record(first < count):
        return out
    return eqx.branched_error_if(out, first < count, jnp.minimum(first, count - 1), [m for _, m in rules])


# Deferred checks (module doc). A stack of (trace, flags), one entry per active `deferred` call.
class _Deferrals(threading.local):
    def __init__(self):
        self.stack = []


_deferrals = _Deferrals()


def _record(bad) -> bool:
    """Hand the scalar flag ``bad`` to the innermost :func:`deferred` call, if the check is traced
    at that call's own level; False otherwise (the caller keeps the check in the program).

    Only a flag of the wrapper's own trace can become its output: one traced inside ``vmap``,
    ``grad``, ``lax.map``, ``cond`` or an inner ``jit`` of the wrapped function would leak a
    tracer (or, for an inner ``jit``, be cached without its check), so those checks stay as
    they are.
    """
    if not _deferrals.stack:
        return False
    trace, flags = _deferrals.stack[-1]
    if trace is None or current_trace() is not trace:
        return False
    flags.append(bad)
    return True


def deferred(fn):
    """``fn`` returning ``(fn(*args), failed)``: the checks of :func:`checked` and :func:`check` that
    ``fn`` makes at its own trace level become the boolean ``failed`` (True if any rule failed)
    instead of ``error_if`` host callbacks. Pass ``failed`` to :func:`raise_failed` on the host.
    """

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        flags = []
        _deferrals.stack.append((current_trace(), flags))
        try:
            out = fn(*args, **kwargs)
        finally:
            _deferrals.stack.pop()
        return out, functools.reduce(jnp.logical_or, flags, jnp.asarray(False))

    return wrapped


def raise_failed(failed, rerun):
    """Raise the error of the first failed call, else return.

    ``failed``: the flags of :func:`deferred` calls, in call order (read in one transfer, after
    the calls are dispatched). ``rerun(k)``: call ``k`` again with its checks in the program,
    which raises the message that names the argument and its range, as the undeferred function
    would.
    """
    bad = np.flatnonzero(np.asarray(jax.device_get(list(failed)), dtype=bool).reshape(-1))
    if bad.size == 0:
        return
    k = int(bad[0])
    jax.block_until_ready(rerun(k))
    raise RuntimeError(
        f"hairjax internal error: call {k} failed a deferred input check that passed when rerun with "
        "the check in the program; please report this"
    )
