"""The figure of a fit: measured readings and the fitted model, scan by scan (:func:`plot_fit`,
re-exported by :mod:`hairjax.plot`)."""

import math
import os
import tempfile

import numpy as np


def _scans(data):
    """Group samples into scans: azimuthal (equal theta_i, phi_i, theta_o) and plane (equal phi_o - phi_i)."""
    ti, pi_ = np.asarray(data.theta_i), np.asarray(data.phi_i)
    to, po = np.asarray(data.theta_o), np.asarray(data.phi_o)
    key = np.round(np.stack([ti, pi_, to], -1), 9)
    groups = {}
    for k, row in enumerate(map(tuple, key)):
        groups.setdefault(row, []).append(k)
    azimuthal = [np.asarray(v) for v in groups.values() if len(v) >= 8]
    used = np.zeros(ti.shape[0], bool)
    for v in azimuthal:
        used[v] = True
    dphi = np.round(np.angle(np.exp(1j * (po - pi_))), 6)
    plane = {}
    for k in np.nonzero(~used)[0]:
        plane.setdefault((round(ti[k], 9), dphi[k]), []).append(k)
    plane = [np.asarray(v) for v in plane.values() if len(v) >= 4]
    return azimuthal, plane


def plot_fit(path, data, result, *, title=None, max_panels=6):
    """Write a PNG of measured values (points) and the fitted model (lines), scan by scan:
    the figure of ``hairjax fit --plot`` and ``hairjax demo``.

    ``data``: :class:`hairjax.Measurements`; ``result``: its :class:`hairjax.FitResult`.
    Drawn on a figure of its own (no pyplot state, no backend selected) and written
    atomically (temporary file, then rename). Returns ``path``.
    """
    from matplotlib.figure import Figure

    value = np.asarray(data.value)
    model = np.asarray(result.model)
    sigma = None if data.sigma is None else np.asarray(data.sigma)
    azimuthal, plane = _scans(data)
    colors = ["tab:red", "tab:green", "tab:blue"] if value.shape[1] == 3 else [None] * value.shape[1]
    panels = [("az", s) for s in azimuthal[: max_panels // 2 + max_panels % 2]] + [
        ("plane", s) for s in plane[: max_panels // 2]
    ]
    if not panels:
        panels = [("all", np.arange(value.shape[0]))]
    ncol = min(3, len(panels))
    nrow = -(-len(panels) // ncol) + 1
    fig = Figure(figsize=(4.2 * ncol, 3.2 * nrow))
    axes = fig.subplots(nrow, ncol, squeeze=False)
    for ax, (kind, idx) in zip(axes[:-1].ravel(), panels):
        if kind == "az":
            x = np.degrees(np.angle(np.exp(1j * (np.asarray(data.phi_o)[idx] - np.asarray(data.phi_i)[idx]))))
            ax.set_xlabel("phi_o - phi_i (deg)")
            ax.set_title(
                f"azimuthal: theta_i {math.degrees(float(data.theta_i[idx[0]])):.0f}, "
                f"theta_o {math.degrees(float(data.theta_o[idx[0]])):.0f} deg",
                fontsize=9,
            )
        elif kind == "plane":
            x = np.degrees(np.asarray(data.theta_o)[idx])
            ax.set_xlabel("theta_o (deg)")
            dphi = math.degrees(float(np.angle(np.exp(1j * (data.phi_o[idx[0]] - data.phi_i[idx[0]])))))
            ax.set_title(
                f"incidence plane: theta_i {math.degrees(float(data.theta_i[idx[0]])):.0f}, "
                f"phi_o - phi_i {dphi:.0f} deg",
                fontsize=9,
            )
        else:
            x = np.arange(idx.size)
            ax.set_xlabel("sample")
        order = np.argsort(x)
        for c in range(value.shape[1]):
            ax.plot(x[order], model[idx][order, c], "-", color=colors[c], lw=1.2)
            if sigma is not None:
                ax.errorbar(
                    x[order],
                    value[idx][order, c],
                    yerr=sigma[idx][order, c],
                    fmt=".",
                    ms=2.5,
                    color=colors[c],
                    elinewidth=0.5,
                    alpha=0.7,
                )
            else:
                ax.plot(x[order], value[idx][order, c], ".", ms=2.5, color=colors[c], alpha=0.7)
        ax.set_ylabel("reading")
    for ax in axes[:-1].ravel()[len(panels) :]:
        ax.axis("off")
    # Bottom row: normalised residuals and their histogram.
    res = np.asarray(result.residuals)
    ax = axes[-1, 0]
    for c in range(res.shape[1]):
        ax.plot(res[:, c], ".", ms=1.5, color=colors[c], alpha=0.6)
    ax.set_xlabel("sample")
    ax.set_ylabel("(model - value) / sigma")
    ax.set_title(f"chi2/dof = {result.chi2_per_dof:.3g}", fontsize=9)
    if ncol > 1:
        ax = axes[-1, 1]
        r = res.ravel()
        r = r[np.isfinite(r)]
        lim = max(4.0, float(np.percentile(np.abs(r), 99.5)) if r.size else 4.0)
        ax.hist(np.clip(r, -lim, lim), bins=60, range=(-lim, lim), density=True, color="0.6")
        xx = np.linspace(-lim, lim, 200)
        ax.plot(xx, np.exp(-0.5 * xx**2) / math.sqrt(2 * math.pi), "k-", lw=1)
        ax.set_xlabel("normalised residual")
        ax.set_title("residuals vs N(0, 1)", fontsize=9)
    for ax in axes[-1, 2:]:
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".png", dir=folder)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
