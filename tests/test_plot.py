"""hairjax.plot: every function returns the Axes it drew on, draws what it says, and refuses
misuse clearly. Expected values come from the public colour functions the plots are built on."""

import matplotlib

matplotlib.use("Agg")

import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import hairjax  # noqa: E402
from hairjax import plot  # noqa: E402
from hairjax._spectral import encode_srgb, wavelength_display_colors  # noqa: E402

WL = np.arange(400.0, 701.0, 10.0)


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _brown(wavelengths=None):
    return hairjax.HairParams.from_degrees(
        sigma_a=hairjax.sigma_a_from_melanin(1.3, 0.2, wavelengths=wavelengths)
    )


@pytest.mark.parametrize("fn", [plot.azimuthal_lobes, plot.longitudinal_lobes])
def test_lobe_plots_return_polar_axes_with_one_curve_per_channel(fn):
    """A new polar Axes when ax is None, or the given one; channels mode draws the total plus
    one line per channel (RGB in its primary's colour), lobes mode one line per lobe."""
    ax = fn(_brown(), 0.3, num=181)
    assert ax.name == "polar"
    assert len(ax.lines) >= 4  # total + R, G, B (+ the axis marker for the longitudinal plot)
    colours = {matplotlib.colors.to_hex(line.get_color()) for line in ax.lines}
    assert set(plot.RGB_CHANNEL_COLORS) <= colours

    fig = plt.figure()
    given = fig.add_subplot(projection="polar")
    assert fn(_brown(), 0.3, ax=given, mode="lobes", num=181, rscale="sqrt") is given
    labels = [line.get_label() for line in given.lines]
    assert [x for x in labels if x.endswith("(Y)")] == ["R (Y)", "TT (Y)", "TRT (Y)", "TRRT+ (Y)"]


def test_lobes_sum_to_the_total():
    """The four lobe curves (luminance of R, TT, TRT, TRRT+) add up to the total curve."""
    ax_total = plot.azimuthal_lobes(_brown(), 0.2, num=181)
    fig = plt.figure()
    ax_lobes = plot.azimuthal_lobes(
        _brown(), 0.2, num=181, mode="lobes", ax=fig.add_subplot(projection="polar")
    )
    total = ax_total.lines[0].get_ydata()
    lobes = sum(line.get_ydata() for line in ax_lobes.lines if line.get_label().endswith("(Y)"))
    np.testing.assert_allclose(lobes, total, rtol=1e-9, atol=1e-12)


def test_spectral_lobe_plot_colours_each_wavelength():
    """With 31 wavelengths there are 31 channel lines, each in its wavelength's display colour,
    and the total in the fiber's colour."""
    ax = plot.azimuthal_lobes(_brown(WL), 0.3, wavelengths=WL, num=181)
    channel_lines = ax.lines[1:]
    assert len(channel_lines) == 31
    expected = wavelength_display_colors(WL)
    for line, colour in zip(channel_lines, expected):
        np.testing.assert_allclose(matplotlib.colors.to_rgb(line.get_color()), colour, atol=1e-9)


def test_lobe_plot_misuse_is_refused():
    """Non-polar axes, unknown mode, missing wavelengths, batched params: ValueError."""
    fig, ax = plt.subplots()
    with pytest.raises(ValueError, match="ax must be a polar Axes"):
        plot.azimuthal_lobes(_brown(), ax=ax)
    with pytest.raises(ValueError, match="mode must be one of"):
        plot.azimuthal_lobes(_brown(), mode="nope")
    with pytest.raises(ValueError, match="pass their wavelengths"):
        plot.longitudinal_lobes(_brown(WL))
    batched = hairjax.HairParams(sigma_a=jnp.ones((2, 3)))
    with pytest.raises(ValueError, match="one fiber"):
        plot.azimuthal_lobes(batched)


def test_melanin_chart_swatches_are_the_fiber_colours():
    """Each swatch is fiber_color(sigma_a_from_melanin(eu, pheo)) sRGB-encoded; labelled."""
    eu, pheo = (0.0, 1.3, 8.0), (0.0, 1.0)
    ax = plot.hair_color_chart(eu, pheo)
    image = np.asarray(ax.images[0].get_array())
    assert image.shape == (2, 3, 3)
    sigma = hairjax.sigma_a_from_melanin(jnp.asarray(eu)[None, :], jnp.asarray(pheo)[:, None])
    expected = encode_srgb(hairjax.fiber_color(hairjax.HairParams(sigma_a=sigma)))
    np.testing.assert_allclose(image, expected, atol=1e-12)
    np.testing.assert_allclose(image[0, 0], 1.0)  # no pigment: white
    assert [t.get_text() for t in ax.get_xticklabels()] == ["0", "1.3", "8"]
    assert len(ax.texts) == 6 and all(t.get_text().startswith("#") for t in ax.texts)


def test_melanin_chart_spectral_and_chiang():
    """Spectral swatches are spectrum_to_rgb of the albedo spectrum; Chiang's are darker."""
    ax = plot.hair_color_chart((0.3, 1.3), (0.0,), wavelengths=WL, annotate=False)
    sigma = hairjax.sigma_a_from_melanin(jnp.asarray([0.3, 1.3])[None, :], jnp.zeros((1, 1)), wavelengths=WL)
    expected = encode_srgb(hairjax.fiber_color(hairjax.HairParams(sigma_a=sigma), wavelengths=WL))
    np.testing.assert_allclose(np.asarray(ax.images[0].get_array()), expected, atol=1e-12)
    fig, (a, b) = plt.subplots(1, 2)
    fiber = np.asarray(plot.hair_color_chart((0.3, 1.3), (0.0,), ax=a).images[0].get_array())
    chiang = np.asarray(plot.hair_color_chart((0.3, 1.3), (0.0,), ax=b, model="chiang").images[0].get_array())
    assert np.all(chiang < fiber)
    with pytest.raises(ValueError, match="model must be one of"):
        plot.hair_color_chart(model="volume")


def test_blender_chart():
    """Swatches of sigma_a_from_blender over the two sliders; white at melanin 0."""
    ax = plot.blender_color_chart((0.0, 0.5, 1.0), (0.0, 1.0))
    image = np.asarray(ax.images[0].get_array())
    assert image.shape == (2, 3, 3)
    np.testing.assert_allclose(image[:, 0], 1.0)
    sigma = hairjax.sigma_a_from_blender(0.5, 1.0)
    expected = encode_srgb(hairjax.fiber_color(hairjax.HairParams(sigma_a=sigma)))
    np.testing.assert_allclose(image[1, 1], expected, atol=1e-12)
    assert ax.get_xlabel() == "Blender Melanin"


def test_melanin_spectra_plot():
    """Two curves and pbrt's constants as markers, on a log axis."""
    ax = plot.melanin_spectra()
    assert ax.get_yscale() == "log"
    assert len(ax.lines) == 6
    np.testing.assert_allclose(ax.lines[2].get_ydata(), [0.419, 0.697, 1.37])
