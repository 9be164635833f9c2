"""hairjax.io: the measurement CSV format (docs/fitting.md), its validation, atomic writes.

Expected values come from the format's definition: angles are stored in degrees and read
back in radians; every bad field is reported with its 1-based line number and column.
"""

import json
import math
import os

import numpy as np
import pytest

from hairjax import io

HEADER = "theta_i,phi_i,theta_o,phi_o,value_r,value_g,value_b,sigma_r,sigma_g,sigma_b\n"
ROW = "10,0,-10,170,0.5,0.25,0.125,0.005,0.0025,0.00125\n"


def _data(n=7, channels=("r", "g", "b"), sigma=True, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.uniform(0.0, 2.0, (n, len(channels)))
    return io.Measurements.from_degrees(
        rng.uniform(-80, 80, n),
        rng.uniform(-180, 180, n),
        rng.uniform(-80, 80, n),
        rng.uniform(-180, 180, n),
        v,
        0.01 * v + 1e-3 if sigma else None,
        channels=channels,
    )


def test_round_trip_is_exact(tmp_path):
    """Written with 17 significant digits, values read back bit for bit; angles via degrees to 1e-15."""
    d = _data()
    path = tmp_path / "d.csv"
    io.write_measurements(path, d, comments=["made by a test", "second line"])
    text = path.read_text()
    assert text.startswith("# made by a test\n# second line\ntheta_i,phi_i,theta_o,phi_o,value_r")
    back = io.read_measurements(path)
    assert back.channels == ("r", "g", "b")
    np.testing.assert_array_equal(np.asarray(back.value), np.asarray(d.value))
    np.testing.assert_array_equal(np.asarray(back.sigma), np.asarray(d.sigma))
    for name in ("theta_i", "phi_i", "theta_o", "phi_o"):
        np.testing.assert_allclose(
            np.asarray(getattr(back, name)), np.asarray(getattr(d, name)), rtol=0, atol=1e-14
        )


def test_spectral_channels_and_no_sigma(tmp_path):
    """Any channel names (e.g. wavelengths) in header order; sigma columns are optional."""
    d = _data(channels=("450", "550", "650", "700"), sigma=False)
    path = tmp_path / "s.csv"
    io.write_measurements(path, d)
    back = io.read_measurements(path)
    assert back.channels == ("450", "550", "650", "700")
    assert back.sigma is None
    assert back.value.shape == (7, 4)


def test_directions_follow_the_frame():
    """sin(theta) = w.x and phi = atan2(w.z, w.y) (the library's frame)."""
    d = io.Measurements.from_degrees([30.0], [0.0], [-20.0], [90.0], [[1.0]])
    wi, wo = np.asarray(d.wi)[0], np.asarray(d.wo)[0]
    np.testing.assert_allclose(wi, [0.5, math.sqrt(3) / 2, 0.0], atol=1e-15)
    assert math.isclose(math.asin(wo[0]), math.radians(-20.0), abs_tol=1e-14)
    assert math.isclose(math.atan2(wo[2], wo[1]), math.radians(90.0), abs_tol=1e-14)


def test_comments_blank_lines_and_spaces_are_accepted():
    text = "# note\n\n" + HEADER.replace(",", " , ") + "\n" + ROW + "   \n# trailing comment\n" + ROW
    d = io.parse_measurements(text)
    assert d.num_samples == 2
    assert math.isclose(float(d.theta_i[0]), math.radians(10.0))


@pytest.mark.parametrize(
    "text, expected",
    [
        ("theta_i,phi_i,phi_o,value_r\n1,2,3,4\n", ["line 1 (header): required column 'theta_o' is missing"]),
        ("theta_i,phi_i,theta_0,phi_o,value_r\n1,2,3,4,5\n", ["column 3 'theta_0' is not one of"]),
        ("theta_i,phi_i,theta_o,phi_o\n1,2,3,4\n", ["no value_<channel> column"]),
        (
            "theta_i,phi_i,theta_o,phi_o,value_r,value_r\n1,2,3,4,5,6\n",
            ["column 6 'value_r' repeats column 5"],
        ),
        (
            "theta_i,phi_i,theta_o,phi_o,value_r,value_g,sigma_r\n1,2,3,4,5,6,7\n",
            ["column 'sigma_g' is missing"],
        ),
        (
            "theta_i,phi_i,theta_o,phi_o,value_r,sigma_x\n1,2,3,4,5,6\n",
            ["'sigma_x' has no matching 'value_x'"],
        ),
        (
            HEADER + "10,0,-10,170,abc,0.25,0.125,0.005,0.0025,0.00125\n",
            ["line 2, column 5 'value_r': 'abc' is not a number"],
        ),
        (
            HEADER + "10,0,-10,170,nan,0.25,0.125,0.005,0.0025,0.00125\n",
            ["line 2, column 5 'value_r': nan is not finite"],
        ),
        (
            HEADER + "10,0,-10,inf,1,0.25,0.125,0.005,0.0025,0.00125\n",
            ["line 2, column 4 'phi_o': inf is not finite"],
        ),
        (
            HEADER + "10,0,-95,170,1,0.25,0.125,0.005,0.0025,0.00125\n",
            ["line 2, column 3 'theta_o': -95 is outside [-90, 90]"],
        ),
        (
            HEADER + "10,0,-10,170,1,0.25,0.125,0.005,0,0.00125\n",
            ["line 2, column 9 'sigma_g': 0 must be > 0"],
        ),
        (HEADER + "10,0,-10,170,1\n", ["line 2: 5 fields, the header has 10"]),
        ("", ["no header line"]),
        (HEADER, ["no data rows"]),
    ],
)
def test_bad_files_name_line_and_column(text, expected):
    """Each problem is reported with where it is (1-based line; column number and name)."""
    with pytest.raises(io.MeasurementFileError) as e:
        io.parse_measurements(text, source="bad.csv")
    msg = str(e.value)
    for part in expected:
        assert part in msg, msg
    assert msg.startswith("bad.csv: ")


def test_all_problems_are_reported_at_once():
    """A file with several bad rows lists all of them (capped, with a count of the rest)."""
    rows = "".join(f"10,0,-10,170,x{k},0.25,0.125,0.005,0.0025,0.00125\n" for k in range(30))
    with pytest.raises(io.MeasurementFileError) as e:
        io.parse_measurements(HEADER + rows, source="many.csv")
    assert len(e.value.problems) == 30
    msg = str(e.value)
    assert "line 2, column 5" in msg and "line 21, column 5" in msg
    assert "... and 10 more problems" in msg


def test_unreadable_and_non_utf8_files(tmp_path):
    with pytest.raises(io.MeasurementFileError, match="cannot read"):
        io.read_measurements(tmp_path / "missing.csv")
    p = tmp_path / "latin1.csv"
    p.write_bytes(HEADER.encode() + b"\xff\xfe\n")
    with pytest.raises(io.MeasurementFileError, match="not UTF-8"):
        io.read_measurements(p)


def test_atomic_write_replaces_whole_or_keeps_old(tmp_path):
    """A write that fails midway leaves the old file and no temporary file behind."""
    path = tmp_path / "r.json"
    io.atomic_write(path, "old\n")
    with pytest.raises(UnicodeEncodeError):
        io.atomic_write(path, "new " + "\ud800")  # a lone surrogate cannot be encoded
    assert path.read_text() == "old\n"
    assert sorted(os.listdir(tmp_path)) == ["r.json"]
    io.atomic_write(path, "new\n")
    assert path.read_text() == "new\n"


def test_result_files_are_validated(tmp_path):
    good = {
        "params": {
            "eta": 1.55,
            "sigma_a": [0.5, 0.8, 1.6],
            "beta_m": 0.3,
            "beta_n": 0.3,
            "alpha_deg": 2.0,
            "scale": 1.0,
        }
    }
    p = tmp_path / "r.json"
    io.write_result(p, good)
    assert io.read_result(p)["params"]["eta"] == 1.55
    params, scale = io.params_from_result(good)
    assert math.isclose(float(params.alpha), math.radians(2.0)) and scale == 1.0
    bad = json.loads(json.dumps(good))
    bad["params"]["beta_m"] = 1.5
    del bad["params"]["scale"]
    io.write_result(p, bad)
    with pytest.raises(io.MeasurementFileError) as e:
        io.read_result(p)
    assert "params.beta_m must be finite and in (0, 1], got 1.5" in str(
        e.value
    ) and "params.scale is missing" in str(e.value)
    p.write_text("{not json")
    with pytest.raises(io.MeasurementFileError, match="line 1, column 2: not valid JSON"):
        io.read_result(p)
    with pytest.raises(ValueError):
        io.write_result(p, {"params": {"eta": float("nan")}})  # JSON has no NaN: refused, not written
    assert p.read_text() == "{not json"


def test_measurements_shape_checks_and_stack():
    with pytest.raises(ValueError, match="phi_i must have the shape of theta_i"):
        io.Measurements([0.0, 0.1], [0.0], [0.0, 0.1], [0.0, 0.1], [[1.0], [1.0]])
    with pytest.raises(ValueError, match="channels must name the 2 channels"):
        io.Measurements([0.0], [0.0], [0.0], [0.0], [[1.0, 2.0]], channels=("r",))
    s = io.stack([_data(seed=1), _data(seed=2)])
    assert s.value.shape == (2, 7, 3)
    with pytest.raises(ValueError, match="datasets\\[1\\]"):
        io.stack([_data(), _data(n=5)])
    assert _data().take(np.array([0, 2])).num_samples == 2
