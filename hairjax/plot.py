"""Pictures of fiber scattering and hair colour (matplotlib).

Every function takes ``ax=None`` (a new figure is made when it is None) and returns the Axes
it drew on. Nothing here selects a matplotlib backend: scripts and tests choose one (Agg).

- :func:`azimuthal_lobes`: polar plot of the far-field BCSDF against phi on the specular cone.
- :func:`longitudinal_lobes`: polar plot in the incidence plane (the plane of the fiber axis
  and the incident direction), fiber axis vertical.
- :func:`hair_color_chart`: swatches over a grid of eumelanin and pheomelanin.
- :func:`blender_color_chart`: swatches over Blender's melanin and melanin-redness sliders.
- :func:`melanin_spectra`: the pigments' spectral absorption with pbrt's RGB constants.
- :func:`plot_fit`: measured readings and a fit, scan by scan, written to a PNG.

Colours: a channel is drawn in the colour of its primary (RGB) or of monochromatic light at its
wavelength (spectral). A lobe, or the total, is drawn in the colour the fiber renders to under
D65 (:func:`hairjax.fiber_color` or :func:`hairjax.spectrum_to_rgb` of the lobe), scaled to
full brightness so that its hue shows on the dark plot background; swatches show the colour
itself (sRGB-encoded for display).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ._bcsdf import bcsdf, bcsdf_far
from ._color import (
    EUMELANIN_SIGMA_A,
    PHEOMELANIN_SIGMA_A,
    color_from_sigma_a,
    eumelanin_spectrum,
    fiber_albedo,
    pheomelanin_spectrum,
    sigma_a_from_blender,
    sigma_a_from_melanin,
)
from ._params import HairParams
from ._plot_fit import plot_fit as plot_fit
from ._spectral import encode_srgb, luminance_weights, spectrum_to_rgb, wavelength_display_colors

__all__ = [
    "azimuthal_lobes",
    "longitudinal_lobes",
    "hair_color_chart",
    "blender_color_chart",
    "melanin_spectra",
    "plot_fit",
]

LOBE_NAMES = ("R", "TT", "TRT", "TRRT+")
LOBE_STYLES = ("-", "--", "-.", ":")
RGB_CHANNEL_COLORS = ("#ff4b4b", "#4bdc4b", "#5a78ff")
BACKGROUND = "0.12"
_MODES = ("channels", "lobes")
_MODELS = ("fiber", "chiang")


# --- Helpers -------------------------------------------------------------------------------------


def _new_axes(ax, polar: bool):
    if ax is None:
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=(5.2, 5.2) if polar else (7.0, 4.0))
        return fig.add_subplot(projection="polar" if polar else None)
    if polar and getattr(ax, "name", None) != "polar":
        raise ValueError("ax must be a polar Axes (e.g. fig.add_subplot(projection='polar'))")
    return ax


def _single_fiber(params: HairParams, wavelengths):
    c = params.sigma_a.shape[-1]
    if params.sigma_a.ndim != 1 or any(
        jnp.ndim(x) for x in (params.eta, params.beta_m, params.beta_n, params.alpha)
    ):
        raise ValueError("plots take the parameters of one fiber (no batch axes)")
    if wavelengths is None and c not in (1, 3):
        raise ValueError(f"params.sigma_a has {c} channels: pass their wavelengths (nm) to plot a spectrum")
    if wavelengths is not None and len(np.ravel(wavelengths)) != c:
        raise ValueError(
            f"wavelengths has {len(np.ravel(wavelengths))} entries but params.sigma_a has {c} channels"
        )


def _to_rgb(values, wavelengths):
    """(..., C) per-channel values to linear sRGB (..., 3): a spectrum, RGB itself, or grey."""
    values = np.asarray(values, dtype=np.float64)
    if wavelengths is not None:
        return np.asarray(spectrum_to_rgb(jnp.asarray(values), wavelengths))
    if values.shape[-1] == 1:
        return np.repeat(values, 3, axis=-1)
    return values


def _luminance(values, wavelengths):
    return _to_rgb(values, wavelengths) @ luminance_weights()


def _full_brightness(rgb):
    """Display colour of a linear sRGB colour scaled so its largest channel is 1 (hue kept)."""
    rgb = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, None)
    peak = rgb.max()
    return tuple(encode_srgb(rgb / peak if peak > 0 else np.ones(3)))


def _channel_colors(n, wavelengths):
    if wavelengths is not None:
        return [tuple(c) for c in wavelength_display_colors(wavelengths)]
    if n == 3:
        return list(RGB_CHANNEL_COLORS)
    return ["0.85"]


@functools.partial(jax.jit, static_argnames=("p_max", "longitudinal", "detector", "residual"))
def _far(params, wo, wi, *, p_max, longitudinal, detector, residual):
    return bcsdf_far(
        params, wo, wi, p_max=p_max, longitudinal=longitudinal, detector=detector, residual=residual
    )


@functools.partial(jax.jit, static_argnames=("p_max", "longitudinal", "detector", "residual"))
def _near(params, wo, wi, h, *, p_max, longitudinal, detector, residual):
    return bcsdf(
        params, wo, wi, h, p_max=p_max, longitudinal=longitudinal, detector=detector, residual=residual
    )


def _evaluate(params, wo, wi, h, *, p_max, longitudinal, detector, residual):
    kw = dict(p_max=p_max, longitudinal=longitudinal, detector=detector, residual=residual)
    if h is None:
        return np.asarray(_far(params, wo, wi, **kw))
    return np.asarray(_near(params, wo, wi, jnp.asarray(h, wo.dtype), **kw))


def _lobes(params, wo, wi, h, *, longitudinal, detector):
    """[R, TT, TRT, TRRT+] as differences of p_max = 1, 2, 3 without / with the residual."""
    kw = dict(longitudinal=longitudinal, detector=detector)
    s1 = _evaluate(params, wo, wi, h, p_max=1, residual=False, **kw)
    s2 = _evaluate(params, wo, wi, h, p_max=2, residual=False, **kw)
    s3 = _evaluate(params, wo, wi, h, p_max=3, residual=False, **kw)
    s3r = _evaluate(params, wo, wi, h, p_max=3, residual=True, **kw)
    return [s1, s2 - s1, s3 - s2, s3r - s3]


def _check_mode(mode):
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")


def _fiber_display_color(params, wavelengths):
    albedo = np.asarray(fiber_albedo(params))
    return _full_brightness(_to_rgb(albedo, wavelengths))


def _draw_curves(ax, angle, params, wo, wi, h, *, wavelengths, mode, p_max, longitudinal, detector, rscale):
    """Draw channels (and the total) or lobes against ``angle``; returns the max radius drawn."""
    transform = np.sqrt if rscale == "sqrt" else (lambda x: x)
    drawn = []
    if mode == "channels":
        values = _evaluate(
            params, wo, wi, h, p_max=p_max, longitudinal=longitudinal, detector=detector, residual=True
        )
        total = _luminance(values, wavelengths)
        # The total first and wide, the channels on top of it, thin.
        ax.plot(
            angle,
            transform(np.clip(total, 0, None)),
            color=_fiber_display_color(params, wavelengths),
            lw=4.0,
            alpha=0.8,
            label="luminance Y, in the fiber's colour",
        )
        drawn.append(total)
        colors = _channel_colors(values.shape[-1], wavelengths)
        thin = 0.7 if values.shape[-1] > 3 else 1.2
        for c in range(values.shape[-1]):
            label = None
            if wavelengths is None and values.shape[-1] == 3:
                label = "RGB"[c]
            elif wavelengths is not None and c in (0, values.shape[-1] - 1):
                label = f"{float(np.ravel(wavelengths)[c]):g} nm"
            ax.plot(
                angle,
                transform(np.clip(values[:, c], 0, None)),
                color=colors[c],
                lw=thin,
                alpha=0.95,
                label=label,
            )
            drawn.append(values[:, c])
    else:
        for name, style, lobe in zip(
            LOBE_NAMES, LOBE_STYLES, _lobes(params, wo, wi, h, longitudinal=longitudinal, detector=detector)
        ):
            y = _luminance(lobe, wavelengths)
            color = _full_brightness(_to_rgb(lobe.sum(axis=0), wavelengths))
            ax.plot(angle, transform(np.clip(y, 0, None)), color=color, ls=style, lw=2.2, label=f"{name} (Y)")
            drawn.append(y)
    return transform(max(float(np.max(d)) for d in drawn))


def _style_polar(ax, rmax, title, rscale):
    ax.set_facecolor(BACKGROUND)
    ax.set_ylim(0.0, 1.05 * rmax if rmax > 0 else 1.0)
    ax.grid(color="0.45", lw=0.5)
    ax.tick_params(axis="y", colors="0.75", labelsize=7)
    ax.set_title(title + (" (radius: sqrt)" if rscale == "sqrt" else ""), fontsize=9)
    leg = ax.legend(loc="lower left", bbox_to_anchor=(-0.12, -0.16), fontsize=7, ncol=2, framealpha=0.9)
    leg.get_frame().set_facecolor("white")


def _lobe_axes(ax, params, *, mode, rscale, wavelengths):
    """The lobe plots' option checks; the polar axes to draw on and the directions' dtype."""
    _check_mode(mode)
    _check_rscale(rscale)
    _single_fiber(params, wavelengths)
    return _new_axes(ax, polar=True), jnp.result_type(params.sigma_a, 1.0)


def _field_label(h):
    return "far field" if h is None else f"near field, h = {float(h):g}"


def _check_rscale(rscale):
    if rscale not in ("linear", "sqrt"):
        raise ValueError(f"rscale must be 'linear' or 'sqrt', got {rscale!r}")


# --- Lobe plots --------------------------------------------------------------------------------


def azimuthal_lobes(
    params: HairParams,
    theta_o=0.0,
    *,
    ax=None,
    wavelengths=None,
    mode: str = "channels",
    h=None,
    num: int = 721,
    p_max: int = 3,
    longitudinal: str = "exact",
    detector: str = "logistic",
    rscale: str = "linear",
):
    """Azimuthal lobes: the BCSDF against phi on the specular cone theta_i = -theta_o (polar).

    The light arrives along wo = (sin theta_o, cos theta_o, 0) in pbrt's frame (x along the
    fiber), at phi = 0 on the plot; R scatters back towards phi ~ 0 (shifted by the tilt), TT
    forwards around phi = pi, TRT in between with its caustic peaks.

    Args:
      params: one fiber's :class:`HairParams`; sigma_a with 1, 3 (RGB) or N channels (then
        pass ``wavelengths``, nm).
      theta_o: inclination of the incident direction, radians.
      ax: a polar Axes, or None for a new figure.
      mode: "channels": each channel in its colour, and the luminance Y drawn thick in the
        fiber's colour; "lobes": R, TT, TRT and the residual TRRT+ separately (their Y), each
        in the colour that lobe renders to.
      h: None for the far field (:func:`hairjax.bcsdf_far`), or an offset for the near field.
      num: number of phi samples; p_max, longitudinal, detector: as :func:`hairjax.bcsdf_far`.
      rscale: "linear" or "sqrt" radius (sqrt lifts the weak lobes next to R).
    """
    ax, dtype = _lobe_axes(ax, params, mode=mode, rscale=rscale, wavelengths=wavelengths)
    phi = np.linspace(-np.pi, np.pi, num)
    st, ct = np.sin(theta_o), np.cos(theta_o)
    wo = jnp.asarray([st, ct, 0.0], dtype)
    wi = jnp.asarray(np.stack([np.full_like(phi, -st), ct * np.cos(phi), ct * np.sin(phi)], axis=-1), dtype)
    rmax = _draw_curves(
        ax, phi, params, wo, wi, h, wavelengths=wavelengths, mode=mode, p_max=p_max,
        longitudinal=longitudinal, detector=detector, rscale=rscale,
    )  # fmt: skip
    ax.text(0.0, 0.75 * rmax, "to light", color="w", fontsize=7, ha="center", va="bottom")
    field = _field_label(h)
    _style_polar(
        ax, rmax, f"Azimuthal lobes, specular cone, theta_o = {np.degrees(theta_o):.0f} deg ({field})", rscale
    )
    return ax


def longitudinal_lobes(
    params: HairParams,
    theta_o=0.5,
    *,
    ax=None,
    wavelengths=None,
    mode: str = "channels",
    h=None,
    num: int = 721,
    p_max: int = 3,
    longitudinal: str = "exact",
    detector: str = "logistic",
    rscale: str = "linear",
):
    """Longitudinal lobes: the BCSDF in the incidence plane (polar), fiber axis vertical.

    Scattered directions wi = (sin psi, cos psi, 0) sweep the plane that holds the fiber axis
    (psi = +-pi/2, drawn vertical) and wo = (sin theta_o, cos theta_o, 0) (psi = theta_o, drawn
    as an arrow). The right half (phi = 0) is the side of the light: R peaks near psi = -theta_o
    (shifted by -2 alpha), TRT near it; TT peaks on the far side, psi ~ pi + theta_o.
    Arguments as :func:`azimuthal_lobes`.
    """
    ax, dtype = _lobe_axes(ax, params, mode=mode, rscale=rscale, wavelengths=wavelengths)
    # Offset by half a step so that no sample lies exactly along the fiber axis.
    psi = np.linspace(-np.pi, np.pi, num, endpoint=False) + np.pi / num
    wo = jnp.asarray([np.sin(theta_o), np.cos(theta_o), 0.0], dtype)
    wi = jnp.asarray(np.stack([np.sin(psi), np.cos(psi), np.zeros_like(psi)], axis=-1), dtype)
    rmax = _draw_curves(
        ax, psi, params, wo, wi, h, wavelengths=wavelengths, mode=mode, p_max=p_max,
        longitudinal=longitudinal, detector=detector, rscale=rscale,
    )  # fmt: skip
    top = 1.05 * rmax if rmax > 0 else 1.0
    ax.plot([np.pi / 2, -np.pi / 2], [top, top], color="0.8", lw=1.0, ls=(0, (1, 2)))  # the fiber axis
    ax.annotate(
        "",
        xy=(theta_o, 0.0),
        xytext=(theta_o, 0.95 * top),
        arrowprops=dict(arrowstyle="->", color="w", lw=1.2),
    )
    ax.text(np.pi / 2, 0.9 * top, "fiber axis", color="0.85", fontsize=7, ha="center")
    field = _field_label(h)
    _style_polar(
        ax,
        rmax,
        f"Longitudinal lobes, incidence plane, theta_o = {np.degrees(theta_o):.0f} deg ({field})",
        rscale,
    )
    return ax


# --- Colour charts -------------------------------------------------------------------------------


def _swatch_colors(sigma_a, *, wavelengths, model, eta, beta_n):
    """Linear sRGB (..., 3) of each fiber: its single-fiber colour or Chiang's volume colour."""
    if model not in _MODELS:
        raise ValueError(f"model must be one of {_MODELS}, got {model!r}")
    if model == "fiber":
        values = np.asarray(fiber_albedo(HairParams(eta=eta, sigma_a=sigma_a)))
    else:
        values = np.asarray(color_from_sigma_a(sigma_a, beta_n))
    return _to_rgb(values, wavelengths)


def _draw_swatches(ax, rgb, col_values, row_values, *, col_label, row_label, title, annotate):
    display = encode_srgb(rgb)
    n_rows, n_cols = display.shape[:2]
    ax.imshow(
        display, origin="lower", interpolation="nearest", extent=(-0.5, n_cols - 0.5, -0.5, n_rows - 0.5)
    )
    ax.set_xticks(range(n_cols), [f"{v:g}" for v in col_values])
    ax.set_yticks(range(n_rows), [f"{v:g}" for v in row_values])
    ax.set_xlabel(col_label)
    ax.set_ylabel(row_label)
    ax.set_title(title, fontsize=9)
    for i in range(1, n_cols):
        ax.axvline(i - 0.5, color="white", lw=2)
    for j in range(1, n_rows):
        ax.axhline(j - 0.5, color="white", lw=2)
    if annotate:
        lum = np.clip(rgb, 0, 1) @ luminance_weights()
        for j in range(n_rows):
            for i in range(n_cols):
                code = "#" + "".join(f"{int(round(255 * x)):02x}" for x in display[j, i])
                ax.text(
                    i,
                    j,
                    code,
                    ha="center",
                    va="center",
                    fontsize=6.5,
                    color="black" if lum[j, i] > 0.18 else "white",
                )
    return ax


def hair_color_chart(
    eumelanin=(0.0, 0.1, 0.3, 0.6, 1.3, 3.0, 8.0),
    pheomelanin=(0.0, 0.3, 1.0, 3.0),
    *,
    ax=None,
    wavelengths=None,
    model: str = "fiber",
    eta=1.55,
    beta_n=0.3,
    annotate: bool = True,
):
    """Swatches over a grid of eumelanin (columns) and pheomelanin (rows) concentrations.

    Each swatch is the colour under D65 of the fiber with sigma_a = sigma_a_from_melanin(eu,
    pheo): with ``model="fiber"`` its single-fiber colour (:func:`hairjax.fiber_color`, what a
    lone fiber under uniform light looks like), with ``model="chiang"`` Chiang et al.'s colour
    for that absorption (:func:`hairjax.color_from_sigma_a` at ``beta_n``, the colour of a head
    of such hair, much darker). With ``wavelengths`` the absorption, the albedo and the colour
    are spectral; otherwise RGB (pbrt's constants). Each swatch is labelled with its sRGB code.
    """
    eu = np.asarray(eumelanin, dtype=np.float64)
    pheo = np.asarray(pheomelanin, dtype=np.float64)
    sigma = sigma_a_from_melanin(
        jnp.asarray(eu)[None, :], jnp.asarray(pheo)[:, None], wavelengths=wavelengths
    )
    rgb = _swatch_colors(sigma, wavelengths=wavelengths, model=model, eta=eta, beta_n=beta_n)
    ax = _new_axes(ax, polar=False)
    kind = (
        f"spectral ({len(np.ravel(wavelengths))} wavelengths)"
        if wavelengths is not None
        else "RGB (pbrt constants)"
    )
    what = (
        "single fiber, uniform D65 light"
        if model == "fiber"
        else f"Chiang 2016 volume colour, beta_n = {beta_n:g}"
    )
    return _draw_swatches(
        ax,
        rgb,
        eu,
        pheo,
        col_label="eumelanin",
        row_label="pheomelanin",
        title=f"Melanin chart: {what}; {kind}",
        annotate=annotate,
    )


def blender_color_chart(
    melanin=(0.0, 0.1, 0.25, 0.4, 0.5, 0.65, 0.8, 0.9, 1.0),
    melanin_redness=(0.0, 0.25, 0.5, 0.75, 1.0),
    *,
    ax=None,
    tint=(1.0, 1.0, 1.0),
    radial_roughness=0.3,
    model: str = "fiber",
    eta=1.55,
    annotate: bool = True,
):
    """Swatches over Blender's Melanin (columns) and Melanin Redness (rows) sliders.

    sigma_a = :func:`hairjax.sigma_a_from_blender` (Blender's constants, -ln(1 - m) remap,
    tint); colours as in :func:`hair_color_chart` (RGB: Blender's constants are RGB).
    """
    m = np.asarray(melanin, dtype=np.float64)
    r = np.asarray(melanin_redness, dtype=np.float64)
    sigma = sigma_a_from_blender(jnp.asarray(m)[None, :], jnp.asarray(r)[:, None], tint, radial_roughness)
    rgb = _swatch_colors(sigma, wavelengths=None, model=model, eta=eta, beta_n=radial_roughness)
    ax = _new_axes(ax, polar=False)
    what = (
        "single fiber, uniform D65 light"
        if model == "fiber"
        else f"Chiang 2016 volume colour, beta_n = {radial_roughness:g}"
    )
    return _draw_swatches(
        ax,
        rgb,
        m,
        r,
        col_label="Blender Melanin",
        row_label="Blender Melanin Redness",
        title=f"Blender principled hair chart: {what}",
        annotate=annotate,
    )


def melanin_spectra(*, ax=None, wavelengths=None, rgb_wavelengths=(640.4, 546.9, 446.4)):
    """The pigments' absorption per unit concentration (log scale) against wavelength.

    Lines: the Donner & Jensen 2006 power laws in pbrt's units (``sigma_a_from_melanin`` with
    wavelengths). Markers: pbrt's RGB constants drawn at ``rgb_wavelengths``, the effective
    wavelengths at which point-sampling the laws reproduces them best (docs/colour.md), and the
    RGB coefficients hairjax's pipeline derives from the spectra (spectrum_to_rgb), drawn at
    the same positions.
    """
    wl = np.arange(380.0, 781.0, 5.0) if wavelengths is None else np.asarray(wavelengths, dtype=np.float64)
    ax = _new_axes(ax, polar=False)
    eu, pheo = np.asarray(eumelanin_spectrum(wl)), np.asarray(pheomelanin_spectrum(wl))
    ax.semilogy(wl, eu, color="#5b3a1e", lw=2, label="eumelanin (Donner & Jensen 2006)")
    ax.semilogy(wl, pheo, color="#c0582b", lw=2, label="pheomelanin (Donner & Jensen 2006)")
    fine = np.arange(360.0, 781.0, 1.0)
    derived_eu = np.asarray(spectrum_to_rgb(eumelanin_spectrum(jnp.asarray(fine)), fine))
    derived_pheo = np.asarray(spectrum_to_rgb(pheomelanin_spectrum(jnp.asarray(fine)), fine))
    lam = np.asarray(rgb_wavelengths, dtype=np.float64)
    ax.plot(lam, EUMELANIN_SIGMA_A, "o", color="#5b3a1e", mfc="none", ms=8, label="pbrt RGB constants")
    ax.plot(lam, PHEOMELANIN_SIGMA_A, "o", color="#c0582b", mfc="none", ms=8)
    ax.plot(lam, derived_eu, "x", color="#5b3a1e", ms=8, label="spectrum_to_rgb of the curves")
    ax.plot(lam, derived_pheo, "x", color="#c0582b", ms=8)
    ax.set_xlabel("wavelength (nm)")
    ax.set_ylabel("sigma_a per unit radius, per unit concentration")
    ax.set_title("Melanin absorption: spectra and RGB coefficients", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    return ax
