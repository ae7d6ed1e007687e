"""Updates tests/slow_tests.txt from a measured run: every test that took `--over` seconds or
more (setup, call and teardown, as pytest's JUnit report counts them) joins the slow tier.

    .venv/bin/python -m pytest -q --junitxml=/tmp/all.xml      # the whole suite, measured
    .venv/bin/python tests/helpers/tier.py /tmp/all.xml --fresh
    .venv/bin/python -m pytest -q -m "not slow" --junitxml=/tmp/fast.xml
    .venv/bin/python tests/helpers/tier.py /tmp/fast.xml       # adds to the list

The second pass is needed because a module fixture's setup is counted in the first test that
uses it: once that test is slow-tier, the next one pays it in the fast tier. `make
test-tiers` runs all four. conftest.py marks the listed tests `slow`, so `make test-fast`
(``-m "not slow"``) skips them; tests marked slow in their own file stay slow either way.
"""

import argparse
import pathlib
import xml.etree.ElementTree as ET

OUT = pathlib.Path(__file__).resolve().parent.parent / "slow_tests.txt"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("junit", help="the JUnit XML of a whole-suite run")
    ap.add_argument("--over", type=float, default=3.0, help="seconds (default 3)")
    ap.add_argument("--fresh", action="store_true", help="replace the list (default: add)")
    args = ap.parse_args()
    slow = []
    if OUT.is_file() and not args.fresh:
        slow = [ln.strip() for ln in OUT.read_text().splitlines()
                if ln.strip() and not ln.startswith("#")]
    for case in ET.parse(args.junit).iter("testcase"):
        if float(case.get("time", 0.0)) >= args.over:
            path = case.get("classname").replace(".", "/") + ".py"
            slow.append(f"{path}::{case.get('name')}")
    header = (f"# Tests measured at {args.over:g} s or more on the project's 2-core CPU\n"
              "# (tests/helpers/tier.py): the slow tier, skipped by make test-fast.\n")
    OUT.write_text(header + "".join(f"{n}\n" for n in sorted(set(slow))))
    print(f"{len(set(slow))} slow tests -> {OUT}")


if __name__ == "__main__":
    main()
