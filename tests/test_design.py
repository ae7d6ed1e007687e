"""docs/DESIGN.md's module table names every module of the package, and only those."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_design_module_table_matches_the_files():
    text = (ROOT / "docs" / "DESIGN.md").read_text()
    listed = set(re.findall(r"^\| `([a-z_/]+\.py)` \|", text, re.M))
    files = {str(p.relative_to(ROOT / "skylight_jax")) for p in (ROOT / "skylight_jax").rglob(
        "*.py") if p.name != "__init__.py"}
    assert listed == files, (f"in DESIGN.md but not in the package: {sorted(listed - files)}; "
                             f"in the package but not in DESIGN.md: {sorted(files - listed)}")
