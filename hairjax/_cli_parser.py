"""The ``hairjax`` command's argument parser (the commands are in :mod:`hairjax.cli`)."""

import argparse


def build_parser(commands):
    """The ``hairjax`` argument parser; ``commands`` maps each subcommand's name to its function."""
    p = argparse.ArgumentParser(
        prog="hairjax", description="Fit hair-fiber scattering parameters to goniophotometer data."
    )
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.add_argument("--debug", action="store_true", help="show tracebacks of unexpected errors")
    sub = p.add_subparsers(dest="command", required=True)

    f = sub.add_parser("fit", help="fit a measurement CSV and write RESULT.json")
    f.add_argument("data", help="measurement CSV (docs/fitting.md)")
    f.add_argument("--out", required=True, help="result JSON (written atomically)")
    f.add_argument(
        "--free",
        default=None,
        help="comma-separated free parameters (default all): eta,sigma_a,beta_m,beta_n,alpha,scale "
        "(eumelanin,pheomelanin with --absorption melanin)",
    )
    f.add_argument(
        "--init",
        default=None,
        help="start: a JSON file (a result or a dict) or key=value pairs, e.g. "
        "'eta=1.5,beta_m=0.3,alpha_deg=2,sigma_a=0.5 0.8 1.6'; fixed parameters take their value from here",
    )
    f.add_argument("--plot", default=None, help="write a PNG of data and fit")
    f.add_argument("--solver", default="lm", choices=("lm", "gn", "dogleg", "bfgs"))
    f.add_argument(
        "--loss", default="linear", choices=("linear", "huber", "cauchy"), help="robust losses for outliers"
    )
    f.add_argument(
        "--loss-scale", type=float, default=3.0, help="soft threshold of the robust loss, in sigmas"
    )
    f.add_argument("--absorption", default="sigma_a", choices=("sigma_a", "melanin"))
    f.add_argument(
        "--wavelengths", default=None, help="nm per channel, for --absorption melanin with spectral channels"
    )
    f.add_argument(
        "--order",
        type=int,
        default=64,
        help="quadrature nodes over h (default 64; an elliptical section needs 256-512, docs/fitting.md §3)",
    )
    f.add_argument("--starts", type=int, default=3, help="solver starts (default 3)")
    f.add_argument("--max-steps", type=int, default=256)
    f.add_argument(
        "--aperture", type=float, default=0.0, help="detector aperture radius to model, degrees (default 0)"
    )
    f.add_argument(
        "--cross-section",
        default="circle",
        choices=("circle", "ellipse", "random"),
        help="the fiber's section: circle (default), ellipse (fits aspect and the mounting rotation; "
        "a rotation_deg column adds to it) or random (fits the aspect of a randomly oriented ellipse)",
    )
    f.add_argument("--strict", action="store_true", help="exit with status 3 if the fit is not trustworthy")
    f.set_defaults(func=commands["fit"])

    s = sub.add_parser("simulate", help="write synthetic goniophotometer readings as CSV")
    s.add_argument("--out", required=True)
    s.add_argument(
        "--source",
        default="model",
        choices=("model", "reference"),
        help="the model, or the independent 3D ray tracer",
    )
    s.add_argument("--eta", type=float, default=1.55)
    s.add_argument(
        "--sigma-a", default=None, help="r,g,b absorption per unit radius (default: eumelanin 1.3)"
    )
    s.add_argument("--eumelanin", type=float, default=None)
    s.add_argument("--pheomelanin", type=float, default=None)
    s.add_argument("--beta-m", type=float, default=0.25)
    s.add_argument("--beta-n", type=float, default=0.3)
    s.add_argument("--alpha-deg", type=float, default=2.5)
    s.add_argument("--scale", type=float, default=1.0, help="calibration factor applied to every reading")
    s.add_argument("--noise", type=float, default=0.01, help="relative noise std (default 0.01)")
    s.add_argument(
        "--noise-additive",
        type=float,
        default=0.0,
        help="additive noise std as a fraction of the channel peak",
    )
    s.add_argument("--outliers", type=float, default=0.0, help="fraction of readings multiplied by 2..5")
    s.add_argument(
        "--aperture",
        type=float,
        default=None,
        help="detector aperture radius, degrees (default 0.5; 0 with --roughness lobes)",
    )
    s.add_argument(
        "--aspect", type=float, default=None, help="an elliptical fiber: b / a of the equal-area ellipse"
    )
    s.add_argument(
        "--rotation-deg", type=float, default=None, help="its rotation about the axis, degrees (default 0)"
    )
    s.add_argument("--random-orientation", action="store_true", help="the ellipse in the random orientation")
    s.add_argument(
        "--rotations",
        default=None,
        help="rig rotations of the fiber, degrees: the scans repeated at each "
        "(written as a rotation_deg column)",
    )
    s.add_argument(
        "--roughness",
        default="spreads",
        choices=("spreads", "lobes"),
        help="--source reference: tilt and azimuthal spreads (default), or the model's lobes on the traced "
        "smooth fiber",
    )
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--theta-i", default="-40,-20,0,20,40", help="light inclinations, degrees")
    s.add_argument(
        "--cone-offsets", default="0,-10,10", help="azimuthal scans at theta_o = -theta_i + offset, degrees"
    )
    s.add_argument("--n-phi", type=int, default=90)
    s.add_argument("--n-theta", type=int, default=60)
    s.add_argument("--no-plane", action="store_true", help="no incidence-plane scans")
    s.add_argument(
        "--rays",
        type=int,
        default=None,
        help="--source reference: rays per light direction (default "
        "400000), or per detector direction with --roughness lobes (default 2048)",
    )
    s.set_defaults(func=commands["simulate"])

    e = sub.add_parser("export", help="renderer input from RESULT.json")
    e.add_argument("result")
    e.add_argument("--to", required=True, choices=("pbrt", "mitsuba", "blender"))
    e.add_argument("--out", default=None, help="file to write (default: stdout)")
    e.add_argument("--wavelengths", default=None, help="nm per channel, for a spectral sigma_a")
    e.set_defaults(func=commands["export"])

    d = sub.add_parser("demo", help="simulate a brown hair, fit it, print true vs fitted, write a figure")
    d.add_argument(
        "--plot", default="hairjax-demo.png", help="figure to write (default hairjax-demo.png; '' for none)"
    )
    d.add_argument("--source", default="model", choices=("model", "reference"))
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", default=None, help="also write the result JSON")
    d.add_argument("--csv", default=None, help="also write the simulated data")
    d.set_defaults(func=commands["demo"])
    return p
