"""Large batches in cache-sized compiled calls (docs/performance.md).

A compiled kernel writes its shared per-sample intermediates to memory; on a large batch those
arrays outgrow the CPU's caches and the call becomes memory bound. These drivers split the
batch into calls whose intermediates stay in cache, each made of independent sub-blocks so
that every core has a kernel to run (the sizes: :mod:`hairjax._tuning`; docs/performance.md,
Performance invariants: "cache-sized chunks", "independent sub-blocks"). The calls are
compiled with :func:`hairjax.compiler_options` (512-bit vectors on CPU, reductions kept in
XLA) unless ``compiler_options`` says otherwise. Their input checks are
deferred (:func:`hairjax._validate.deferred`): each call returns its checks as a flag instead
of holding an ``error_if`` host callback, which slows calls dispatched back to back and keeps
jax's persistent cache from storing the program; after the last call the flags are read at
once, and a failed chunk is rerun with its checks in the program, which raises the usual
message.

These drivers are for eager use (outside ``jit``): they dispatch one compiled call per chunk.
Inside your own ``jit`` or ``grad``, call the function directly.
"""

import functools
import weakref

import jax
import jax.numpy as jnp
import numpy as np

from . import _compile, _tuning, _validate

FORWARD_CHUNK, GRADIENT_CHUNK = _tuning.FORWARD_CHUNK, _tuning.GRADIENT_CHUNK
FORWARD_BLOCK, FORWARD_BLOCKS = _tuning.FORWARD_BLOCK, _tuning.FORWARD_BLOCKS
GRADIENT_BLOCK, GRADIENT_BLOCKS = _tuning.GRADIENT_BLOCK, _tuning.GRADIENT_BLOCKS


def _default_chunk(float32_chunk, arrays):
    """``float32_chunk`` scaled down by the widest floating dtype among ``arrays`` (as jit will see
    them), on CPU; elsewhere the whole batch in one call (the sizes are tuned to a CPU's caches)."""
    if jax.default_backend() != "cpu":
        return 1 << 62
    dtypes = [
        jax.dtypes.canonicalize_dtype(a.dtype if hasattr(a, "dtype") else np.asarray(a).dtype) for a in arrays
    ]
    itemsize = max((d.itemsize for d in dtypes if jnp.issubdtype(d, jnp.floating)), default=4)
    return max(1, float32_chunk * 4 // itemsize)


_jitted = weakref.WeakKeyDictionary()  # deferred checks (module doc)
_value_and_grad = weakref.WeakKeyDictionary()
_jitted_checked = weakref.WeakKeyDictionary()  # checks in the program, to raise for a failed chunk
_value_and_grad_checked = weakref.WeakKeyDictionary()


def _rerun_checked(cache, fn, make, options, params, parts):
    """``rerun(k)`` for :func:`hairjax._validate.raise_failed`: chunk ``k`` through ``make(fn)``
    compiled with its checks in the program (compiled only when a chunk has failed)."""
    return lambda k: _cached(cache, fn, make, options)(params, *parts[k])


def _deferred_value_and_grad(loss):
    """``((loss, failed), grad)``: the checks are deferred inside the gradient (as its aux output),
    where the loss is traced."""
    return jax.value_and_grad(_validate.deferred(loss), has_aux=True)


def _cached(cache, fn, make, options, variant=None):
    """``_compile.jit(make(fn), options)`` once per function object, options and ``variant``
    (what else ``make`` depends on), so repeated calls reuse its executables."""
    if options is None:
        options = _compile.compiler_options()
    key = (variant, tuple(sorted(options.items())) if isinstance(options, dict) else options)
    try:
        return cache[fn][key]
    except (KeyError, TypeError):  # TypeError: not weak-referenceable (used uncached) or bad options
        pass
    out = _compile.jit(make(fn), options)
    try:
        cache.setdefault(fn, {})[key] = out
    except TypeError:
        pass
    return out


def _host_view(a):
    """A NumPy view (no copy) of an array that lives in host memory, else a jax array.

    Slicing a NumPy view is free, while each slice of a jax array is an eagerly dispatched
    copy (one per argument and chunk). Arrays on an accelerator stay there and are sliced by jax.
    """
    if not isinstance(a, (np.ndarray, jax.Array)):
        a = jnp.asarray(a)
    if isinstance(a, jax.Array) and a.is_fully_addressable and all(d.platform == "cpu" for d in a.devices()):
        return np.asarray(a)
    return a


def _split(arrays, chunk):
    """Leading-axis slices of equal-length arrays: [(a[i:i+chunk], b[i:i+chunk], ...), ...]."""
    if not isinstance(chunk, (int, np.integer)) or isinstance(chunk, bool) or chunk < 1:
        raise ValueError(f"chunk must be an int >= 1, got {chunk!r}")
    if not arrays:
        raise ValueError("give at least one per-sample array")
    arrays = [_host_view(a) for a in arrays]
    sized = [(k, a) for k, a in enumerate(arrays) if a.ndim > 0]
    if not sized:
        raise ValueError("at least one argument must have a leading sample axis (all are scalars)")
    k0, a0 = sized[0]
    n = a0.shape[0]
    for k, a in sized[1:]:
        if a.shape[0] != n:
            raise ValueError(
                f"per-sample argument {k} has {a.shape[0]} samples along axis 0, argument {k0} has {n}"
            )
    # Scalars (e.g. one h for all pairs) go to every chunk unchanged.
    return n, [tuple(a[i : i + chunk] if a.ndim > 0 else a for a in arrays) for i in range(0, n, int(chunk))]


def _check_blocks(blocks):
    if blocks is not None and (
        not isinstance(blocks, (int, np.integer)) or isinstance(blocks, bool) or blocks < 1
    ):
        raise ValueError(f"blocks must be None or an int >= 1, got {blocks!r}")


def _block_count(n, blocks, block=FORWARD_BLOCK, most=FORWARD_BLOCKS):
    """Independent sub-blocks in one call of ``n`` samples (``blocks=None``: one per ``block``
    samples, at most ``most``, on CPU; one elsewhere)."""
    if blocks is None:
        if jax.default_backend() != "cpu":
            return 1
        return int(min(most, max(1, n // block)))
    return int(min(blocks, max(n, 1)))


def _block_slices(arrays, blocks, block=FORWARD_BLOCK, most=FORWARD_BLOCKS):
    """The per-sample ``arrays`` cut into :func:`_block_count` consecutive blocks (scalars go
    to every block)."""
    n = next(a.shape[0] for a in arrays if jnp.ndim(a) > 0)
    k = _block_count(n, blocks, block, most)
    # Blocks start at multiples of BLOCK_ALIGN samples (docs/performance.md, Performance
    # invariants: "aligned sub-blocks").
    size = -(-n // k)
    if n >= k * _tuning.BLOCK_ALIGN:
        size = -(-size // _tuning.BLOCK_ALIGN) * _tuning.BLOCK_ALIGN
    bounds = [*range(0, n, size), n]
    cut = lambda a, lo, hi: a[lo:hi] if jnp.ndim(a) > 0 else a  # noqa: E731 - scalars go to every block
    return [tuple(cut(a, lo, hi) for a in arrays) for lo, hi in zip(bounds[:-1], bounds[1:])]


def _in_blocks(fn, blocks):
    """``fn`` on consecutive static slices of the per-sample arguments (:func:`_block_slices`),
    as a tuple of outputs: independent kernels that XLA may run side by side. Not
    concatenated here, which would join the blocks' last kernels into one (the caller
    concatenates every call's outputs once)."""

    def run(params, *arrays):
        return tuple(fn(params, *part) for part in _block_slices(arrays, blocks))

    return run


def _summed(outs):
    """(sum of the values, sum of the gradients) of ``((value, failed), grad)`` outputs, in order."""
    value = functools.reduce(jnp.add, [v for (v, _), _ in outs])
    grad = jax.tree.map(lambda *g: functools.reduce(jnp.add, g), *[g for _, g in outs])
    return value, grad


def _value_and_grad_in_blocks(loss, blocks):
    """``((loss, failed), grad)`` of a loss that sums over samples, as the sum of its value and
    gradient over independent sub-blocks of the samples (checks deferred, as
    :func:`_deferred_value_and_grad`)."""
    vg = _deferred_value_and_grad(loss)

    def run(params, *arrays):
        parts = _block_slices(arrays, blocks, _default_chunk(GRADIENT_BLOCK, arrays), GRADIENT_BLOCKS)
        outs = [vg(params, *part) for part in parts]
        value, grad = _summed(outs)
        return (value, functools.reduce(jnp.logical_or, [f for (_, f), _ in outs])), grad

    return run


def chunked(fn, *, chunk=None, blocks=None, compiler_options=None):
    """``fn(params, *arrays)`` evaluated over the leading axis of ``arrays`` in compiled chunks.

    ``fn`` maps per-sample arrays (leading axis = samples; scalars are passed to every chunk)
    to an output with the same leading axis, e.g. :func:`hairjax.bcsdf` or ``functools.partial(hairjax.bcsdf_far, order=32)``.
    Returns a function of ``(params, *arrays)`` whose result equals ``fn(params, *arrays)``:
    chunks of ``chunk`` samples (the last one shorter, compiled once more) are evaluated by
    one jitted call each and concatenated. ``chunk=None``: 2^18 pairs in float32, 2^17 in
    float64 (:mod:`hairjax._tuning`) on CPU, the whole batch in one call on other backends.
    ``blocks``: each call evaluates ``fn`` on this many independent consecutive sub-blocks of
    its chunk; ``None``: on CPU one per 2^16 samples, at most 4 (so that both cores stay busy;
    module doc), elsewhere 1. ``compiler_options``: the XLA options of the compiled calls;
    ``None`` for :func:`hairjax.compiler_options` (512-bit vectors on CPU), ``{}`` for XLA's
    defaults.
    """
    _check_blocks(blocks)

    def run(params, *arrays):
        _, parts = _split(arrays, _default_chunk(FORWARD_CHUNK, arrays) if chunk is None else chunk)
        f = _cached(
            _jitted, fn, lambda g: _validate.deferred(_in_blocks(g, blocks)), compiler_options, variant=blocks
        )
        results = [f(params, *part) for part in parts]
        out = jnp.concatenate([o for r, _ in results for o in r], axis=0)
        _validate.raise_failed(
            [failed for _, failed in results],
            _rerun_checked(_jitted_checked, fn, lambda g: g, compiler_options, params, parts),
        )
        return out

    return run


def chunked_value_and_grad(loss, params, *arrays, chunk=None, blocks=None, compiler_options=None):
    """Value and gradient w.r.t. ``params`` of a loss that sums over samples, in compiled chunks.

    ``loss(params, *arrays)`` must be a scalar that is a sum of per-sample terms (e.g.
    ``jnp.sum(w * (hairjax.bcsdf(p, wo, wi, h) - target) ** 2)`` with w and target among the
    arrays), so that the total is the sum over chunks. Returns ``(value, grad)`` as
    ``jax.value_and_grad(loss)(params, *arrays)`` would, with ``grad`` shaped like ``params``.
    ``chunk=None``: 2^16 samples in float32, 2^15 in float64 on CPU, all in one call on other
    backends. ``blocks``: each call sums the
    value and gradient of this many independent consecutive sub-blocks of its chunk;
    ``None``: on CPU one per 2^15 samples (2^14 in float64), at most 2, elsewhere 1.
    ``compiler_options`` as for :func:`chunked`.
    """
    _check_blocks(blocks)
    _, parts = _split(arrays, _default_chunk(GRADIENT_CHUNK, arrays) if chunk is None else chunk)
    vg = _cached(
        _value_and_grad,
        loss,
        lambda g: _value_and_grad_in_blocks(g, blocks),
        compiler_options,
        variant=blocks,
    )
    outs = [vg(params, *part) for part in parts]
    value, grad = _summed(outs)
    _validate.raise_failed(
        [f for (_, f), _ in outs],
        _rerun_checked(_value_and_grad_checked, loss, jax.value_and_grad, compiler_options, params, parts),
    )
    return value, grad
