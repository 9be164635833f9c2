"""Machine-tuned constants: every size chosen for speed on a particular machine, in one table.

None of these changes a value beyond rounding (a different split of a sum, a different
layout); they change only how fast hairjax runs. They were chosen on a 2-core x86-64 CPU with
AVX-512 and a 32 MB L3 cache (docs/performance.md gives the machine and the figures).

==========================  ===========  ===============================================
name                        value        what it sizes
==========================  ===========  ===============================================
FORWARD_CHUNK               2^18         samples per compiled call of ``chunked`` (float32;
                                         halved per doubling of the dtype's width): one
                                         call's intermediates fit the last-level cache
GRADIENT_CHUNK              2^16         the same for ``chunked_value_and_grad``
FORWARD_BLOCK, _BLOCKS      2^16, 4      independent sub-blocks per forward call (one per
                                         FORWARD_BLOCK samples, at most _BLOCKS), so that
                                         every core has work; CPU only
GRADIENT_BLOCK, _BLOCKS     2^15, 2      the same for the gradient's calls
BLOCK_ALIGN                 256          sub-blocks start at multiples of this many samples
FIT_ROW_COST                10           the fit's per-row work (path quantities) relative
                                         to its per-sample work, which sets its row length
SIMULATE_NODE_EVALUATIONS   2e6          far-field node evaluations per compiled call of
                                         ``simulate`` (one shape, one compilation)
SELECT_PROGRAMS             64           compiled configurations ``select_model`` keeps
SPECTRAL_TABLES             64           wavelength grids whose colour matrix is kept
==========================  ===========  ===============================================

Retuning on another machine: run ``experiments/benchmarks/bench_gradient_chunks.py`` (chunk and
block sizes of the gradient), ``experiments/benchmarks/bench_bcsdf.py`` (the forward's chunk
and blocks: compare ``hairjax.chunked(hairjax.bcsdf, chunk=..., blocks=...)`` rows) and
``experiments/benchmarks/bench_fit.py`` (the fit's row cost: time a warm fit with other
values), then edit the values here. Sizes are per sample of the driver's input; the chunked
drivers scale them down for float64 (``hairjax._chunked._default_chunk``). The cache-related
sizes scale with the last-level cache per core; the block counts with the number of cores
that XLA's CPU runtime uses side by side.
"""

FORWARD_CHUNK = 1 << 18
GRADIENT_CHUNK = 1 << 16
FORWARD_BLOCK = 1 << 16
FORWARD_BLOCKS = 4
GRADIENT_BLOCK = 1 << 15
GRADIENT_BLOCKS = 2
BLOCK_ALIGN = 256
FIT_ROW_COST = 10
SIMULATE_NODE_EVALUATIONS = 2_000_000
SELECT_PROGRAMS = 64
SPECTRAL_TABLES = 64
