"""Reading and writing goniophotometer measurements and fit results (``docs/fitting.md``).

Measurement files are CSV with a header line (lines starting with ``#`` are comments):

    theta_i, phi_i, theta_o, phi_o, [rotation_deg,] value_<ch>..., [sigma_<ch>...]

angles in degrees in the library's frame (x along the fiber; sin(theta) = w.x,
phi = atan2(w.z, w.y)); ``i`` is the light direction, ``o`` the detector direction, both
pointing away from the fiber. Each channel ``<ch>`` has a ``value_<ch>`` column and, if any
``sigma_<ch>`` column is present, a ``sigma_<ch>`` column (the standard deviation of that
value, > 0). The optional ``rotation_deg`` column is the rig's rotation of the fiber about its
axis for that row, from y toward z (added to the fitted mounting rotation of an elliptical
section). The model of a value is ``scale * bcsdf_far(params, wo, wi)[channel]``.

Every problem in a file is reported with its line number and column, all of them at once
(up to :data:`MAX_REPORTED`), as a :class:`MeasurementFileError`; nothing is guessed or
skipped. Results are written atomically (:func:`atomic_write`): a failed write leaves no
file, and an existing file is either kept or fully replaced.
"""

from __future__ import annotations

import csv
import io as _io
import json
import math
import os
import re
import tempfile

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._params import value_problems

ANGLE_COLUMNS = ("theta_i", "phi_i", "theta_o", "phi_o")
# The optional per-row rotation of the fiber about its axis (degrees, from y toward z).
ROTATION_COLUMN = "rotation_deg"
MAX_REPORTED = 20
_CHANNEL_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


class MeasurementFileError(ValueError):
    """A measurement or result file that cannot be used; ``problems`` lists each one."""

    def __init__(self, path, problems):
        self.path = str(path)
        self.problems = list(problems)
        shown = self.problems[:MAX_REPORTED]
        more = len(self.problems) - len(shown)
        lines = [f"{self.path}: {p}" for p in shown]
        if more > 0:
            lines.append(f"{self.path}: ... and {more} more problems")
        super().__init__("\n".join(lines))


def direction(theta, phi):
    """Unit direction with inclination theta and azimuth phi (radians): (sin t, cos t cos p, cos t sin p)."""
    theta, phi = jnp.asarray(theta), jnp.asarray(phi)
    cos_theta = jnp.cos(theta)
    return jnp.stack([jnp.sin(theta), cos_theta * jnp.cos(phi), cos_theta * jnp.sin(phi)], axis=-1)


class Measurements(eqx.Module):
    """A table of measured far-field values (a pytree; stack several with :func:`stack`).

    Attributes:
      theta_i, phi_i: light direction, radians, shape (N,).
      theta_o, phi_o: detector direction, radians, shape (N,).
      value: measured values, shape (N, C).
      sigma: their standard deviations, shape (N, C), or None when unknown.
      channels: the C channel names (static), e.g. ("r", "g", "b").
      rotation: the rig's rotation of the fiber about its axis per row, radians, shape (N,),
        or None (no rotation stage). It turns the cross-section from y toward z; an elliptical
        section's rotation for the row is the fitted mounting rotation plus it.
    """

    theta_i: jnp.ndarray
    phi_i: jnp.ndarray
    theta_o: jnp.ndarray
    phi_o: jnp.ndarray
    value: jnp.ndarray
    sigma: jnp.ndarray | None
    rotation: jnp.ndarray | None
    channels: tuple = eqx.field(static=True)

    def __init__(self, theta_i, phi_i, theta_o, phi_o, value, sigma=None, *, channels=None, rotation=None):
        self.theta_i = jnp.asarray(theta_i)
        self.phi_i = jnp.asarray(phi_i)
        self.theta_o = jnp.asarray(theta_o)
        self.phi_o = jnp.asarray(phi_o)
        value = jnp.asarray(value)
        if value.ndim == self.theta_i.ndim:
            value = value[..., None]
        self.value = value
        self.sigma = None if sigma is None else jnp.broadcast_to(jnp.asarray(sigma), value.shape)
        self.rotation = (
            None if rotation is None else jnp.broadcast_to(jnp.asarray(rotation), self.theta_i.shape)
        )
        n = self.theta_i.shape
        for name in ("phi_i", "theta_o", "phi_o"):
            if getattr(self, name).shape != n:
                raise ValueError(
                    f"{name} must have the shape of theta_i {n}, got {getattr(self, name).shape}"
                )
        if value.shape[:-1] != n:
            raise ValueError(
                f"value must have shape {n + (value.shape[-1],)} (samples, channels), got {value.shape}"
            )
        if channels is None:
            channels = (
                ("r", "g", "b") if value.shape[-1] == 3 else tuple(str(k) for k in range(value.shape[-1]))
            )
        channels = tuple(str(c) for c in channels)
        if len(channels) != value.shape[-1]:
            raise ValueError(f"channels must name the {value.shape[-1]} channels of value, got {channels}")
        self.channels = channels

    @classmethod
    def from_degrees(
        cls, theta_i, phi_i, theta_o, phi_o, value, sigma=None, *, channels=None, rotation_deg=None
    ):
        """Construct from angles in degrees, as the CSV files hold them."""
        r = lambda x: np.deg2rad(np.asarray(x, dtype=float))  # noqa: E731
        rotation = None if rotation_deg is None else r(rotation_deg)
        return cls(
            r(theta_i), r(phi_i), r(theta_o), r(phi_o), value, sigma, channels=channels, rotation=rotation
        )

    @property
    def wi(self):
        """Light directions, (N, 3)."""
        return direction(self.theta_i, self.phi_i)

    @property
    def wo(self):
        """Detector directions, (N, 3)."""
        return direction(self.theta_o, self.phi_o)

    @property
    def num_samples(self) -> int:
        return self.value.shape[-2]

    @property
    def num_channels(self) -> int:
        return self.value.shape[-1]

    def take(self, index):
        """The rows ``index`` (NumPy index or boolean mask) as new Measurements."""
        index = np.asarray(index)
        t = lambda x: None if x is None else x[index]  # noqa: E731
        return Measurements(
            t(self.theta_i),
            t(self.phi_i),
            t(self.theta_o),
            t(self.phi_o),
            t(self.value),
            t(self.sigma),
            channels=self.channels,
            rotation=t(self.rotation),
        )


def stack(datasets):
    """Stack Measurements of equal shape and channels along a new leading (fiber) axis."""
    datasets = list(datasets)
    if not datasets:
        raise ValueError("stack needs at least one Measurements")
    first = datasets[0]
    for k, d in enumerate(datasets[1:], 1):
        if (d.rotation is None) != (first.rotation is None):
            raise ValueError(f"datasets[{k}] and datasets[0] differ in having a per-row rotation")
        if (
            d.channels != first.channels
            or d.value.shape != first.value.shape
            or (d.sigma is None) != (first.sigma is None)
        ):
            raise ValueError(
                f"datasets[{k}] has channels {d.channels}, value shape {d.value.shape}, "
                f"sigma {'absent' if d.sigma is None else 'present'}; datasets[0] has {first.channels}, "
                f"{first.value.shape}, sigma {'absent' if first.sigma is None else 'present'}"
            )
    arrays = lambda name: jnp.stack([getattr(d, name) for d in datasets])  # noqa: E731
    return Measurements(
        arrays("theta_i"),
        arrays("phi_i"),
        arrays("theta_o"),
        arrays("phi_o"),
        arrays("value"),
        None if first.sigma is None else arrays("sigma"),
        channels=first.channels,
        rotation=None if first.rotation is None else arrays("rotation"),
    )


# --- CSV -----------------------------------------------------------------------------------


def _parse_header(fields, where):
    """Column indices from a header; returns (angle_idx, value_idx, sigma_idx, channels, problems)."""
    problems = []
    names = [f.strip() for f in fields]
    seen = {}
    for col, name in enumerate(names, 1):
        if name in seen:
            problems.append(f"{where}: column {col} '{name}' repeats column {seen[name]}")
        else:
            seen[name] = col
    angle_idx = {}
    for a in ANGLE_COLUMNS:
        if a in seen:
            angle_idx[a] = seen[a] - 1
        else:
            problems.append(f"{where}: required column '{a}' is missing")
    value_idx, sigma_idx, channels = {}, {}, []
    for col, name in enumerate(names, 1):
        if name in ANGLE_COLUMNS or name == ROTATION_COLUMN:
            continue
        for prefix, table in (("value_", value_idx), ("sigma_", sigma_idx)):
            if name.startswith(prefix):
                ch = name[len(prefix) :]
                if not _CHANNEL_RE.match(ch):
                    problems.append(
                        f"{where}: column {col} '{name}': channel name '{ch}' must be letters, digits, '_', '.', '-'"
                    )
                elif ch not in table:
                    table[ch] = col - 1
                    if prefix == "value_":
                        channels.append(ch)
                break
        else:
            problems.append(
                f"{where}: column {col} '{name}' is not one of {', '.join(ANGLE_COLUMNS)}, {ROTATION_COLUMN}, "
                "value_<channel>, sigma_<channel>"
            )
    if not value_idx:
        problems.append(f"{where}: no value_<channel> column (e.g. value_r, value_g, value_b)")
    for ch in sigma_idx:
        if ch not in value_idx:
            problems.append(f"{where}: column 'sigma_{ch}' has no matching 'value_{ch}'")
    if sigma_idx:
        for ch in channels:
            if ch not in sigma_idx:
                problems.append(
                    f"{where}: column 'sigma_{ch}' is missing (sigma columns must cover every channel or none)"
                )
    return angle_idx, value_idx, sigma_idx, channels, problems


def _number(text):
    try:
        return float(text)
    except ValueError:
        return None


def parse_measurements(text, *, source="<string>"):
    """Parse CSV text into :class:`Measurements` (angles converted to radians).

    Raises :class:`MeasurementFileError` listing every problem with its line and column.
    """
    problems = []
    header = None
    rows = []
    reader = csv.reader(_io.StringIO(text))
    for fields in reader:
        line = reader.line_num
        if not fields or all(not f.strip() for f in fields) or fields[0].lstrip().startswith("#"):
            continue
        if header is None:
            header = (line, fields)
            angle_idx, value_idx, sigma_idx, channels, hp = _parse_header(fields, f"line {line} (header)")
            problems += hp
            if hp:
                break
            continue
        rows.append((line, fields))
    if header is None:
        raise MeasurementFileError(
            source, ["no header line (expected theta_i,phi_i,theta_o,phi_o,value_<channel>,...)"]
        )
    if problems:
        raise MeasurementFileError(source, problems)
    if not rows:
        raise MeasurementFileError(source, ["no data rows after the header"])
    names = [f.strip() for f in header[1]]
    ncol = len(names)
    data = np.zeros((len(rows), ncol))
    for r, (line, fields) in enumerate(rows):
        if len(fields) != ncol:
            problems.append(f"line {line}: {len(fields)} fields, the header has {ncol}")
            continue
        for c, field in enumerate(fields):
            x = _number(field.strip())
            if x is None:
                problems.append(
                    f"line {line}, column {c + 1} '{names[c]}': '{field.strip()}' is not a number"
                )
            elif not math.isfinite(x):
                problems.append(f"line {line}, column {c + 1} '{names[c]}': {field.strip()} is not finite")
            elif names[c] in ("theta_i", "theta_o") and abs(x) > 90.0:
                problems.append(
                    f"line {line}, column {c + 1} '{names[c]}': {x:g} is outside [-90, 90] degrees"
                )
            elif names[c].startswith("sigma_") and not x > 0.0:
                problems.append(f"line {line}, column {c + 1} '{names[c]}': {x:g} must be > 0")
            else:
                data[r, c] = x
    if problems:
        raise MeasurementFileError(source, problems)
    value = data[:, [value_idx[ch] for ch in channels]]
    sigma = data[:, [sigma_idx[ch] for ch in channels]] if sigma_idx else None
    a = {k: data[:, i] for k, i in angle_idx.items()}
    rotation = data[:, names.index(ROTATION_COLUMN)] if ROTATION_COLUMN in names else None
    return Measurements.from_degrees(
        a["theta_i"],
        a["phi_i"],
        a["theta_o"],
        a["phi_o"],
        value,
        sigma,
        channels=channels,
        rotation_deg=rotation,
    )


def read_measurements(path):
    """Read a measurement CSV file (format in the module docstring and ``docs/fitting.md``)."""
    try:
        with open(path, encoding="utf-8", newline="") as f:
            text = f.read()
    except OSError as e:
        raise MeasurementFileError(path, [f"cannot read: {e.strerror or e}"]) from None
    except UnicodeDecodeError as e:
        raise MeasurementFileError(path, [f"not UTF-8 text ({e.reason} at byte {e.start})"]) from None
    return parse_measurements(text, source=path)


def format_measurements(data: Measurements, *, comments=()):
    """CSV text of ``data`` (angles in degrees, values with 17 significant digits)."""
    if data.value.ndim != 2:
        raise ValueError(
            f"format_measurements takes one data set (value of shape (N, C)), got {data.value.shape}"
        )
    angles = ANGLE_COLUMNS if data.rotation is None else ANGLE_COLUMNS + ("rotation",)
    cols = (
        list(ANGLE_COLUMNS)
        + ([] if data.rotation is None else [ROTATION_COLUMN])
        + [f"value_{c}" for c in data.channels]
    )
    parts = [np.rad2deg(np.asarray(getattr(data, a), dtype=float))[:, None] for a in angles]
    parts.append(np.asarray(data.value, dtype=float))
    if data.sigma is not None:
        cols += [f"sigma_{c}" for c in data.channels]
        parts.append(np.asarray(data.sigma, dtype=float))
    table = np.concatenate(parts, axis=1)
    out = _io.StringIO()
    for c in comments:
        for line in str(c).splitlines():
            out.write(f"# {line}\n")
    out.write(",".join(cols) + "\n")
    for row in table:
        out.write(",".join(repr(float(x)) for x in row) + "\n")
    return out.getvalue()


def atomic_write(path, text: str):
    """Write ``text`` to ``path`` atomically: a temporary file in the same folder, fsync, rename."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix="-" + os.path.basename(path), dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def write_measurements(path, data: Measurements, *, comments=()):
    """Write ``data`` as a measurement CSV, atomically; ``comments`` become ``#`` lines at the top."""
    atomic_write(path, format_measurements(data, comments=comments))


# --- Results -------------------------------------------------------------------------------

RESULT_PARAM_KEYS = ("eta", "sigma_a", "beta_m", "beta_n", "alpha_deg", "scale")
RESULT_MELANIN_KEYS = ("eumelanin", "pheomelanin")
# The cross-section of a result ("cross_section" at the top level; absent = "circle") and the
# params keys each kind carries: the equal-area ellipse's aspect (minor / major) and the
# major axis's mounting rotation (docs/fitting.md §4).
SECTION_KINDS = ("circle", "ellipse", "random")
RESULT_SHAPE_KEYS = {"circle": (), "ellipse": ("aspect", "rotation_deg"), "random": ("aspect",)}
# The values a fit start may take from a result's params block (hairjax fit --init RESULT.json).
START_KEYS = RESULT_PARAM_KEYS + RESULT_MELANIN_KEYS + ("aspect", "rotation_deg")


def write_result(path, result: dict):
    """Write a fit result (the dict of :meth:`hairjax.FitResult.to_dict`) as JSON, atomically."""
    text = json.dumps(result, indent=2, allow_nan=False) + "\n"
    atomic_write(path, text)


def read_result(path):
    """Read a result JSON file and check that ``params`` holds the keys a renderer needs.

    Returns the dict. Raises :class:`MeasurementFileError` naming the key at fault.
    """
    try:
        with open(path, encoding="utf-8") as f:
            result = json.load(f)
    except OSError as e:
        raise MeasurementFileError(path, [f"cannot read: {e.strerror or e}"]) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        where = f"line {e.lineno}, column {e.colno}: " if isinstance(e, json.JSONDecodeError) else ""
        raise MeasurementFileError(
            path, [f"{where}not valid JSON ({e.msg if hasattr(e, 'msg') else e})"]
        ) from None
    return check_result(result, source=path)


def check_result(result, *, source="<result>"):
    """Validate the ``params`` block of a result dict (finite numbers in range)."""
    problems = []
    if not isinstance(result, dict) or not isinstance(result.get("params"), dict):
        raise MeasurementFileError(source, ["expected a JSON object with a 'params' object"])
    p = result["params"]
    ok = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)  # noqa: E731
    kind = result.get("cross_section", "circle")
    if kind not in SECTION_KINDS:
        raise MeasurementFileError(
            source, [f"cross_section must be one of {', '.join(SECTION_KINDS)}, got {kind!r}"]
        )
    for key in RESULT_PARAM_KEYS + RESULT_SHAPE_KEYS[kind]:
        if key not in p:
            problems.append(f"params.{key} is missing")
            continue
        x = p[key]
        if key == "sigma_a":
            if not isinstance(x, list) or not x or not all(ok(v) for v in x):
                problems.append(f"params.sigma_a must be a non-empty list of finite numbers, got {x!r}")
                continue
        elif not ok(x):
            problems.append(f"params.{key} must be a finite number, got {x!r}")
            continue
        # The ranges HairParams and fit starts use (hairjax._params.VALUE_RANGES).
        problems.extend(value_problems({key: x}, "params."))
    if problems:
        raise MeasurementFileError(source, problems)
    return result


def result_params(result, *, source="<result>"):
    """The checked ``params`` block of a result dict, as Python numbers: the keys of
    :data:`RESULT_PARAM_KEYS` (sigma_a a list of floats), and the melanin concentrations where
    present. The one reader of the result record (renderer export, fit starts, the CLI)."""
    p = check_result(result, source=source)["params"]
    out = {k: [float(v) for v in p[k]] if k == "sigma_a" else float(p[k]) for k in RESULT_PARAM_KEYS}
    out.update({k: float(p[k]) for k in RESULT_MELANIN_KEYS if k in p})
    out.update({k: float(p[k]) for k in RESULT_SHAPE_KEYS[result.get("cross_section", "circle")]})
    return out


def section_from_result(result, *, source="<result>"):
    """The cross-section of a result dict: :class:`hairjax.Circle`, or the equal-area
    :class:`hairjax.Ellipse` ``(k ** -0.5, k ** 0.5, rotation)`` of aspect k (rotation None for
    the random orientation)."""
    from ._cross_section import Circle, Ellipse

    p = result_params(result, source=source)
    kind = result.get("cross_section", "circle")
    if kind == "circle":
        return Circle()
    k = p["aspect"]
    return Ellipse(k**-0.5, k**0.5, math.radians(p["rotation_deg"]) if kind == "ellipse" else None)


def params_from_result(result):
    """(HairParams, scale) from a result dict (tilt converted from degrees)."""
    from ._params import HairParams

    p = result_params(result)
    params = HairParams.from_degrees(
        eta=p["eta"],
        sigma_a=p["sigma_a"],
        beta_m=p["beta_m"],
        beta_n=p["beta_n"],
        alpha_deg=p["alpha_deg"],
    )
    return params, p["scale"]
