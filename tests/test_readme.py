"""Every ```python block of README.md runs as written.

One substitution, so the test takes seconds rather than a minute per block: `preset(name)`
(as `skylight_jax.preset`, `runner.preset` and `presets.preset`) returns the tiny
configuration of tests/conftest.py (`tiny_config`) whatever preset the README names. The name
must still be a real preset (a typo in the README fails), and nothing else is replaced: the
blocks import, call and index exactly what a reader would. A block that fails to run (a
missing import, a renamed function, a wrong keyword) fails this test.
"""

import os
import pathlib
import re
import shlex
import shutil
import subprocess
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


# ------------------------------------------------------------------ shell commands
# Issue 20, item 9.2: every shell command of README.md must work when typed, as written, in a
# fresh shell once `make run` has built .venv: `make <target>`, a program of .venv/bin/ (the
# venv's python and pip, the console scripts of pyproject.toml) or, after the activation line
# ``. .venv/bin/activate``, such a program by its bare name.

ROOT = README.parent
_FENCE = re.compile(r"^(?P<indent>[ \t]*)```(?P<lang>[\w-]*)[ \t]*$")
SHELL_LANGS = {"bash", "sh", "shell", "console"}
SHELL_WORDS = {"for", "do", "done", "wait", "cd", "export", "then", "fi"}
POSIX_TOOLS = {"head", "tail", "grep", "cat", "ls", "less", "tee", "wc", "sort"}  # in pipes


def fenced_blocks(text: str) -> list[tuple[int, str, list[tuple[int, str]]]]:
    """(line number of the fence, language, [(line number, line)]) of every fenced block."""
    lines = text.splitlines()
    out, i = [], 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        close = re.compile(rf"^{re.escape(m['indent'])}```[ \t]*$")
        j = i + 1
        while j < len(lines) and not close.match(lines[j]):
            j += 1
        if j == len(lines):
            raise AssertionError(f"README.md:{i + 1}: ``` block is never closed")
        out.append((i + 1, m["lang"], [(k + 1, lines[k][len(m["indent"]):])
                                       for k in range(i + 1, j)]))
        i = j + 1
    return out


def shell_commands(lang: str, lines) -> list[tuple[int, str]]:
    """(line number, command) of a shell block, continuation lines joined, comments cut;
    in a console block only the ``$ `` lines (and their continuations) are commands."""
    out, cur, start = [], None, 0
    for n, line in lines:
        if cur is None:
            if lang == "console":
                if not line.startswith("$ "):
                    continue
                line = line[2:]
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            cur, start = "", n
        cur += " " + line.rstrip().removesuffix("\\")
        if not line.rstrip().endswith("\\"):
            out.append((start, re.sub(r"\s+#.*$", "", cur).strip()))
            cur = None
    return out


def _installed_programs() -> set[str]:
    """What .venv/bin/ holds after the Makefile's install: the venv's python and pip and the
    console scripts of pyproject.toml."""
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    return {"python", "python3", "pip", "pip3", *scripts}


def _make_targets() -> set[str]:
    rules = re.findall(r"^([A-Za-z0-9_.-]+):", (ROOT / "Makefile").read_text(), re.M)
    return {r for r in rules if not r.startswith(".")}


def command_problems(text: str) -> list[str]:
    """Every shell command of `text` (README.md) that would not run as typed, with why; and
    every fenced block without a language (it would escape this check)."""
    programs, targets = _installed_programs(), _make_targets()
    activated = False
    problems = []
    for fence, lang, lines in fenced_blocks(text):
        if not lang:
            problems.append(f"README.md:{fence}: a ``` block without a language (bash, "
                            "console, python, text)")
            continue
        if lang not in SHELL_LANGS:
            continue
        for n, cmd in shell_commands(lang, lines):
            for part in re.split(r"\s*(?:;|&&|\|\||\||&)\s*", cmd):
                words = shlex.split(part)
                while words and (re.match(r"^[A-Za-z_]\w*=", words[0])
                                 or words[0] in SHELL_WORDS):
                    words.pop(0)  # VAR=value prefixes, `for ... do`, `done`, `wait`
                if not words or part.split()[0] == "for":
                    continue
                prog, args = words[0], words[1:]
                why = None
                if prog in (".", "source"):
                    if args != [".venv/bin/activate"]:
                        why = "sources something other than .venv/bin/activate"
                    activated = True
                elif prog == "make":
                    asked = [a for a in args if not a.startswith("-") and "=" not in a]
                    missing = [t for t in asked if t not in targets]
                    if missing:
                        why = f"the Makefile has no target {missing[0]!r}"
                elif prog in POSIX_TOOLS:
                    pass
                elif prog.startswith(".venv/bin/") or (activated and "/" not in prog):
                    name = prog.removeprefix(".venv/bin/")
                    if name not in programs:
                        why = (f"{name!r} is not in .venv/bin after the install (there: "
                               f"{', '.join(sorted(programs))})")
                    elif name.startswith("python") and args and args[0].endswith(".py") \
                            and not (ROOT / args[0]).is_file():
                        why = f"{args[0]} does not exist"
                else:
                    why = (f"{prog!r} is not on PATH in a fresh shell: write "
                           f"'.venv/bin/{prog}' or 'make ...'")
                if why:
                    problems.append(f"README.md:{n}: {cmd!r}: {why}")
    return problems


def test_readme_shell_commands_run_as_typed():
    assert any(lang in SHELL_LANGS for _, lang, _ in fenced_blocks(README.read_text()))
    problems = command_problems(README.read_text())
    assert not problems, "\n".join(problems)


def test_command_check_finds_what_a_fresh_shell_refuses():
    """The check above fails on the commands a new user met (issue 20, item 9.2)."""
    text = ("```\nskylight-jax trade --preset quick\n```\n\n"
            "```bash\nskylight-jax run --out r   # not on PATH\n"
            "python experiments/trade_study.py --out t\n"
            ".venv/bin/python experiments/no_such_script.py\n"
            "make no-such-target\nmake run\n.venv/bin/skylight-jax keys | head -3\n"
            "X=1 .venv/bin/jupyter lab\n```\n\n"
            "```console\n$ .venv/bin/skylight-jax keys\nskylight-jax: error: an output line\n```\n"
            "```bash\n. .venv/bin/activate\nskylight-jax keys\n```\n")
    problems = command_problems(text)
    assert [p.split(":")[1] for p in problems] == ["1", "6", "7", "8", "9", "12"], problems
    assert "without a language" in problems[0]
    assert "'skylight-jax' is not on PATH" in problems[1]
    assert "'python' is not on PATH" in problems[2]
    assert "no_such_script.py does not exist" in problems[3]
    assert "no target 'no-such-target'" in problems[4]
    assert "'jupyter' is not in .venv/bin" in problems[5]


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_make_notebook_starts_jupyterlab_as_root_too(tmp_path):
    """JupyterLab refuses to run as root without --allow-root; ``make notebook`` passes it
    exactly when the user is root (a dry run: nothing is installed or started)."""
    p = subprocess.run(["make", "-n", "-C", str(ROOT), "notebook", f"VENV={tmp_path}/venv"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    lab = [ln for ln in p.stdout.splitlines() if "jupyter lab" in ln]
    assert len(lab) == 1, p.stdout
    assert ("--allow-root" in lab[0]) == (os.geteuid() == 0), lab[0]


def test_studies_shell_commands_run_as_typed():
    """docs/STUDIES.md (the README's measured studies) holds commands too: the same rule."""
    text = (ROOT / "docs" / "STUDIES.md").read_text()
    assert any(lang in SHELL_LANGS for _, lang, _ in fenced_blocks(text))
    problems = command_problems(text)
    assert not problems, "\n".join(problems)
