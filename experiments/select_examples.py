"""A model no bigger than the scene needs: ``hairjax.select_model`` on a few typical scenes.

For each scene (a range of parameters) and field, asks for tolerance 1e-2 and prints the
chosen configuration, its probe error and measured cost against the library's default, then
checks the choice on held-out parameters drawn from the same range (seed 99) against the
reference (the converged model, hairjax.converged); a scene for which no candidate is within
the tolerance is listed with the refusal. Writes docs/figures/select_table.md. Timings: jit, 2^16 pairs
(near) / 2^12 (far), this machine, default XLA flags; compare within one run only. Run::

    python experiments/select_examples.py
"""

import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import hairjax  # noqa: E402
from hairjax._select import model_error, probe_pairs, reference_values, sample_params  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
OUT = os.path.join(ROOT, "docs", "figures", "select_table.md")
TOLERANCE = 1e-2

# sigma_a ranges per channel (RGB), roughness ranges: blond / dark, smooth / rough.
SCENES = {
    "blond, smooth": dict(sigma_a=((0.05, 0.1, 0.2), (0.1, 0.2, 0.4)), beta_m=(0.15, 0.3), beta_n=(0.2, 0.4)),
    "brown, medium": dict(
        sigma_a=((0.4, 0.7, 1.3), (0.7, 1.1, 2.2)), beta_m=(0.25, 0.4), beta_n=(0.25, 0.45)
    ),
    "black": dict(sigma_a=((3.0, 5.0, 8.0), (5.0, 8.0, 12.0)), beta_m=(0.2, 0.4), beta_n=(0.2, 0.4)),
    "rough (fur)": dict(beta_m=(0.5, 0.7), beta_n=(0.6, 0.8)),
}


def describe(c):
    parts = [f"p_max={c.p_max}" + (" + residual" if c.residual else ""), f"M_p {c.longitudinal}", c.dtype]
    if c.field == "far":
        parts.insert(1, "rule from beta_n" if c.order is None else f"{c.order} nodes")
    return ", ".join(parts)


def held_out_error(config, ranges):
    params = sample_params(ranges, 3, seed=99)
    wo, wi, h = probe_pairs(256, seed=7)
    refs = reference_values(config.field, params, wo, wi, h)
    return model_error(config, params, wo, wi, h, refs)


def main():
    rows, refusals = [], []
    t0 = time.perf_counter()
    for field in ("near", "far"):
        for name, ranges in SCENES.items():
            time_pairs = 1 << 16 if field == "near" else 1 << 12
            try:
                sel = hairjax.select_model(
                    TOLERANCE, params=ranges, field=field, samples=4, pairs=192, time_pairs=time_pairs
                )
            except ValueError as err:  # no candidate reaches the tolerance: say so in the table
                print(f"{field:4s} {name:14s} -> refused: {err}", flush=True)
                rows.append(
                    (
                        field,
                        name,
                        "none (refused: see below)",
                        *([float("nan")] * 3),
                        "",
                        *([float("nan")] * 2),
                    )
                )
                refusals.append(f"- {field} field, {name}: {err}")
                continue
            held = held_out_error(sel.config, ranges)
            rows.append(
                (
                    field,
                    name,
                    describe(sel.config),
                    sel.error,
                    held,
                    sel.cost_ns,
                    describe(sel.default),
                    sel.default_error,
                    sel.default_cost_ns,
                )
            )
            print(
                f"{field:4s} {name:14s} -> {describe(sel.config):40s} err {sel.error:.1e} (held-out {held:.1e}) "
                f"{sel.cost_ns:8.1f} ns | default err {sel.default_error:.1e} {sel.default_cost_ns:8.1f} ns",
                flush=True,
            )
    seconds = time.perf_counter() - t0
    with open(OUT, "w") as f:
        f.write("<!-- written by experiments/select_examples.py -->\n\n")
        f.write(f"Tolerance {TOLERANCE:g} (relative, floor 1e-3); {seconds:.0f} s.\n\n")
        f.write(
            "| field | scene | chosen | probe error | held-out error | ns/eval | default | default error | default ns/eval | saving |\n"
        )
        f.write("|---|---|---|---|---|---|---|---|---|---|\n")
        for field, name, chosen, e, held, cost, dflt, de, dc in rows:
            f.write(
                f"| {field} | {name} | {chosen} | {e:.1e} | {held:.1e} | {cost:.1f} | {dflt} | {de:.1e} | {dc:.1f} | "
                f"{dc / cost:.2f}x |\n"
            )
        if refusals:
            f.write(
                "\nRefused (no candidate, up to p_max = 16, within the tolerance):\n\n"
                + "\n".join(refusals)
                + "\n"
            )
    print(f"wrote {OUT} ({seconds:.0f} s)")


if __name__ == "__main__":
    main()
