"""Check that every citation and link in the docs resolves inside the repository.

    python .ci/check_links.py          # README.md, docs/, experiments/, tests/data/README.md
    python .ci/check_links.py --all    # also hairjax/ and tests/*.py

Checked, in each file:
- Markdown links and images ``[text](path)``: the path exists (web links and anchors are
  not followed);
- file paths such as ``docs/theory.md`` or ``experiments/pareto.py`` (globs: their folder);
- sections: ``docs/theory.md §4`` (also ``§6-§8``) has a heading ``## §4``; in another file
  ``docs/fitting.md §5`` has a heading ``## 5.``; ``docs/stability.md item 8`` (also
  ``items 3-7``) is item 8 of its numbered list of failure points;
- tests: ``tests/test_x.py::test_name`` (and a following ``::test_other``) is defined there;
- code: ``hairjax.module.name`` names a module of hairjax/ that defines ``name``, and so
  does ``_module.name`` where hairjax/_module.py exists;
- no citation of files outside the repository (the project's notes or seed files).

Prints one line per problem and exits with status 1 if there is any.
"""

import argparse
import glob
import os
import re
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
# The project's notes outside the repository (spelled so that this line does not match itself).
FORBIDDEN = re.compile(r"PHYSICS\.md|PERFORMANCE[-]NOTES|STYLE\.md|shared[/]|[/]seeds[/]|seed[ ]note")
PATH = re.compile(
    r"(?<![\w/.])((?:docs|experiments|tests|hairjax|\.ci)/[\w./*{},-]*"
    r"\.(?:md|py|png|csv|json|txt))"
)
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
SECTION = re.compile(r"(docs/\w+\.md)\s+((?:§\d+(?:\s*(?:-|,|and)\s*)?)+)")
ITEMS = re.compile(r"(docs/stability\.md)\s+items?\s+(\d+)(?:\s*-\s*(\d+))?")
TEST = re.compile(r"(tests/test_\w+\.py)((?:::\w+)+)")
MORE_TESTS = re.compile(r"`::(test_\w+)`")
CODE = re.compile(r"(?<![\w./])hairjax\.(_?[a-z]\w*)\.([A-Za-z_]\w*)")
BARE = re.compile(r"(?<![\w./])(_[a-z]\w*)\.([A-Za-z_]\w*)")


def _files(everything):
    names = ["README.md", "tests/data/README.md"]
    names += sorted(glob.glob("docs/*.md", root_dir=ROOT))
    names += sorted(glob.glob("experiments/**/*.py", root_dir=ROOT, recursive=True))
    names += sorted(glob.glob("experiments/**/*.md", root_dir=ROOT, recursive=True))
    if everything:
        names += sorted(glob.glob("hairjax/**/*.py", root_dir=ROOT, recursive=True))
        names += sorted(glob.glob("tests/*.py", root_dir=ROOT))
    return [n for n in names if os.path.exists(os.path.join(ROOT, n))]


def _read(name):
    with open(os.path.join(ROOT, name), encoding="utf-8") as fh:
        return fh.read()


GENERATED = ("experiments/benchmarks/results/",)  # written by the benchmarks, committed only from quiet runs


def _exists(path):
    """A path, or a glob or a generated file whose folder exists (``results/*.json`` may
    match nothing yet)."""
    if any(c in path for c in "*{") or path.startswith(GENERATED):
        return os.path.isdir(os.path.join(ROOT, os.path.dirname(path.split("*")[0].split("{")[0])))
    return os.path.exists(os.path.join(ROOT, path))


def _sections(name):
    """Section numbers of a doc: ``## §N`` headings, or ``## N.`` headings."""
    text = _read(name)
    return {int(m) for m in re.findall(r"^#+\s+§?(\d+)[.\s]", text, re.M)}


def _items(name):
    """Numbers of the list under the stability page's numbered failure points."""
    text = _read(name)
    start = text.find("## The numbered failure points")
    end = text.find("\n## ", start + 1)
    return {int(m) for m in re.findall(r"^(\d+)\. ", text[start:end], re.M)} if start >= 0 else set()


def _defines(module_file, name):
    text = _read(module_file)
    pattern = rf"^\s*(?:def|class)\s+{name}\b|^\s*{name}\s*[:=]|\b{name}\s+as\s+{name}\b|^\s*{name}\.def"
    return re.search(pattern, text, re.M)


def _numbers(spec):
    """§6-§8, §2, §3 -> {6, 7, 8, 2, 3}."""
    out, nums = set(), [int(x) for x in re.findall(r"\d+", spec)]
    for m in re.finditer(r"§(\d+)\s*-\s*§(\d+)", spec):
        out |= set(range(int(m.group(1)), int(m.group(2)) + 1))
    return out | set(nums)


def check(name):
    text, problems = _read(name), []
    here = os.path.dirname(name)
    for lineno, line in enumerate(text.splitlines(), 1):
        where = f"{name}:{lineno}"
        outside = FORBIDDEN.search(line)
        if outside:
            problems.append(f"{where}: cites a file outside the repository: {outside.group(0)}")
        if name.endswith(".md"):
            for target in LINK.findall(line):
                if re.match(r"[a-z]+:|#", target):
                    continue
                path = os.path.normpath(os.path.join(here, target.split("#")[0]))
                if not os.path.exists(os.path.join(ROOT, path)):
                    problems.append(f"{where}: link to a missing file: {target}")
        for path in PATH.findall(line):
            path = path.rstrip(".,")
            if not _exists(path):
                problems.append(f"{where}: missing file: {path}")
        for doc, spec in SECTION.findall(line):
            if os.path.exists(os.path.join(ROOT, doc)):
                missing = sorted(_numbers(spec) - _sections(doc))
                if missing:
                    problems.append(f"{where}: {doc} has no section {', '.join(f'§{n}' for n in missing)}")
        for doc, first, last in ITEMS.findall(line):
            wanted = set(range(int(first), int(last or first) + 1))
            missing = sorted(wanted - _items(doc))
            if missing:
                problems.append(f"{where}: {doc} has no item {', '.join(map(str, missing))}")
        last_test_file = None
        for path, names in TEST.findall(line):
            last_test_file = path
            for test in names.strip(":").split("::"):
                if os.path.exists(os.path.join(ROOT, path)) and not _defines(path, test):
                    problems.append(f"{where}: {path} defines no {test}")
        if last_test_file:
            for test in MORE_TESTS.findall(line):
                if not _defines(last_test_file, test):
                    problems.append(f"{where}: {last_test_file} defines no {test}")
        for strict, pattern in ((True, CODE), (False, BARE)):
            for module, attr in pattern.findall(line):
                module_file = f"hairjax/{module}.py"
                if not os.path.exists(os.path.join(ROOT, module_file)):
                    if strict and not os.path.isdir(os.path.join(ROOT, "hairjax", module)):
                        problems.append(f"{where}: no module hairjax/{module}.py ({module}.{attr})")
                    continue
                if attr not in ("py",) and not _defines(module_file, attr):
                    problems.append(f"{where}: {module_file} defines no {attr}")
    return problems


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--all", action="store_true", help="also check hairjax/ and tests/*.py")
    args = ap.parse_args()
    names = _files(args.all)
    problems = [p for name in names for p in check(name)]
    print("\n".join(problems) if problems else f"all citations and links resolve ({len(names)} files)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
