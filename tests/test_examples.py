"""The code examples of README.md and docs/*.md run as written, as a new user would run them.

Every fenced block whose info string starts with ``python`` is run; the blocks of one file
run in order in one namespace (a page reads as one script), in a fresh working directory
that holds ``DATA.csv``, the synthetic scans ``hairjax simulate --out DATA.csv`` writes (the
file the docs' examples read). Nothing is imported for them: a block that forgets an import
fails, as it would for a reader. Warnings are errors, as in the rest of the suite.

Words after ``python`` in the info string (invisible on a rendered page) tag a block:
``notest`` leaves it out (for an example that needs a renderer or a file of the reader's
own), ``slow`` puts its file in the slow set. A block that runs a fit is slow as well.
Expected behaviour: each block runs without an exception, in the default float32 (the
subprocess does not turn x64 on).
"""

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_FENCE = re.compile(r"^(?P<indent> *)```(?P<info>[^\n`]*)\n(?P<body>.*?)^(?P=indent)```", re.M | re.S)
_FITS = re.compile(r"\bfit(_problem|_solve)?\(")


def _blocks(page):
    """(first line number, tags, source) of each python block of ``page``."""
    text = page.read_text(encoding="utf-8")
    out = []
    for m in _FENCE.finditer(text):
        words = m["info"].split()
        if not words or words[0] != "python":
            continue
        line = text.count("\n", 0, m.start()) + 2
        out.append((line, set(words[1:]), textwrap.dedent(m["body"])))
    return out


def _cases():
    cases = []
    for page in PAGES:
        blocks = [b for b in _blocks(page) if "notest" not in b[1]]
        if not blocks:
            continue
        slow = any("slow" in tags or _FITS.search(src) for _, tags, src in blocks)
        name = str(page.relative_to(ROOT))
        cases.append(pytest.param(name, blocks, id=name, marks=[pytest.mark.slow] if slow else []))
    return cases


# Blocks that fail on the pages as they stand, by page and first line: the test expects the
# failure there (and only there) until the page is mended, then asks for the entry's removal.
KNOWN_BROKEN = {}

_RUNNER = """
import json, sys, traceback, warnings
warnings.simplefilter("error")
warnings.filterwarnings("ignore", category=DeprecationWarning)
if any("DATA.csv" in source for _, source in BLOCKS):
    from hairjax import cli
    cli.main(["simulate", "--out", "DATA.csv"])
namespace = {"__name__": "__main__"}
for line, source in BLOCKS:
    try:
        exec(compile(source, f"{PAGE}, block at line {line}", "exec"), namespace)
    except BaseException:
        traceback.print_exc()
        print(json.dumps({"failed": line}), file=sys.stderr)
        sys.exit(1)
"""


@pytest.mark.parametrize("page, blocks", _cases())
def test_examples_run(page, blocks, tmp_path):
    """The page's python blocks, in a child process with the package's default settings
    (float32), in a fresh directory."""
    env = dict(
        os.environ,
        PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
        MPLBACKEND="Agg",
    )
    env.pop("JAX_ENABLE_X64", None)
    if jax.config.jax_compilation_cache_dir:  # tests/conftest.py
        env["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir
    program = f"PAGE = {page!r}\nBLOCKS = {[(line, src) for line, _, src in blocks]!r}\n" + _RUNNER
    run = subprocess.run(
        [sys.executable, "-c", program], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1800
    )
    first_lines = {line: src.strip().splitlines()[0] for line, _, src in blocks}
    known = {
        line: KNOWN_BROKEN[page, first]
        for line, first in first_lines.items()
        if (page, first) in KNOWN_BROKEN
    }
    failed = re.findall(r'^\{"failed": (\d+)\}$', run.stderr, re.M)
    if run.returncode != 0 and failed and int(failed[-1]) in known:
        pytest.xfail(f"{page}, block at line {failed[-1]}: {known[int(failed[-1])]}")
    assert run.returncode == 0, run.stderr[-4000:] + run.stdout[-2000:]
    assert not known, f"{page}: blocks at lines {sorted(known)} now run: remove them from KNOWN_BROKEN"
