"""The ``hairjax`` command: simulate -> fit -> export, bad input, progress, demo.

Expected behaviour from issue 5: a bad file is reported with line and column, the command
exits non-zero, no result file is written and no traceback is shown; RESULT.json has the
documented keys; ``--strict`` turns an untrustworthy fit into exit status 3.
"""

import io as _io
import json
import os
import subprocess
import sys
import time

import jax
import pytest

from hairjax import cli

GEOMETRY_FLAGS = ["--n-phi", "48", "--n-theta", "32", "--aperture", "0"]  # the geometry of tests/test_fit.py


@pytest.fixture(autouse=True)
def _same_cache(monkeypatch):
    """The CLI's compilation cache is the one the test run uses (conftest)."""
    monkeypatch.setenv("HAIRJAX_CACHE", jax.config.jax_compilation_cache_dir or "off")


def _simulate(path, *extra):
    rc = cli.main(
        ["--quiet", "simulate", "--out", str(path), "--scale", "2", "--seed", "3", *GEOMETRY_FLAGS, *extra]
    )
    assert rc == 0
    return path


def test_console_script_is_installed():
    """`hairjax --help` works as an installed command (pyproject [project.scripts])."""
    exe = os.path.join(os.path.dirname(sys.executable), "hairjax")
    cmd = [exe, "--help"] if os.path.exists(exe) else [sys.executable, "-m", "hairjax.cli", "--help"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0
    for sub in ("fit", "simulate", "export", "demo"):
        assert sub in out.stdout


def test_simulate_fit_export_round_trip(tmp_path, capsys):
    csv = _simulate(tmp_path / "d.csv")
    text = csv.read_text()
    assert text.startswith("# hairjax simulate") and "truth:" in text
    res, fig = tmp_path / "r.json", tmp_path / "f.png"
    assert cli.main(["--quiet", "fit", str(csv), "--out", str(res), "--plot", str(fig)]) == 0
    out = capsys.readouterr().out
    assert "verdict: trustworthy" in out and "chi2/dof" in out
    r = json.loads(res.read_text())
    for k in ("params", "stderr", "converged", "chi2_per_dof", "steps", "solver", "seconds"):
        assert k in r
    assert set(r["params"]) >= {"eta", "sigma_a", "beta_m", "beta_n", "alpha_deg", "scale"}
    assert abs(r["params"]["eta"] / 1.55 - 1) < 0.005 and abs(r["params"]["scale"] / 2 - 1) < 0.01
    assert fig.stat().st_size > 10_000
    for to, marker in (
        ("pbrt", 'Material "hair"'),
        ("mitsuba", '"ext_ior": 1.0'),
        ("blender", "ShaderNodeBsdfHairPrincipled"),
    ):
        assert cli.main(["--quiet", "export", str(res), "--to", to]) == 0
        assert marker in capsys.readouterr().out
    pbrt = tmp_path / "hair.pbrt"
    assert cli.main(["--quiet", "export", str(res), "--to", "pbrt", "--out", str(pbrt)]) == 0
    assert pbrt.read_text().startswith('Material "hair"')


def test_fit_with_init_and_free(tmp_path):
    """--init key=value pairs and --free: fixed parameters keep the given value, null stderr."""
    csv = _simulate(tmp_path / "d.csv")
    res = tmp_path / "r.json"
    rc = cli.main(
        [
            "--quiet",
            "fit",
            str(csv),
            "--out",
            str(res),
            "--free",
            "eta,sigma_a,beta_m,beta_n",
            "--init",
            "eta=1.5,sigma_a=0.5 0.9 1.8,alpha_deg=2.5,scale=2",
            "--starts",
            "1",
        ]
    )
    assert rc == 0
    r = json.loads(res.read_text())
    assert r["params"]["alpha_deg"] == pytest.approx(2.5) and r["stderr"]["alpha_deg"] is None
    assert r["free"] == ["eta", "sigma_a", "beta_m", "beta_n"]


BAD_ROWS = [
    "theta_i,phi_i,theta_o,phi_o,value_r,value_g,value_b",
    "10,0,-10,170,0.5,0.25,0.125",
    "10,0,-10,175,0.5,0.25,0.125",
    "# a comment",
    "10,0,-10,180,0.5,oops,0.125",
    "10,0,-10,185,0.5,0.25,0.125",
    "10,0,95,190,0.5,0.25,0.125",
]


def test_bad_file_exits_2_with_line_and_column_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(BAD_ROWS) + "\n")
    res = tmp_path / "r.json"
    res.write_text("previous result\n")
    assert cli.main(["fit", str(bad), "--out", str(res)]) == 2
    err = capsys.readouterr().err
    assert "line 5, column 6 'value_g': 'oops' is not a number" in err
    assert "line 7, column 3 'theta_o': 95 is outside [-90, 90] degrees" in err
    assert "Traceback" not in err
    assert res.read_text() == "previous result\n"  # untouched
    assert sorted(os.listdir(tmp_path)) == ["bad.csv", "r.json"]


def test_bad_file_in_a_fresh_process_has_no_traceback(tmp_path):
    """The installed entry point, end to end: exit status 2, message, no traceback, no file."""
    bad = tmp_path / "bad.csv"
    bad.write_text("theta_i,phi_i,theta_o,valu_r\n1,2,3,4\n")
    res = tmp_path / "r.json"
    out = subprocess.run(
        [sys.executable, "-m", "hairjax.cli", "fit", str(bad), "--out", str(res)],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, HAIRJAX_CACHE="off"),
    )
    assert out.returncode == 2
    assert "required column 'phi_o' is missing" in out.stderr and "'valu_r' is not one of" in out.stderr
    assert "Traceback" not in out.stderr
    assert not res.exists()


def test_bad_arguments_exit_2(tmp_path, capsys):
    csv = tmp_path / "d.csv"
    csv.write_text("\n".join(BAD_ROWS[:3]) + "\n")
    assert cli.main(["fit", str(csv), "--out", str(tmp_path / "missing" / "r.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["fit", str(csv), "--out", str(tmp_path / "r.json"), "--init", "eta"]) == 2
    assert "key=value" in capsys.readouterr().err
    assert cli.main(["simulate", "--out", str(tmp_path / "s.csv"), "--beta-m", "1.5"]) == 2
    assert "--beta-m must be finite and in (0, 1], got 1.5" in capsys.readouterr().err
    # a value the library would reject deep inside (a run-time error, exit 1) is caught here
    assert cli.main(["simulate", "--out", str(tmp_path / "s.csv"), "--alpha-deg", "nan"]) == 2
    assert "--alpha-deg must be finite" in capsys.readouterr().err
    assert cli.main(["simulate", "--out", str(tmp_path / "s.csv"), "--eumelanin", "-1"]) == 2
    assert "--eumelanin must be finite and in [0, inf), got -1.0" in capsys.readouterr().err
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({"params": {"eta": 0.5}}))
    assert cli.main(["export", str(broken), "--to", "pbrt"]) == 2
    assert "params.eta must be finite and in [1, inf), got 0.5" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists() and not (tmp_path / "s.csv").exists()


def test_strict_exit_status_for_an_untrustworthy_fit(tmp_path, capsys):
    """5 % outliers and least squares: the result is written, flagged, and --strict exits 3."""
    csv = _simulate(tmp_path / "d.csv", "--outliers", "0.05")
    res = tmp_path / "r.json"
    assert cli.main(["--quiet", "fit", str(csv), "--out", str(res), "--strict"]) == 3
    r = json.loads(res.read_text())
    assert r["trustworthy"] is False and any("chi2/dof" in w for w in r["warnings"])
    assert "NOT trustworthy" in capsys.readouterr().out


def test_progress_shows_a_clock_for_long_stages():
    buf = _io.StringIO()
    p = cli.Progress(stream=buf, after=0.01)
    with p.stage("working"):
        time.sleep(0.1)
    text = buf.getvalue()
    assert "working ..." in text and "still working" in text and "working: done in" in text
    quiet = _io.StringIO()
    with cli.Progress(quiet=True, stream=quiet).stage("x"):
        pass
    assert quiet.getvalue() == ""


@pytest.mark.slow
def test_demo(tmp_path, capsys):
    """`hairjax demo`: brown hair simulated, fitted without init, table of true and fitted values, a figure."""
    fig = tmp_path / "demo.png"
    assert cli.main(["--quiet", "demo", "--plot", str(fig), "--out", str(tmp_path / "r.json")]) == 0
    out = capsys.readouterr().out
    assert "true" in out and "off/sigma" in out and "fit in" in out and "verdict: trustworthy" in out
    assert fig.stat().st_size > 10_000
    r = json.loads((tmp_path / "r.json").read_text())
    assert abs(r["params"]["eta"] / 1.55 - 1) < 0.005
