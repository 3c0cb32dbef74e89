"""Build the API reference (HTML, with pdoc) from the docstrings of every public module.

    .venv/bin/python scripts/api_docs.py                 # -> docs/api/index.html
    .venv/bin/python scripts/api_docs.py --out /tmp/api

Every public module of ``scrimp_runtime``, ``training``, ``exporter`` and ``fleet_sim`` gets a page
(private modules, those starting with ``_``, and ``__main__`` do not). pdoc reports what it cannot
document (a module that fails to import, a broken link, an annotation it cannot parse) as a Python
warning; this script treats any warning as a failure and exits 1 after listing them, so the reference
stays complete (``tests/test_docs.py`` builds it). Needs the ``docs`` extra (pdoc) and, for the
trainer's pages, the ``train`` extra (torch).
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("scrimp_runtime", "training", "exporter", "fleet_sim")


def public_modules(packages=PACKAGES) -> list[str]:
    """The dotted names of every public module of the packages, packages first."""
    names = []
    for package in packages:
        names.append(package)
        root = importlib.import_module(package)
        for info in pkgutil.walk_packages(root.__path__, prefix=package + "."):
            if not any(part.startswith("_") for part in info.name.split(".")):
                names.append(info.name)
    return names


def build(out: Path) -> tuple[list[str], list[str]]:
    """Write the reference into ``out``; return (the modules documented, the warnings pdoc gave)."""
    import pdoc
    import pdoc.extract
    import pdoc.render

    pdoc.render.configure(docformat="restructuredtext", footer_text="SCRIMP fleet planner", search=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # pdoc adds the submodules of a package it is given, except where the package's ``__all__``
        # leaves them out: name only the modules it would not find by itself
        specs, covered = [], set()
        for name in public_modules():
            if name not in covered:
                specs.append(name)
                covered.update(pdoc.extract.walk_specs([name]))
        pdoc.pdoc(*specs, output_directory=out)
    return sorted(covered), [f"{w.category.__name__}: {w.message}" for w in caught]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "api", help="output folder (default docs/api)")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    try:
        modules, problems = build(args.out)
    except ModuleNotFoundError as error:
        print(f"api_docs: {error}; install the docs extra: scripts/setup.sh all,docs", file=sys.stderr)
        return 1
    for problem in problems:
        print(f"api_docs: {problem}", file=sys.stderr)
    print(f"{len(modules)} modules -> {args.out / 'index.html'}" + (f", {len(problems)} warnings" if problems else ""))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
