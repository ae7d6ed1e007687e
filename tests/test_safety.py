"""The command line never loses data, checks its output location before any work, and turns
only user errors into one line (issue 12, "Why" 1, 3, 5, 6, 8), typed as a user would.

Each refusal runs ``python -m skylight_jax.cli`` on the default (quick) preset: were it
refused only after the work, it would take minutes instead of the seconds asserted here.
"""

import contextlib
import os
import re
import signal
import stat
import subprocess
import sys
import threading
import time

import pytest
from conftest import TINY

from skylight_jax.core import files
from skylight_jax.experiment import presets


def _cli(*args, cwd, env=None, timeout=180):
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "skylight_jax.cli", *args], cwd=cwd,
                       capture_output=True, text=True, timeout=timeout,
                       env={**os.environ, **(env or {})})
    p.wall = time.perf_counter() - t0
    return p


def _tree(root):
    """Every path under `root` with its bytes (files) or None (directories)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for d in dirnames:
            out[os.path.relpath(os.path.join(dirpath, d), root)] = None
        for f in filenames:
            path = os.path.join(dirpath, f)
            with open(path, "rb") as fh:
                out[os.path.relpath(path, root)] = fh.read()
    return out


def _leftovers(root):
    return sorted(p for p in _tree(root) if ".staging-" in p or ".old-" in p or ".new-" in p)


def _assert_one_line_error(p, needle, code=2):
    assert p.returncode == code, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith("skylight-jax: error: "), lines[0]
    assert needle in lines[0], lines[0]


@pytest.fixture
def user_area(tmp_path):
    """A working directory holding a user's directory, a plain file and a home directory."""
    (tmp_path / "userdir").mkdir()
    (tmp_path / "userdir" / "important.txt").write_text("do not delete\n")
    (tmp_path / "afile").write_text("a plain file\n")
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "notes.txt").write_text("mine\n")
    (tmp_path / "list.json").write_text("[1, 2, 3]\n")
    return tmp_path


REFUSALS = [
    (["run", "--out", "userdir", "--overwrite"], "did not write"),
    (["run", "--out", "userdir"], "did not write"),
    (["run", "--out", "", "--overwrite"], "empty string"),
    (["run", "--out", ".", "--overwrite"], "is the current directory"),
    (["run", "--out", "..", "--overwrite"], "parent of the current directory"),
    (["run", "--out", "/", "--overwrite"], "root directory"),
    (["run", "--out", "HOME", "--overwrite"], "home directory"),
    (["run", "--out", "afile", "--overwrite"], "is not a directory"),
    (["run", "--out", "afile/sub"], "cannot be written"),
    (["run", "--out", "/proc/x"], "cannot be written"),
    (["run", "--out", "/proc/x/y"], "cannot be written"),
    (["sweep", "--param", "seed", "--values", "1", "--out", "userdir", "--overwrite"],
     "did not write"),
    (["run", "--config", "list.json", "--out", "r"], "table of keys at the top level"),
    (["run", "--preset", "fastest", "--out", "r"], "unknown preset 'fastest'; allowed: "
     + ", ".join(sorted(presets.PRESETS))),
    (["run", "--set", "planner.grid_spacing=10", "--out", "r"], "grid_spacing_m"),
    # the values are parsed and validated (a negative list is not taken for an option); the
    # refusal then comes from the output location, before the base run
    (["sensitivity", "--param", "pan_offset_deg", "--values", "-1,0.1", "--out", "afile/s"],
     "cannot be written"),
    (["sensitivity", "--param", "range_std", "--values", "-1,0.1", "--out", "r"],
     "range_std must be in [0.0, 100.0]"),
]


@pytest.mark.slow
@pytest.mark.parametrize("args,needle", REFUSALS, ids=[" ".join(a) for a, _ in REFUSALS])
def test_refused_in_seconds_one_line_nothing_touched(user_area, args, needle,
                                                     tmp_path_factory):
    if any(a.startswith("/proc") for a in args) and not os.path.isdir("/proc/self"):
        pytest.skip("no /proc")
    home = str(user_area / "home")
    args = [home if a == "HOME" else a for a in args]
    before = _tree(user_area)
    mpl = str(tmp_path_factory.mktemp("mpl"))  # matplotlib's cache, not in the user's home
    p = _cli(*args, cwd=user_area, env={"HOME": home, "MPLCONFIGDIR": mpl})
    # one line on stderr and no progress bar: refused before the run started (no timed
    # assertion; a run would print its stages, and write where the tree check looks)
    _assert_one_line_error(p, needle)
    assert "experiment:" not in p.stderr
    assert _tree(user_area) == before  # nothing deleted, nothing created, nothing left
    assert not os.path.exists("/proc/x")


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_unwritable_parent_refused(user_area):
    ro = user_area / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        p = _cli("run", "--out", "ro/run", cwd=user_area)
        _assert_one_line_error(p, "cannot be written")
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


@pytest.mark.slow
def test_overrides_in_any_order_on_the_command_line(tmp_path):
    """The issue's three --set, in its order: each alone would break the rim check."""
    sets = ["scene.pit_radius=45", "scene.pit_undercut=15", "scene.target_size=150"]
    p = _cli("keys", "--preset", "paper", *[x for s in sets for x in ("--set", s)],
             cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "scene.pit_radius = 45.0" in p.stdout and "scene.target_size = 150.0" in p.stdout


@pytest.mark.slow
def test_keys_into_a_closed_pipe_is_quiet(tmp_path):
    """``skylight-jax keys | head -3``: the reader goes away; no traceback, status 141."""
    proc = subprocess.Popen([sys.executable, "-m", "skylight_jax.cli", "keys", "--preset",
                             "quick"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    proc.stdout.close()  # before the first line is written: every write meets a closed pipe
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 141, err
    assert err == ""
    shell = subprocess.run(
        ["bash", "-c", f"set -o pipefail; {sys.executable} -m skylight_jax.cli keys "
                       "--preset quick | head -3"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert len(shell.stdout.splitlines()) == 3 and shell.returncode in (0, 141)
    assert shell.stderr == ""


@pytest.mark.slow
def test_sigterm_leaves_nothing_behind(tmp_path):
    """A real run, terminated once its staging directory exists: exit 143, one line, no
    hidden ``.run.staging-*`` left and no run directory."""
    args = ["run", "--preset", "small", "--quiet", "--out", "run"]
    for s in [*TINY, "figures=false", "exports=false"]:
        args += ["--set", s]
    proc = subprocess.Popen([sys.executable, "-m", "skylight_jax.cli", *args], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not any(".run.staging-" in n for n in os.listdir(tmp_path)):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no staging directory appeared"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 143, err
    assert "Traceback" not in err
    assert err.strip().splitlines() == [
        "skylight-jax: interrupted (SIGTERM); no partial output was left"]
    assert os.listdir(tmp_path) == []


def _wait_for_library(proc, name, deadline):
    """Until the process has loaded a shared library whose path holds `name` (Linux: its
    memory map names it): the imports have got that far."""
    maps = f"/proc/{proc.pid}/maps"
    while True:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"{name} was never loaded"
        with contextlib.suppress(OSError), open(maps) as f:
            if name in f.read():
                return
        time.sleep(0.01)


INTERRUPTS = [  # (moment, signal, a library loaded by then, or what the progress bar shows)
    ("import", signal.SIGINT, "lib:jaxlib"),  # JAX's extension is being initialised
    # JAX is imported (its gc callback installed), scipy and trimesh are being imported
    ("startup", signal.SIGINT, "lib:/scipy/"),
    ("compile", signal.SIGINT, "lander]"),  # the first kernels compile in the lander stage
    ("mid-run", signal.SIGINT, "rover]"),  # Embree's casting threads and XLA at work
    ("mid-run", signal.SIGTERM, "rover]"),
]


@pytest.mark.slow
@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads /proc/<pid>/maps")
@pytest.mark.parametrize("moment,sig,marker", INTERRUPTS,
                         ids=[f"{m}-{s.name}" for m, s, _ in INTERRUPTS])
def test_interrupt_at_any_moment_exits_at_once_and_leaves_nothing(tmp_path, moment, sig,
                                                                  marker):
    """Issue 20, item 9.1: Ctrl-C while JAX is imported was swallowed by JAX's gc callback
    (the run went on and exited 0), and mid-run it sometimes crashed (SIGSEGV) in teardown.
    Every moment: exit 130 (SIGTERM 143), one line on stderr besides the progress bar, and
    neither the run directory nor the parent directory the run created is left."""
    args = ["run", "--preset", "small", "--out", "runs/r"]
    for s in [*TINY, "figures=false", "exports=false"]:
        args += ["--set", s]
    if marker.startswith("lib:"):
        args.append("--quiet")
    proc = subprocess.Popen([sys.executable, "-m", "skylight_jax.cli", *args], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    err = bytearray()
    reader = threading.Thread(target=lambda: [err.extend(b) for b in iter(
        lambda: os.read(proc.stderr.fileno(), 4096), b"")], daemon=True)
    reader.start()
    deadline = time.monotonic() + 240
    try:
        if marker.startswith("lib:"):
            _wait_for_library(proc, marker[4:], deadline)
        else:
            while marker.encode() not in err:
                assert proc.poll() is None, (proc.returncode, err.decode()[-3000:])
                assert time.monotonic() < deadline, f"{marker!r} never shown"
                time.sleep(0.05)
        proc.send_signal(sig)
        proc.wait(timeout=120)  # a swallowed interrupt would run on to the end (exit 0)
    finally:
        proc.kill()
        proc.wait()
    reader.join(timeout=10)
    text = err.decode()
    assert proc.returncode == {signal.SIGINT: 130, signal.SIGTERM: 143}[sig], text[-3000:]
    lines = [ln for ln in re.split(r"[\r\n]+", text) if ln.strip()
             and not re.match(r"experiment: +\d+%\|", ln)]  # the progress bar's frames
    assert lines == [f"skylight-jax: interrupted ({sig.name}); no partial output was left"], \
        text[-3000:]
    assert os.listdir(tmp_path) == []


def test_in_process_main_gives_the_signals_back(capsys):
    """`cli.main` called in a process that is not the command (a test, an experiment script)
    installs the interrupt watcher for the call only: the handlers and the wakeup fd are the
    caller's again afterwards."""
    from skylight_jax import cli, interrupts

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    assert not interrupts.installed()
    assert cli.main(["keys", "--preset", "small"]) == 0
    assert not interrupts.installed()
    assert {s: signal.getsignal(s) for s in before} == before
    assert signal.set_wakeup_fd(-1) == -1  # none was left set
    assert "planner.grid_spacing_m" in capsys.readouterr().out


@pytest.mark.slow
def test_real_run_files_0644_marked_and_only_ours_replaced(tmp_path):
    """One real run of the tiny config: every file 0644 and directory 0755 (less the umask),
    the marker; then --overwrite replaces it, and a user's file put into it blocks that."""
    args = ["run", "--preset", "small", "--quiet", "--out", "run"]
    for s in TINY:
        args += ["--set", s]
    p = _cli(*args, cwd=tmp_path, timeout=900)  # a whole (tiny) run: minutes under load
    assert p.returncode == 0, p.stderr[-3000:]
    run = tmp_path / "run"
    assert files.written_kind(run) == "run"
    assert files.read_json(run / files.MARKER)["schema"] == files.SCHEMA
    mask = os.umask(0)
    os.umask(mask)
    modes = {}
    for path in run.rglob("*"):
        modes.setdefault(stat.S_IMODE(path.stat().st_mode), []).append(path.name)
    assert set(modes) == {0o644 & ~mask, 0o755 & ~mask}, modes
    assert {"lander.npz", "truth.npz", "lander.ply", "results.json"} <= set(
        modes[0o644 & ~mask])
    assert stat.S_IMODE(run.stat().st_mode) == 0o755 & ~mask
    assert _leftovers(tmp_path) == []


def test_a_bug_keeps_its_traceback(tmp_path, monkeypatch, capsys):
    """A plain ValueError from deep code is not a user error: it propagates (exit 1 with a
    traceback from the console script), and the staging directory is still removed."""
    from skylight_jax import cli
    from skylight_jax.experiment import runner

    def broken(cfg, progress=True):
        raise ValueError("a bug deep in the code")

    monkeypatch.setattr(runner, "run", broken)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="a bug deep"):
        cli.main(["run", "--preset", "small", "--out", "run"])
    assert os.listdir(tmp_path) == []
    assert "error" not in capsys.readouterr().err


@pytest.mark.slow
def test_help_is_true(capsys):
    from skylight_jax import cli
    from skylight_jax.core import config

    assert cli.main(["run", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--set planner.grid_spacing_m=10" in text
    config.get_path(presets.preset("quick"), "planner.grid_spacing_m")  # a real key
    assert " | ".join(presets.PRESETS) in text and "small" in text


def test_values_with_leading_minus_reach_the_parser():
    from skylight_jax import cli

    assert cli.normalize_argv(["sensitivity", "--values", "-1,0.1", "--values", "2"]) == [
        "sensitivity", "--values=-1,0.1", "--values", "2"]
    assert cli.normalize_argv(["--values", "--out"]) == ["--values", "--out"]
    args = cli._parser().parse_args(cli.normalize_argv(
        ["sensitivity", "--param", "pan_offset_deg", "--values", "-1,-0.5", "--out", "x"]))
    assert args.values == ["-1,-0.5"]


@pytest.mark.slow
@pytest.mark.parametrize("env, needle", [
    # XLA_FLAGS cleared: the test process's forced device count would take precedence
    ({"SKYLIGHT_HOST_DEVICES": "abc", "XLA_FLAGS": ""},
     "SKYLIGHT_HOST_DEVICES must be an integer"),
    ({"SKYLIGHT_COORDINATOR": "127.0.0.1:1", "SKYLIGHT_NUM_PROCESSES": "x"},
     "SKYLIGHT_NUM_PROCESSES must be an integer"),
    ({"SKYLIGHT_COORDINATOR": "127.0.0.1:1", "SKYLIGHT_NUM_PROCESSES": "2"},
     "SKYLIGHT_PROCESS_ID must be set"),
    # a coordinator without its port (jax.distributed raised an IndexError)
    ({"SKYLIGHT_COORDINATOR": "localhost", "SKYLIGHT_NUM_PROCESSES": "1",
      "SKYLIGHT_PROCESS_ID": "0"},
     "SKYLIGHT_COORDINATOR must be host:port with a port in [1, 65535], got 'localhost'"),
    ({"SKYLIGHT_COORDINATOR": "127.0.0.1:1", "SKYLIGHT_NUM_PROCESSES": "0",
      "SKYLIGHT_PROCESS_ID": "0"}, "SKYLIGHT_NUM_PROCESSES must be an integer >= 1, got 0"),
    ({"SKYLIGHT_ONE_CORE_COMPILE": "yes"}, "SKYLIGHT_ONE_CORE_COMPILE must be 0 (off) or 1"),
])
def test_bad_environment_is_one_line(tmp_path, env, needle):
    p = _cli("sensitivity", "--param", "range_std", "--values", "0", "--out",
             str(tmp_path / "out"), cwd=tmp_path, env=env)
    _assert_one_line_error(p, needle)
    assert not (tmp_path / "out").exists() and not _leftovers(tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("env, needle", [
    # no NVIDIA GPU here: JAX raised a bare AssertionError from the resource check
    ({"JAX_PLATFORMS": "cuda"}, "JAX_PLATFORMS='cuda': JAX cannot start a backend"),
    ({"SKYLIGHT_ONE_CORE_COMPILE": "2"}, "SKYLIGHT_ONE_CORE_COMPILE must be 0 (off) or 1"),
])
def test_bad_runtime_environment_refuses_a_run(tmp_path, env, needle):
    if env.get("JAX_PLATFORMS") == "cuda" and os.path.exists("/dev/nvidiactl"):
        pytest.skip("this machine may have an NVIDIA GPU")
    p = _cli("run", "--preset", "small", "--out", str(tmp_path / "out"), cwd=tmp_path,
             env=env)
    _assert_one_line_error(p, needle)
    assert not (tmp_path / "out").exists() and not _leftovers(tmp_path)


@pytest.mark.slow
def test_bad_runtime_environment_is_refused_before_the_scene(monkeypatch):
    from skylight_jax.core.errors import ConfigError
    from skylight_jax.experiment import runner

    def boom(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(runner, "make_scene", boom)
    monkeypatch.setenv("SKYLIGHT_ONE_CORE_COMPILE", "on")
    with pytest.raises(ConfigError, match="SKYLIGHT_ONE_CORE_COMPILE must be 0"):
        runner.run(presets.preset("small"), progress=False)
