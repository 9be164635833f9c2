"""Peer implementations for tests and benchmarks: Mitsuba 3's ``hair`` BSDF.

This is a plain helper module (not a test file). Every evaluation runs in a child process
(``python tests/peers.py --serve``, one per test process, started on first use), so that a
peer that aborts cannot take the caller down: an LLVM that Dr.Jit loads but cannot compile
with (Debian's libLLVM 15: ``LLVM ERROR: Cannot select ... fmaximum``) aborts the process
that runs the kernel, for some parameter sets and not others, and no ``try`` in that process
could catch it. When the child dies, or Mitsuba is missing, the call raises
:class:`PeerUnavailable` with the reason and the install hint; tests/conftest.py turns that
into a skip. ::

    import peers
    ok, reason = peers.mitsuba_status("llvm_ad_rgb")   # a probe eval, grad and sample
    value = peers.mitsuba_hair_eval(wi, wo, eta=1.55, sigma_a=(0.2, 0.4, 0.8),
                                    beta_m=0.3, beta_n=0.3, alpha_deg=2.0)

Install: ``pip install mitsuba`` (the wheel ships drjit and all variants) and, for the
vectorised ``llvm_*`` variants, a libLLVM that Dr.Jit can compile with: Debian's
``apt-get install -y libllvm19`` (libLLVM 14 is refused by Dr.Jit as too old; 15 loads and
then aborts). No environment variable is needed: Dr.Jit globs
``/usr/lib/{x86_64-linux-gnu,aarch64-linux-gnu,wsl/lib}/libLLVM*.so.*`` and finds
``libLLVM.so.19.1``; ``DRJIT_LIBLLVM_PATH=/path/to/libLLVM.so`` overrides the search (the
child inherits the environment). ``scalar_rgb`` needs no LLVM. Verified with mitsuba 3.9.1 /
drjit 1.5.0. All Mitsuba variants used here compute in float32.

What Mitsuba's ``hair`` plugin computes (src/bsdfs/hair.cpp,
include/mitsuba/core/warp.h; transcribed in numpy and checked against the
installed 3.9.1 to float32 precision over random directions on the whole
sphere, incl. wi.z < 0, several parameter sets, tilt of both signs)
==========================================================================

Parameters (plugin property -> internal):
  ``longitudinal_roughness`` = beta_m, ``azimuthal_roughness`` = beta_n (both
  must lie in [0, 1], else the constructor throws), ``scale_tilt`` = alpha in
  DEGREES (default 2), ``int_ior``/``ext_ior`` -> m_eta = int_ior / ext_ior
  (defaults amber 1.55 / air 1.000277; int_ior == ext_ior throws, so eta=1 is
  impossible), ``sigma_a`` (RGB texture; values > 1 are fine) times ``scale``
  (default 1).  Without ``sigma_a`` it uses pigments: sigma_a =
  eumelanin*(0.419, 0.697, 1.37) + pheomelanin*(0.187, 0.4, 1.05).  We pass
  ext_ior=1, int_ior=eta, scale=1, so m_eta = eta and sigma_a is used as is.
  ``mi.traverse`` keys: ``eta`` (m_eta itself), ``sigma_a.value``,
  ``longitudinal_roughness``, ``azimuthal_roughness``, ``scale_tilt``
  (+ eumelanin, pheomelanin, use_pigmentation, scale).

Frame (local shading frame, unit vectors assumed, never normalised):
  y = fiber TANGENT, z = normal, x = the other normal-plane axis.
  sin(theta) = w.y, cos(theta) = safe_sqrt(1 - w.y^2) (>= 0).
  phi(w) = atan2(w.z, w.x).
  theta_i, phi_i, h, gamma_i are all taken from si.wi (our ``wi``, toward the
  viewer); only theta_o (= asin(wo.y)) and phi_o = atan2(wo.z, wo.x) come from
  ``wo``.  The model is NOT reciprocal (flag NonSymmetric).

h and gamma_i:
  proj = safe_sqrt(wi.x^2 + wi.z^2);  g = safe_acos(wi.z / proj)  (g = 0 if
  proj == 0);  gamma_i = +g if wi.x < 0 else -g;  h = sin(gamma_i).
  Hence h = -wi.x / sqrt(wi.x^2 + wi.z^2) and gamma_i = atan2(-wi.x, wi.z)
  in (-pi, pi] (= phi_i - pi/2).  NOTE: for wi.z < 0, gamma_i != asin(h)
  (|gamma_i| > pi/2); gamma_i itself (not asin(h)) enters the azimuthal
  term.  cos(gamma_i) used in Fresnel is safe_sqrt(1 - h^2) >= 0.

Refraction (with eta = m_eta):
  sin_theta_t = sin_theta_i / eta;  cos_theta_t = safe_sqrt(1 - sin_theta_t^2)
  eta_p = safe_sqrt(eta^2 - sin_theta_i^2) / cos_theta_i
  sin_gamma_t = h / eta_p;  cos_gamma_t = safe_sqrt(1 - sin_gamma_t^2);
  gamma_t = safe_asin(sin_gamma_t)
  T = exp(-sigma_a * 2 cos_gamma_t / cos_theta_t)      (per RGB channel)

A_p (P_MAX = 3):
  f = FresnelDielectric(cos = cos_theta_i * safe_sqrt(1 - h^2), eta)  -- the
  FULL eta (not eta_p) and the cosine cos(theta_i)*cos(gamma_i) (as pbrt-v3).
  Mitsuba's fresnel(): eta_ti = 1/eta, cos_t = safe_sqrt(1 - (1-c^2)/eta^2),
  a_s = (c - eta cos_t)/(c + eta cos_t), a_p = (cos_t - eta c)/(cos_t + eta c),
  F = (a_s^2 + a_p^2)/2; F = 1 if c == 0 (F = 0 if eta == 1).
  A0 = f;  A1 = (1-f)^2 T;  A2 = A1 T f;  A3 = A2 f T / (1 - T f).

Roughness maps:
  v0 = (0.726 bm + 0.812 bm^2 + 3.7 bm^20)^2;  v1 = v0/4;  v2 = 4 v0;
  v3 = v2 = 4 v0.  Logistic scale
  s = sqrt(pi/8) * (0.265 bn + 1.194 bn^2 + 5.372 bn^22).

Tilt (alpha in degrees, applied to wi's longitudinal angle, only inside M_p):
  sin_a[0] = sin(deg2rad(alpha)), cos_a[0] = safe_sqrt(1 - sin_a[0]^2),
  then double-angle recursion sin_a[k] = 2 cos_a[k-1] sin_a[k-1],
  cos_a[k] = cos_a[k-1]^2 - sin_a[k-1]^2 (k=1,2 -> 2 alpha, 4 alpha).
  p=0 (R):   sin' = st cos(2a) - ct sin(2a);  cos' = ct cos(2a) + st sin(2a)
  p=1 (TT):  sin' = st cos(a)  + ct sin(a);   cos' = ct cos(a)  - st sin(a)
  p=2 (TRT): sin' = st cos(4a) + ct sin(4a);  cos' = ct cos(4a) - st sin(4a)
  then cos' = |cos'|.  (st, ct = sin/cos theta_i.)  Tilted direction
  wi_p = (cos' cos phi_i, sin', cos' sin phi_i).  The residual (p=3) uses the
  untilted si.wi.  A_p, gamma, T use the untilted theta_i.

M_p = square_to_rough_fiber_pdf(wo, wi_p, tangent=(0,1,0), kappa = 1/v_p):
  si = wi_p.y, so = wo.y, ci = sqrt(1 - si^2), co = sqrt(1 - so^2),
  c = ci co kappa,  s = si so kappa   (note the MINUS sign below: exp(-s))
  kappa > 10:  M = exp(-s + log_i0(c) - kappa + 0.6931 + log(kappa/2)) / (2 pi)
  else:        M = exp(-s) * i0(c) * kappa / (2 sinh(kappa)) / (2 pi)
  i0(x) = 1 + sum_{i=1..10} x^(2i) / (4^i (i!)^2)   (11 terms incl. the 1;
          computed as result=1, xi=x^2, denom=4; loop i=1..10: result +=
          xi/denom; xi *= x^2; denom *= 4 (i+1)^2)
  log_i0(x) = x + 0.5*(log(1/(2 pi x)) + 1/(8x))  if x > 12  else log(i0(x))
  (0.6931 is the float literal, not ln 2 exactly.)

N_p (p < 3), trimmed logistic:
  Phi = 2 p gamma_t - 2 gamma_i + p pi;  phi = (phi_o - phi_i) - Phi
  phi = fmod(phi, 2pi); if phi < pi: phi += 2pi; then if phi > pi: phi -= 2pi
  (net: wrapped to (-pi, pi]).
  N = logistic(phi, s) / (cdf(pi) - cdf(-pi)),
  logistic(x, s) = exp(-|x|/s) / (s (1 + exp(-|x|/s))^2),
  cdf(x) = 1 / (1 + exp(-x/s)).

eval:
  value = sum_{p=0..2} M_p(wi_p, wo) * 2pi * A_p * N_p  +  M_3(wi, wo) * A_3
  i.e. with the 1/(2pi) inside M: sum M~_p A_p N_p + M~_3 A_3 / (2pi), where
  M~ is d'Eon's normalised longitudinal lobe.  The residual lobe has NO
  azimuthal term (uniform 1/(2pi)) and uses v3 = 4 v0 and untilted wi.
  No division by any cosine and no multiplication by one: this IS
  Mitsuba's cosine-weighted eval (pbrt-v3's f() divides by |cos| and its
  integrator multiplies it back; Mitsuba does neither).  No hemisphere test
  (both signs of wi.z / wo.z are evaluated); NaN or Inf per channel -> 0
  (e.g. float32 grazing h = +-1 with sigma_a = 0 gives f = 1, T = 1,
  A3 = inf -> that channel 0).  ctx: only ``ctx.is_enabled(Glossy)`` is
  checked (else 0); TransportMode and component index are ignored.  eval
  reads only si.wi (and si.wavelengths in spectral variants; the constant
  sigma_a texture ignores si.uv); si.n, si.sh_frame, si.uv are unused.
  pdf()/sample() choose p with weights luminance(A_p)/sum luminance(A_p).
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import math
import os
import pickle
import select
import struct
import subprocess
import sys
import tempfile
import time

import numpy as np

__all__ = [
    "INSTALL_HINT",
    "MITSUBA_VARIANTS",
    "PeerUnavailable",
    "mitsuba_hair_eval",
    "mitsuba_hair_grad",
    "mitsuba_hair_sample",
    "mitsuba_status",
    "mitsuba_traverse",
    "mitsuba_variants",
]

MITSUBA_VARIANTS = ("llvm_ad_rgb", "scalar_rgb")

INSTALL_HINT = (
    "install the Mitsuba peer with `pip install mitsuba` and, for its vectorised llvm_ad_rgb "
    "variant, a libLLVM Dr.Jit can compile with (Debian: `apt-get install -y libllvm19`; "
    "the stock libLLVM 14 and 15 do not work; or set DRJIT_LIBLLVM_PATH=/path/to/libLLVM.so)"
)

# Seconds one peer call may take before its process is taken as hung (the largest test call,
# 2000 pairs, takes well under a second once Mitsuba is imported).
CALL_TIMEOUT_S = 600.0


class PeerUnavailable(RuntimeError):
    """The peer cannot be used here: Mitsuba is missing, lacks the variant, or its process
    died (aborted, killed or hung) while evaluating; the message says which, and how to
    install it."""


class PeerError(RuntimeError):
    """The peer raised an ordinary exception (e.g. a parameter out of its range)."""


# ---------------------------------------------------------------------------------------
# In-process helpers: they run inside the peer's child process, and in the benchmarks,
# which time Mitsuba in their own process.


def _import_mitsuba():
    try:
        import drjit  # noqa: F401
        import mitsuba  # noqa: F401
    except Exception as exc:  # ImportError, or a broken binary wheel
        return None, None, f"{type(exc).__name__}: {exc}"
    return mitsuba, drjit, None


@contextlib.contextmanager
def _variant(name):
    """Temporarily switch Mitsuba's global variant (restored afterwards)."""
    mi, _, _ = _import_mitsuba()
    old = mi.variant()
    mi.set_variant(name)
    try:
        yield mi
    finally:
        if old is not None and old != name:
            mi.set_variant(old)


def _bsdf_dict(eta, sigma_a, beta_m, beta_n, alpha_deg):
    sigma_a = np.broadcast_to(np.asarray(sigma_a, dtype=float), (3,))
    return {
        "type": "hair",
        "sigma_a": {"type": "rgb", "value": [float(x) for x in sigma_a]},
        "scale": 1.0,
        "int_ior": float(eta),
        "ext_ior": 1.0,
        "longitudinal_roughness": float(beta_m),
        "azimuthal_roughness": float(beta_n),
        "scale_tilt": float(alpha_deg),
    }


def _dirs(wi, wo):
    wi = np.atleast_2d(np.asarray(wi, dtype=np.float32))
    wo = np.atleast_2d(np.asarray(wo, dtype=np.float32))
    wi, wo = np.broadcast_arrays(wi, wo)
    if wi.ndim != 2 or wi.shape[1] != 3:
        raise ValueError(f"directions must be (N, 3), got {wi.shape}")
    return np.ascontiguousarray(wi), np.ascontiguousarray(wo)


def _vec(mi, a):
    """(N, 3) float32 numpy -> mi.Vector3f of width N."""
    return mi.Vector3f(
        np.ascontiguousarray(a[:, 0]), np.ascontiguousarray(a[:, 1]), np.ascontiguousarray(a[:, 2])
    )


def _si(mi, dr, wi):
    si = dr.zeros(mi.SurfaceInteraction3f, wi.shape[0])
    si.wi = _vec(mi, wi)
    return si


class _Unavailable(Exception):
    """Raised in the child when Mitsuba or the variant is missing (sent back as a reason)."""


def _mitsuba_for(variant):
    mi, dr, err = _import_mitsuba()
    if mi is None:
        raise _Unavailable(f"mitsuba is not importable ({err})")
    if variant not in mi.variants():
        raise _Unavailable(f"variant {variant} is not compiled into this Mitsuba wheel")
    if variant.startswith("llvm") and not dr.has_backend(dr.JitBackend.LLVM):
        raise _Unavailable("Dr.Jit found no usable libLLVM shared library")
    mi.set_variant(variant)
    return mi, dr


def _eval_here(variant, wi, wo, params):
    mi, dr = _mitsuba_for(variant)
    bsdf = mi.load_dict(_bsdf_dict(**params))
    ctx = mi.BSDFContext()
    if variant.startswith("scalar"):
        out = np.empty((wi.shape[0], 3))
        si = mi.SurfaceInteraction3f()
        for i in range(wi.shape[0]):
            si.wi = mi.Vector3f(*map(float, wi[i]))
            out[i] = np.asarray(bsdf.eval(ctx, si, mi.Vector3f(*map(float, wo[i]))), dtype=float).reshape(3)
        return out
    val = bsdf.eval(ctx, _si(mi, dr, wi), _vec(mi, wo))
    return np.asarray(val, dtype=np.float64).reshape(3, -1).T.copy()


_GRAD_KEYS = {
    "eta": "eta",
    "sigma_a": "sigma_a.value",
    "beta_m": "longitudinal_roughness",
    "beta_n": "azimuthal_roughness",
    "alpha_deg": "scale_tilt",
}


def _grad_here(variant, wi, wo, params):
    mi, dr = _mitsuba_for(variant)
    bsdf = mi.load_dict(_bsdf_dict(**params))
    traversed = mi.traverse(bsdf)
    for key in _GRAD_KEYS.values():
        x = traversed[key]
        dr.enable_grad(x)
        traversed[key] = x
    traversed.update()
    val = bsdf.eval(mi.BSDFContext(), _si(mi, dr, wi), _vec(mi, wo))
    dr.backward(dr.sum(val.x + val.y + val.z))
    out = {}
    for name, key in _GRAD_KEYS.items():
        g = np.asarray(dr.grad(traversed[key]), dtype=np.float64).reshape(-1)
        out[name] = g if name == "sigma_a" else float(g[0])
    out["alpha"] = out["alpha_deg"] * 180.0 / math.pi
    return out


def _sample_here(variant, wi, u1, u2, params):
    mi, dr = _mitsuba_for(variant)
    bsdf = mi.load_dict(_bsdf_dict(**params))
    u2 = np.ascontiguousarray(u2)
    bs, w = bsdf.sample(
        mi.BSDFContext(),
        _si(mi, dr, wi),
        mi.Float(u1),
        mi.Point2f(np.ascontiguousarray(u2[:, 0]), np.ascontiguousarray(u2[:, 1])),
    )
    return {
        "wo": np.asarray(bs.wo, dtype=np.float64).reshape(3, -1).T.copy(),
        "pdf": np.asarray(bs.pdf, dtype=np.float64).reshape(-1),
        "weight": np.asarray(w, dtype=np.float64).reshape(3, -1).T.copy(),
    }


def _traverse_here(variant, bsdf_dict, keys):
    mi, _ = _mitsuba_for(variant)
    traversed = mi.traverse(mi.load_dict(bsdf_dict))
    return {key: np.asarray(traversed[key], dtype=np.float64) for key in keys}


_PROBE_PARAMS = dict(eta=1.55, sigma_a=(0.2, 0.4, 0.8), beta_m=0.1, beta_n=0.05, alpha_deg=-3.0)


def _probe_here(variant):
    """What the tests call, on 64 pairs over the whole sphere, with tilt and low roughness:
    eval, and for the AD variants grad and sample. Returns nothing: it either runs or the
    reason comes back (or the process dies, which the parent reports)."""
    _mitsuba_for(variant)
    rng = np.random.default_rng(0)  # array inputs: Dr.Jit folds literal constants away
    wi, wo = (_random_dirs(rng, 64).astype(np.float32) for _ in range(2))
    _eval_here(variant, wi, wo, _PROBE_PARAMS)
    if "_ad_" in variant:
        _grad_here(variant, wi, wo, _PROBE_PARAMS)
        u1, u2 = rng.random(64).astype(np.float32), rng.random((64, 2)).astype(np.float32)
        _sample_here(variant, wi, u1, u2, _PROBE_PARAMS)


_HANDLERS = {
    "eval": _eval_here,
    "grad": _grad_here,
    "sample": _sample_here,
    "traverse": _traverse_here,
    "probe": _probe_here,
}


# ---------------------------------------------------------------------------------------
# The child process and its protocol: length-prefixed pickles on the child's stdin and on
# a copy of its stdout; whatever Mitsuba or LLVM prints goes to stderr, kept in a file.

_HEADER = struct.Struct("<Q")


def _write_frame(stream, obj):
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)) + data)
    stream.flush()


def _serve():
    """The child's loop: read (name, args), run the handler, reply (kind, payload)."""
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # stray prints must not corrupt the replies
    inp = sys.stdin.buffer
    while True:
        header = inp.read(_HEADER.size)
        if len(header) < _HEADER.size:
            return  # the parent closed the pipe
        name, args = pickle.loads(inp.read(_HEADER.unpack(header)[0]))
        try:
            reply = ("ok", _HANDLERS[name](*args))
        except _Unavailable as exc:
            reply = ("unavailable", str(exc))
        except Exception as exc:  # Mitsuba's exceptions need not pickle: send the text
            reply = ("error", f"{type(exc).__name__}: {exc}")
        _write_frame(out, reply)


class _Died(Exception):
    pass


def _informative(text):
    """The line of a dead child's stderr that says why (LLVM's DAG dump lines are skipped)."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("0x")]
    for key in ("LLVM ERROR", "Fatal Python error", "jit_llvm_init", "Error", "error"):
        for ln in lines:
            if key in ln:
                return ln[:300]
    return lines[-1][:300] if lines else "no output"


class _Child:
    def __init__(self):
        self.stderr = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(
            [sys.executable, os.path.abspath(__file__), "--serve"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self.stderr,
        )

    def _read(self, n, deadline):
        buf = bytearray()
        fd = self.proc.stdout.fileno()
        while len(buf) < n:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                self.proc.kill()
                raise _Died(f"no answer in {CALL_TIMEOUT_S:.0f} s")
            chunk = os.read(fd, n - len(buf))
            if not chunk:
                raise _Died(self._death())
            buf += chunk
        return bytes(buf)

    def _death(self):
        code = self.proc.wait()
        self.stderr.seek(0)
        return f"exit {code}: {_informative(self.stderr.read().decode(errors='replace'))}"

    def stderr_since(self, pos):
        self.stderr.seek(pos)
        return self.stderr.read().decode(errors="replace")

    def call(self, name, *args):
        """(kind, payload) from the child; _Died if it dies or hangs."""
        deadline = time.monotonic() + CALL_TIMEOUT_S
        try:
            _write_frame(self.proc.stdin, (name, args))
        except (BrokenPipeError, OSError):
            raise _Died(self._death()) from None
        (n,) = _HEADER.unpack(self._read(_HEADER.size, deadline))
        return pickle.loads(self._read(n, deadline))

    def close(self):
        with contextlib.suppress(Exception):
            self.proc.stdin.close()
            self.proc.wait(timeout=10)
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


_child = None
_broken = {}  # variant -> why it cannot be used here (fixed for the life of this process)


def _call(variant, name, *args):
    global _child
    if variant in _broken:
        raise PeerUnavailable(_broken[variant])
    if _child is None:
        _child = _Child()
        atexit.register(_child.close)
    pos = _child.stderr.seek(0, os.SEEK_END)
    try:
        kind, payload = _child.call(name, variant, *args)
    except _Died as died:
        _child = None
        llvm = os.environ.get("DRJIT_LIBLLVM_PATH")
        where = f" (DRJIT_LIBLLVM_PATH={llvm})" if llvm else ""
        _broken[variant] = f"Mitsuba's {variant} peer process died in {name}{where}, {died}; {INSTALL_HINT}"
        raise PeerUnavailable(_broken[variant]) from None
    if kind == "ok":
        return payload
    if kind == "unavailable":
        said = _informative(_child.stderr_since(pos))
        _broken[variant] = (
            f"Mitsuba {variant} unavailable ({payload}"
            + (f"; Dr.Jit: {said}" if said != "no output" else "")
            + f"); {INSTALL_HINT}"
        )
        raise PeerUnavailable(_broken[variant])
    raise PeerError(f"Mitsuba {variant} {name}: {payload}")


# ---------------------------------------------------------------------------------------
# The public functions (each call runs in the child).


@functools.lru_cache(maxsize=None)
def mitsuba_status(variant="llvm_ad_rgb"):
    """(True, description) if ``variant`` evaluates, differentiates and samples here (a
    64-pair probe, in the child process), else (False, reason with the install hint)."""
    if variant not in MITSUBA_VARIANTS:
        raise ValueError(f"variant must be one of {MITSUBA_VARIANTS}, got {variant!r}")
    try:
        _call(variant, "probe")
    except PeerUnavailable as exc:
        return False, str(exc)
    except PeerError as exc:
        return False, f"{exc}; {INSTALL_HINT}"
    return True, f"Mitsuba peer available ({variant})"


def mitsuba_variants():
    """The variants among ("llvm_ad_rgb", "scalar_rgb") that pass :func:`mitsuba_status`."""
    return [v for v in MITSUBA_VARIANTS if mitsuba_status(v)[0]]


def __getattr__(name):
    if name == "MITSUBA_SKIP_REASON":  # computed on first use: it starts the child
        return "; ".join(mitsuba_status(v)[1] for v in MITSUBA_VARIANTS)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def mitsuba_hair_eval(wi, wo, *, eta, sigma_a, beta_m, beta_n, alpha_deg, variant="llvm_ad_rgb"):
    """Mitsuba ``hair`` BSDF ``eval`` (cosine-weighted, as Mitsuba returns it).

    wi, wo: (N, 3) unit vectors in Mitsuba's local shading frame (y = fiber
    tangent, z = normal); ``wi`` is si.wi (toward the viewer), ``wo`` the other
    direction.  eta = int_ior (ext_ior = 1), sigma_a: RGB absorption (3,),
    beta_m / beta_n in [0, 1], alpha_deg: scale tilt in degrees.
    Returns float64 numpy (N, 3) (computed in float32 by Mitsuba).
    llvm variants: one vectorised call; scalar variants: a loop in the child.
    Raises PeerUnavailable when the peer is missing or its process dies.
    """
    wi, wo = _dirs(wi, wo)
    params = dict(eta=eta, sigma_a=sigma_a, beta_m=beta_m, beta_n=beta_n, alpha_deg=alpha_deg)
    return _call(variant, "eval", wi, wo, params)


def mitsuba_hair_grad(wi, wo, *, eta, sigma_a, beta_m, beta_n, alpha_deg, variant="llvm_ad_rgb"):
    """Gradients of sum(eval) (over all N and the 3 channels), via Dr.Jit AD.

    Same inputs as :func:`mitsuba_hair_eval`; ``variant`` must be an ``*_ad_*``
    variant.  Returns a dict of float64 numpy values:
      "eta" (scalar; d/d m_eta = d/d int_ior since ext_ior = 1),
      "sigma_a" (3,), "beta_m", "beta_n" (scalars),
      "alpha_deg" (d/d alpha in degrees, the plugin's unit) and
      "alpha" (d/d alpha in radians = alpha_deg-gradient * 180/pi).
    All five parameters are differentiable in the plugin (``mi.traverse``
    marks them Differentiable; the roughness maps v_p, s and the tilt
    sin/cos are recomputed with AD in ``parameters_changed``).  The AD also
    flows through the plugin's NaN/Inf -> 0 select, and is float32.
    """
    if "_ad_" not in variant:
        raise ValueError(f"variant {variant!r} has no AD; use llvm_ad_rgb")
    wi, wo = _dirs(wi, wo)
    params = dict(eta=eta, sigma_a=sigma_a, beta_m=beta_m, beta_n=beta_n, alpha_deg=alpha_deg)
    return _call(variant, "grad", wi, wo, params)


def mitsuba_hair_sample(wi, u1, u2, *, eta, sigma_a, beta_m, beta_n, alpha_deg, variant="llvm_ad_rgb"):
    """Mitsuba ``hair`` ``bsdf.sample(ctx, si, u1, u2)``, vectorised.

    wi: (N, 3) as in :func:`mitsuba_hair_eval`; u1: (N,) lobe-selection
    sample; u2: (N, 2).  Returns dict with "wo" (N, 3), "pdf" (N,),
    "weight" (N, 3) = eval / pdf (0 where pdf == 0).  llvm variants only.
    """
    if variant.startswith("scalar"):
        raise ValueError("mitsuba_hair_sample supports llvm variants only")
    wi = np.ascontiguousarray(np.atleast_2d(np.asarray(wi, dtype=np.float32)))
    u1 = np.ascontiguousarray(np.broadcast_to(np.asarray(u1, dtype=np.float32), (wi.shape[0],)))
    u2 = np.ascontiguousarray(np.broadcast_to(np.asarray(u2, dtype=np.float32), (wi.shape[0], 2)))
    params = dict(eta=eta, sigma_a=sigma_a, beta_m=beta_m, beta_n=beta_n, alpha_deg=alpha_deg)
    return _call(variant, "sample", wi, u1, u2, params)


def mitsuba_traverse(bsdf_dict, keys, *, variant="scalar_rgb"):
    """The values of ``mi.traverse(mi.load_dict(bsdf_dict))`` at ``keys``, as
    {key: float64 numpy array}."""
    return _call(variant, "traverse", bsdf_dict, tuple(keys))


def _random_dirs(rng, n):
    w = rng.normal(size=(n, 3))
    return w / np.linalg.norm(w, axis=1, keepdims=True)


def _main():
    """Sanity check + timing: ``python tests/peers.py``."""
    for v in MITSUBA_VARIANTS:
        print(v, mitsuba_status(v))
    variants = mitsuba_variants()
    if not variants:
        return
    kw = dict(eta=1.55, sigma_a=(0.2, 0.4, 0.8), beta_m=0.3, beta_n=0.3, alpha_deg=2.0)
    rng = np.random.default_rng(1)
    wi, wo = _random_dirs(rng, 5), _random_dirs(rng, 5)
    np.set_printoptions(precision=6, suppress=False, linewidth=120)
    for v in variants:
        print(v, "eval:\n", mitsuba_hair_eval(wi, wo, variant=v, **kw))
    if "llvm_ad_rgb" not in variants:
        return
    print("grad:", mitsuba_hair_grad(wi, wo, **kw))
    s = mitsuba_hair_sample(wi, rng.random(5), rng.random((5, 2)), **kw)
    print("sample pdf:", s["pdf"])

    n = 1_000_000
    wi, wo = _random_dirs(rng, n), _random_dirs(rng, n)
    mitsuba_hair_eval(wi, wo, **kw)  # warm-up (JIT compile)
    reps = 5
    t0 = time.perf_counter()
    for _ in range(reps):
        mitsuba_hair_eval(wi, wo, **kw)
    t_full = (time.perf_counter() - t0) / reps
    # kernel only, in this process: directions already on the Dr.Jit side
    with _variant("llvm_ad_rgb") as mi:
        import drjit as dr

        bsdf = mi.load_dict(_bsdf_dict(**kw))
        si = _si(mi, dr, wi.astype(np.float32))
        wo_v = _vec(mi, wo.astype(np.float32))
        dr.eval(si, wo_v)
        ctx = mi.BSDFContext()
        dr.eval(bsdf.eval(ctx, si, wo_v))
        dr.sync_thread()
        t0 = time.perf_counter()
        for _ in range(reps):
            r = bsdf.eval(ctx, si, wo_v)
            dr.eval(r)
            dr.sync_thread()
        t_kernel = (time.perf_counter() - t0) / reps
    print(
        f"llvm_ad_rgb, N={n}, {os.cpu_count()} CPU cores: "
        f"mitsuba_hair_eval {t_full / n * 1e9:.1f} ns/eval (incl. the transfer to and from the "
        f"child process and load_dict); kernel only {t_kernel / n * 1e9:.1f} ns/eval"
    )


if __name__ == "__main__":
    if sys.argv[1:] == ["--serve"]:
        _serve()
    else:
        _main()
