"""Every ```python block of README.md runs as written.

One substitution, so the test takes seconds rather than a minute per block: `preset(name)`
(as `skylight_jax.preset`, `runner.preset` and `presets.preset`) returns the tiny
configuration of tests/conftest.py (`tiny_config`) whatever preset the README names. The name
must still be a real preset (a typo in the README fails), and nothing else is replaced: the
blocks import, call and index exactly what a reader would. A block that fails to run (a
missing import, a renamed function, a wrong keyword) fails this test.
"""

import pathlib
import re
import textwrap

import pytest
from conftest import tiny_config

README = pathlib.Path(__file__).parent.parent / "README.md"
_OPEN = re.compile(r"^(?P<indent>[ \t]*)```python[ \t]*$")


def python_blocks(text: str) -> list[tuple[int, str]]:
    """(first line number, dedented source) of each ```python fence, indented ones included
    (a fence inside a list item is indented like the item's text)."""
    lines = text.splitlines()
    out, i = [], 0
    while i < len(lines):
        m = _OPEN.match(lines[i])
        if not m:
            i += 1
            continue
        close = re.compile(rf"^{re.escape(m['indent'])}```[ \t]*$")
        j = i + 1
        while j < len(lines) and not close.match(lines[j]):
            j += 1
        if j == len(lines):
            raise AssertionError(f"README.md:{i + 1}: ```python block is never closed")
        out.append((i + 2, textwrap.dedent("\n".join(lines[i + 1:j])) + "\n"))
        i = j + 1
    return out


BLOCKS = python_blocks(README.read_text())


def test_readme_has_python_blocks():
    assert BLOCKS, "README.md has no ```python block (this test would check nothing)"


def test_block_extraction_handles_indented_fences():
    text = ("intro\n\n* item:\n\n  ```python\n  x = 1\n  if x:\n      y = 2\n  ```\n\n"
            "```bash\nls\n```\n")
    assert python_blocks(text) == [(6, "x = 1\nif x:\n    y = 2\n")]


@pytest.mark.parametrize("lineno,source", BLOCKS, ids=[f"line{n}" for n, _ in BLOCKS])
def test_readme_block_runs(lineno, source, monkeypatch):
    import skylight_jax as sj
    from skylight_jax.experiment import presets

    tiny = tiny_config()
    real_preset = presets.preset
    asked = []

    def tiny_preset(name, *args, **kwargs):
        real_preset(name, *args, **kwargs)  # the README's preset name must exist
        asked.append(name)
        return tiny

    for module in (sj, presets):
        monkeypatch.setattr(module, "preset", tiny_preset)
    namespace = {"__name__": "__readme__"}
    code = compile(source, f"README.md:{lineno}", "exec")
    exec(code, namespace)
    # What the sensitivity snippet's comment promises: one value per member, for every key
    # it names (coverage, and precision beside it).
    out, params = namespace.get("out"), namespace.get("params")
    if isinstance(out, dict) and "combined_coverage" in out and isinstance(params, dict):
        n = len(next(iter(params.values())))
        promised = re.findall(r'"(\w+)": \(', source)
        assert "combined_coverage" in promised and "combined_precision" in promised
        for key in promised:
            assert out[key].shape == (n,), key
