"""The ``hairjax`` command: fit, simulate, export, demo (``docs/fitting.md``).

    hairjax fit DATA.csv --out RESULT.json [--free eta,sigma_a,...] [--init INIT.json|k=v,...] [--plot FIG.png]
                     [--cross-section circle|ellipse|random]
    hairjax simulate --out DATA.csv [--source model|reference] [--eta 1.55 ...] [--aspect 0.7 --rotation-deg 30]
    hairjax export RESULT.json --to pbrt|mitsuba|blender [--out FILE]
    hairjax demo [--plot FIG.png]

Exit status: 0 success; 2 bad input (a file or an argument: the message names the line,
column or option; nothing is written); 3 with ``--strict`` when the fit ran but is not
trustworthy; 1 an unexpected error. Computations run in float64. Compiled XLA programs are
cached in ``$HAIRJAX_CACHE`` (default ``~/.cache/hairjax/jax``; set it to ``off`` to disable),
so only the first run of a configuration pays the compilation (tens of seconds).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import threading
import time

from . import _cli_parser

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT, EXIT_UNTRUSTWORTHY = 0, 1, 2, 3


class InputError(Exception):
    """A problem with the user's input, reported without a traceback (exit status 2)."""


# --- Progress -------------------------------------------------------------------------------


class Progress:
    """Stage messages on stderr; a stage that runs longer than ``after`` seconds shows a clock."""

    def __init__(self, quiet=False, stream=None, after=2.0):
        self.quiet = quiet
        self.stream = sys.stderr if stream is None else stream
        self.after = after
        self.t0 = time.perf_counter()

    def say(self, msg):
        if not self.quiet:
            print(f"[{time.perf_counter() - self.t0:6.1f} s] {msg}", file=self.stream, flush=True)

    @contextlib.contextmanager
    def stage(self, label):
        self.say(label + " ...")
        if self.quiet:
            yield
            return
        done = threading.Event()
        start = time.perf_counter()
        tty = hasattr(self.stream, "isatty") and self.stream.isatty()

        def tick():
            if done.wait(self.after):
                return
            period = 1.0 if tty else 5.0
            while not done.is_set():
                elapsed = time.perf_counter() - start
                if tty:
                    print(f"\r    ... {elapsed:5.0f} s", end="", file=self.stream, flush=True)
                else:
                    print(f"    ... still working ({elapsed:.0f} s)", file=self.stream, flush=True)
                done.wait(period)
            if tty:
                print("", file=self.stream, flush=True)

        thread = threading.Thread(target=tick, daemon=True)
        thread.start()
        try:
            yield
        finally:
            done.set()
            thread.join()
            self.say(f"{label}: done in {time.perf_counter() - start:.1f} s")


# --- JAX setup ------------------------------------------------------------------------------


def _setup_jax():
    import jax

    from ._compile import use_persistent_cache

    jax.config.update("jax_enable_x64", True)
    use_persistent_cache()


# --- Argument helpers -----------------------------------------------------------------------


def _floats(text, name, n=None):
    try:
        vals = [float(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        raise InputError(f"{name} must be comma-separated numbers, got {text!r}") from None
    if n is not None and len(vals) != n:
        raise InputError(f"{name} must have {n} values, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise InputError(f"{name} must be finite, got {text!r}")
    return vals


def _parse_init(text):
    """--init: a JSON file (a result or a dict of values) or key=value pairs."""
    if text is None:
        return None
    if os.path.exists(text):
        try:
            with open(text, encoding="utf-8") as f:
                obj = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(f"--init {text}: cannot read JSON ({e})") from None
        from . import io

        if isinstance(obj, dict) and isinstance(obj.get("params"), dict):
            return io.result_params(obj, source=text)  # a result file: the record's own reader
        if not isinstance(obj, dict):
            raise InputError(f"--init {text}: expected a JSON object")
        return {k: v for k, v in obj.items() if k in io.START_KEYS}
    out = {}
    for part in text.split(";") if ";" in text else _split_pairs(text):
        if not part.strip():
            continue
        if "=" not in part:
            raise InputError(
                f"--init must be a JSON file or key=value pairs (e.g. eta=1.5,beta_m=0.3), got {part!r}"
            )
        k, v = part.split("=", 1)
        k = k.strip()
        vals = _floats(v.replace(" ", ","), f"--init {k}")
        out[k] = vals if k == "sigma_a" else (vals[0] if len(vals) == 1 else vals)
    return out


def _split_pairs(text):
    """Split "eta=1.5,sigma_a=0.5 0.8 1.6,beta_m=0.3" at commas that start a new key."""
    parts, cur = [], ""
    for tok in text.split(","):
        if "=" in tok and cur:
            parts.append(cur)
            cur = tok
        else:
            cur = tok if not cur else cur + " " + tok
    if cur:
        parts.append(cur)
    return parts


def _check_out_dir(path, flag):
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise InputError(f"{flag} {path}: folder {folder} does not exist")


# --- Commands -------------------------------------------------------------------------------


def _print_result(result, truth=None, truth_scale=None, stream=None):
    stream = sys.stdout if stream is None else stream
    print(result.table(truth, truth_scale), file=stream)
    print(
        f"\nchi2/dof = {result.chi2_per_dof:.4g} (dof {result.dof}), solver {result.solver}: {result.result} after "
        f"{result.steps} steps, {result.seconds:.2f} s",
        file=stream,
    )
    if result.trustworthy and result.sigma_given:
        print(
            "verdict: trustworthy (converged, residuals consistent with the noise, all free parameters determined)",
            file=stream,
        )
    elif result.trustworthy:
        print(
            "verdict: trustworthy as far as can be checked without sigma (converged, all free parameters "
            "determined; the noise level was estimated from the residuals)",
            file=stream,
        )
    else:
        print("verdict: NOT trustworthy", file=stream)
    for w in result.warnings:
        print(f"  warning: {w}", file=stream)


def cmd_fit(args, progress):
    from . import io
    from ._fit import fit

    _check_out_dir(args.out, "--out")
    if args.plot:
        _check_out_dir(args.plot, "--plot")
    data = io.read_measurements(args.data)
    progress.say(
        f"read {args.data}: {data.num_samples} samples, channels {', '.join(data.channels)}"
        + ("" if data.sigma is not None else " (no sigma columns)")
    )
    init = _parse_init(args.init)
    if isinstance(init, dict) and args.init is not None and os.path.exists(args.init):
        # A previous result's shape starts a fit of the same kind only.
        keep = {"circle": (), "ellipse": ("aspect", "rotation_deg"), "random": ("aspect",)}[
            args.cross_section
        ]
        init = {k: v for k, v in init.items() if k not in ("aspect", "rotation_deg") or k in keep}
    wavelengths = None if args.wavelengths is None else _floats(args.wavelengths, "--wavelengths")
    with progress.stage("fitting (the first run of a configuration also compiles it)"):
        result = fit(
            data,
            init,
            free=args.free,
            solver=args.solver,
            loss=args.loss,
            loss_scale=args.loss_scale,
            absorption=args.absorption,
            wavelengths=wavelengths,
            order=args.order,
            starts=args.starts,
            max_steps=args.max_steps,
            aperture_deg=args.aperture,
            cross_section=args.cross_section,
        )
    io.write_result(args.out, result.to_dict())
    progress.say(f"wrote {args.out}")
    _print_result(result)
    if args.plot:
        from .plot import plot_fit

        with progress.stage(f"plotting {args.plot}"):
            plot_fit(args.plot, data, result, title=os.path.basename(args.data))
    return EXIT_UNTRUSTWORTHY if (args.strict and not result.trustworthy) else EXIT_OK


def _params_from_args(args):
    from ._color import sigma_a_from_melanin
    from ._params import HairParams, value_problems

    if args.sigma_a is not None and (args.eumelanin is not None or args.pheomelanin is not None):
        raise InputError("give either --sigma-a or --eumelanin/--pheomelanin, not both")
    if args.sigma_a is not None:
        sigma_a = _floats(args.sigma_a, "--sigma-a")
    else:
        import numpy as np

        eu = 1.3 if args.eumelanin is None else args.eumelanin
        ph = 0.0 if args.pheomelanin is None else args.pheomelanin
        problems = value_problems({"eumelanin": eu, "pheomelanin": ph}, "--")
        if problems:
            raise InputError("; ".join(problems))
        sigma_a = [float(x) for x in np.asarray(sigma_a_from_melanin(float(eu), float(ph)))]
    # The library's own ranges (hairjax._params.VALUE_RANGES), checked here so that a bad value
    # is a usage error (exit 2) rather than the library's run-time error.
    values = dict(
        eta=args.eta,
        sigma_a=sigma_a,
        beta_m=args.beta_m,
        beta_n=args.beta_n,
        scale=args.scale,
        alpha_deg=args.alpha_deg,
    )
    problems = value_problems(values, names={k: "--" + k.replace("_", "-") for k in values})
    if problems:
        raise InputError("; ".join(problems))
    return HairParams.from_degrees(
        eta=args.eta, sigma_a=sigma_a, beta_m=args.beta_m, beta_n=args.beta_n, alpha_deg=args.alpha_deg
    )


def _section_from_args(args):
    """The simulated fiber's section: the equal-area ellipse of --aspect (b / a) at --rotation-deg,
    or in the random orientation, or the circle."""
    from ._cross_section import Circle, Ellipse

    if args.aspect is None:
        if args.rotation_deg is not None or args.random_orientation:
            raise InputError("--rotation-deg and --random-orientation need --aspect")
        return Circle()
    if not (math.isfinite(args.aspect) and args.aspect > 0):
        raise InputError(f"--aspect must be finite and > 0, got {args.aspect!r}")
    if args.random_orientation and args.rotation_deg is not None:
        raise InputError("give either --rotation-deg or --random-orientation, not both")
    if args.rotation_deg is not None and not math.isfinite(args.rotation_deg):
        raise InputError(f"--rotation-deg must be finite, got {args.rotation_deg!r}")
    rotation = None if args.random_orientation else math.radians(args.rotation_deg or 0.0)
    return Ellipse(args.aspect**-0.5, args.aspect**0.5, rotation)


def cmd_simulate(args, progress):
    from . import io
    from ._simulate import scan_geometry, simulate

    _check_out_dir(args.out, "--out")
    params = _params_from_args(args)
    section = _section_from_args(args)
    aperture = args.aperture if args.aperture is not None else (0.0 if args.roughness == "lobes" else 0.5)
    try:
        geometry = scan_geometry(
            theta_i_deg=_floats(args.theta_i, "--theta-i"),
            cone_offsets_deg=_floats(args.cone_offsets, "--cone-offsets"),
            n_phi=args.n_phi,
            plane=not args.no_plane,
            n_theta=args.n_theta,
            rotations_deg=None if args.rotations is None else _floats(args.rotations, "--rotations"),
        )
    except ValueError as e:
        raise InputError(str(e)) from None
    label = (
        "tracing rays through the 3D fiber (hairjax.reference)"
        if args.source == "reference"
        else "evaluating the model"
    )
    with progress.stage(f"{label} for {geometry['theta_i'].size} readings"):
        try:
            data = simulate(
                params,
                geometry,
                source=args.source,
                scale=args.scale,
                noise_relative=args.noise,
                noise_additive=args.noise_additive,
                outlier_fraction=args.outliers,
                aperture_deg=aperture,
                seed=args.seed,
                rays=args.rays or (2048 if args.roughness == "lobes" else 400_000),
                cross_section=section,
                roughness=args.roughness,
            )
        except ValueError as e:
            raise InputError(str(e)) from None
    truth = {
        "eta": float(params.eta),
        "sigma_a": [float(x) for x in params.sigma_a],
        "beta_m": float(params.beta_m),
        "beta_n": float(params.beta_n),
        "alpha_deg": args.alpha_deg,
        "scale": args.scale,
    }
    if args.aspect is not None:
        truth["cross_section"] = "random" if args.random_orientation else "ellipse"
        truth["aspect"] = args.aspect
        if not args.random_orientation:
            truth["rotation_deg"] = args.rotation_deg or 0.0
    comments = [
        "hairjax simulate: synthetic goniophotometer readings (docs/fitting.md)",
        f"source={args.source} roughness={args.roughness} noise_relative={args.noise} "
        f"noise_additive={args.noise_additive} outliers={args.outliers} aperture_deg={aperture} seed={args.seed}",
        "truth: " + json.dumps(truth),
    ]
    io.write_measurements(args.out, data, comments=comments)
    progress.say(f"wrote {args.out} ({data.num_samples} samples)")
    return EXIT_OK


def cmd_export(args, progress):
    import warnings

    from . import io
    from .export import export

    result = io.read_result(args.result)
    wavelengths = None if args.wavelengths is None else _floats(args.wavelengths, "--wavelengths")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        text = export(result, args.to, wavelengths=wavelengths)
    for w in caught:  # what the renderer cannot take (e.g. an elliptical section), on stderr
        print(f"hairjax export: warning: {w.message}", file=sys.stderr)
    if args.out:
        _check_out_dir(args.out, "--out")
        io.atomic_write(args.out, text)
        progress.say(f"wrote {args.out}")
    else:
        sys.stdout.write(text)
    if not result.get("trustworthy", True):
        progress.say(
            "note: the fit in this result was marked NOT trustworthy: "
            + "; ".join(result.get("warnings", []))
        )
    return EXIT_OK


def cmd_demo(args, progress):
    from . import io
    from ._demo import BROWN_SCALE, brown_hair
    from ._fit import fit
    from ._simulate import scan_geometry, simulate
    from .plot import plot_fit

    if args.plot:
        _check_out_dir(args.plot, "--plot")
    truth = brown_hair()
    geometry = scan_geometry()
    label = (
        "tracing rays through the 3D fiber (hairjax.reference)"
        if args.source == "reference"
        else "simulating"
    )
    with progress.stage(
        f"{label}: {geometry['theta_i'].size} readings of a brown hair, 1 % noise, unknown scale"
    ):
        data = simulate(
            truth, geometry, source=args.source, scale=BROWN_SCALE, noise_relative=0.01, seed=args.seed
        )
    if args.csv:
        io.write_measurements(args.csv, data, comments=["hairjax demo data"])
    t = time.perf_counter()
    with progress.stage(
        "fitting with no initial guess (the first call in a process also traces and compiles)"
    ):
        fit(data, aperture_deg=0.5)
    first = time.perf_counter() - t
    t = time.perf_counter()
    with progress.stage("fitting again, as a compiled program"):
        result = fit(data, aperture_deg=0.5)
    wall = time.perf_counter() - t
    print(
        f"\nhairjax demo: {data.num_samples} samples x {data.num_channels} channels from "
        f"{'the 3D ray tracer' if args.source == 'reference' else 'the model'}; fit in {wall:.2f} s "
        f"(first call in this process {first:.1f} s, including tracing and compilation)\n"
    )
    _print_result(result, truth, BROWN_SCALE)
    if args.out:
        io.write_result(args.out, result.to_dict())
    if args.plot:
        with progress.stage(f"plotting {args.plot}"):
            plot_fit(
                args.plot,
                data,
                result,
                title=f"hairjax demo: brown hair, {args.source} data, fit in {wall:.1f} s",
            )
        print(f"\nfigure: {args.plot}")
    return EXIT_OK


def build_parser():
    return _cli_parser.build_parser(
        {"fit": cmd_fit, "simulate": cmd_simulate, "export": cmd_export, "demo": cmd_demo}
    )


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    progress = Progress(quiet=args.quiet)
    try:
        _setup_jax()
        return args.func(args, progress)
    except InputError as e:
        print(f"hairjax {args.command}: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print(f"hairjax {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - reported, not hidden: the class and message are printed
        from .io import MeasurementFileError

        if isinstance(e, (MeasurementFileError, ValueError, TypeError)):
            print(f"hairjax {args.command}: error: {e}", file=sys.stderr)
            if args.debug:
                raise
            return EXIT_INPUT
        if args.debug:
            raise
        print(
            f"hairjax {args.command}: unexpected error ({type(e).__name__}): {e}\n"
            "  (rerun with --debug for the traceback)",
            file=sys.stderr,
        )
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
