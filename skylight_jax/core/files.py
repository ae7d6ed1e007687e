"""Output directories and atomic file writes: the one place that writes files.

A run is written into a hidden staging directory next to its target (``.NAME.staging-*``),
created before any work, and renamed into place only when every file is complete, so an
interrupted run (Ctrl-C, SIGTERM, a crash, a bad value found late) never leaves a half-written
output directory behind, and a bad output location fails in seconds.

Every directory this program writes holds a marker file, `MARKER` (JSON: schema, kind,
version). ``overwrite`` replaces only such a directory, of the same kind, with its files
complete; anything else (a user's directory, a file, the current directory or one of its
parents, the home directory, ``/``) is refused with `OutputExistsError` and left untouched.
Files are written with mode 0644 and directories 0755, less the umask.

Every change this module makes to the file system holds `interrupts.write_lock`, and the
staging directories (with the parents they created) are registered with
`interrupts.remove_on_interrupt`: the CLI's interrupt handler takes the lock, so no file is
half-written and nothing new appears, removes them and exits.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import os
import pathlib
import shutil
import signal
import tempfile
import threading
from typing import Any

import numpy as np

from skylight_jax.core import interrupts
from skylight_jax.core.errors import ConfigError, OutputExistsError, one_line
from skylight_jax.core.version import __version__

MARKER = ".skylight-jax-run"
SCHEMA = "skylight_jax.output/1"
# The version of a run directory's results.json (experiment/results_schema.json holds the
# schema itself); the run marker names it.
RESULTS_SCHEMA = "skylight_jax.results/1"
# The files that make a directory of each kind complete (besides the marker).
KINDS = {"run": ("results.json", "config.json"), "sweep": ("sweep.json",),
         "sensitivity": ("sensitivity.json",), "trade": ("trade.json",)}


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if hasattr(obj, "__array__") and hasattr(obj, "shape"):
        return _jsonable(np.asarray(obj))
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """0644 less the process umask: the mode of every file written here."""
    return 0o644 & ~_umask()


def dir_mode() -> int:
    """0755 less the process umask: the mode of the staging (and so the output) directory."""
    return 0o755 & ~_umask()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp"):
    """Yields a temporary path next to `path`; when the block completes, the file written
    there gets `file_mode` and is renamed onto `path` (on failure it is removed).

    For writers that need a file name (np.savez, a C library); `write_atomic` uses it too.
    Creates the missing parent directories. The whole block holds `interrupts.write_lock`.
    """
    path = pathlib.Path(path)
    with interrupts.write_lock:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
        os.close(fd)
        try:
            yield tmp
            os.chmod(tmp, file_mode())  # mkstemp makes 0600; outputs are meant to be shared
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise


def write_atomic(path: str | os.PathLike, data: bytes | str) -> pathlib.Path:
    """Writes a file through a temporary sibling and `os.replace`, so readers never see half;
    creates the missing parent directories."""
    with atomic_path(path) as tmp, open(tmp, "wb" if isinstance(data, bytes) else "w") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    return pathlib.Path(path)


def write_json(path: str | os.PathLike, obj: Any) -> pathlib.Path:
    """Atomic JSON write; numpy/jax arrays become lists, non-finite floats become null."""
    return write_atomic(path, json.dumps(_jsonable(obj), indent=2, sort_keys=False) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    return json.loads(pathlib.Path(path).read_text())


# ------------------------------------------------------------------ markers: what we wrote


def write_marker(directory: str | os.PathLike, kind: str) -> pathlib.Path:
    """Marks `directory` as a `kind` directory written by this program."""
    if kind not in KINDS:
        raise ValueError(f"output kind must be one of {sorted(KINDS)}, got {kind!r}")
    marker = {"schema": SCHEMA, "kind": kind, "version": __version__,
              "written": datetime.datetime.now().isoformat(timespec="seconds")}
    if kind == "run":
        marker["results_schema"] = RESULTS_SCHEMA
    return write_json(pathlib.Path(directory) / MARKER, marker)


def written_kind(directory: str | os.PathLike) -> str | None:
    """The kind of output directory this program wrote at `directory`, or None.

    A directory is ours when its marker is valid and the kind's files (`KINDS`) are there, or
    when it holds only a valid marker (a sweep directory just created).
    """
    d = pathlib.Path(directory)
    try:
        marker = read_json(d / MARKER)
        names = {p.name for p in d.iterdir()}
    except (OSError, ValueError):
        return None
    if not (isinstance(marker, dict) and marker.get("schema") == SCHEMA
            and marker.get("kind") in KINDS):
        return None
    kind = marker["kind"]
    if names == {MARKER} or all((d / f).is_file() for f in KINDS[kind]):
        return kind
    return None


# ------------------------------------------------------------------ checking a location


def _protected(path: pathlib.Path) -> str | None:
    """Why `path` may never be an output directory (None when it may)."""
    candidates = {pathlib.Path(os.path.abspath(path)), pathlib.Path(os.path.realpath(path))}
    cwd = pathlib.Path(os.path.realpath(os.getcwd()))
    try:
        home = pathlib.Path(os.path.realpath(pathlib.Path.home()))
    except (KeyError, RuntimeError):
        home = None
    for p in candidates:
        if p == pathlib.Path(p.anchor):
            return "the root directory"
        if home is not None and p == home:
            return "your home directory"
        if p == cwd:
            return "the current directory"
        if cwd.is_relative_to(p):
            return "a parent of the current directory"
    return None


def _is_empty_dir(path: pathlib.Path) -> bool:
    return path.is_dir() and not any(path.iterdir())


def check_output_dir(out: str | os.PathLike, overwrite: bool = False,
                     kind: str = "run") -> pathlib.Path:
    """Checks that `out` may receive a `kind` directory; returns it as a Path.

    Allowed: a path that does not exist, an empty directory, and (with `overwrite`) a complete
    `kind` directory this program wrote. Everything else raises `OutputExistsError` (one
    line); nothing is touched.
    """
    text = os.fspath(out)
    if not str(text).strip():
        raise OutputExistsError("--out must name a directory, got an empty string")
    path = pathlib.Path(text)
    why = _protected(path)
    if why is not None:
        raise OutputExistsError(f"--out {text!r} is {why}; choose a new directory for the "
                                "output")
    if not (path.exists() or path.is_symlink()):
        return path
    if not path.is_dir():
        raise OutputExistsError(f"--out {text!r} exists and is not a directory")
    if _is_empty_dir(path):
        return path
    found = written_kind(path)
    if found is None:
        raise OutputExistsError(
            f"--out {text!r} already exists and holds files skylight-jax did not write (no "
            f"complete {MARKER} marker); it is never replaced, not even with --overwrite: "
            "choose a new directory")
    if found != kind:
        raise OutputExistsError(f"--out {text!r} is a skylight-jax {found} directory, not a "
                                f"{kind} directory; choose a new directory")
    if not overwrite:
        raise OutputExistsError(
            f"--out {text!r} already exists; choose a new directory or pass --overwrite")
    return path


def _make_parents(directory: pathlib.Path) -> list[pathlib.Path]:
    """Creates `directory` and its missing parents; returns those created, deepest first.

    A directory that appears meanwhile (another process of a `jax.distributed` sweep making
    the same parent) is used and not counted as created."""
    missing = []
    p = directory
    while not (p.exists() or p.is_symlink()) and p != p.parent:
        missing.append(p)
        p = p.parent
    created = []
    for d in reversed(missing):
        try:
            d.mkdir()
        except FileExistsError:
            if not d.is_dir():
                raise
            continue
        created.append(d)
    return created[::-1]


def _nearest_existing(path: pathlib.Path) -> pathlib.Path:
    while not (path.exists() or path.is_symlink()) and path != path.parent:
        path = path.parent
    return path


def _remove_dirs(dirs: list[pathlib.Path]) -> None:
    for d in dirs:  # deepest first; only if still empty
        with contextlib.suppress(OSError):
            d.rmdir()


def _cannot_write(text: str, e: OSError, directory: pathlib.Path) -> ConfigError:
    """`e` raised while creating `directory` (or a staging directory in it), as one line."""
    reason = e.strerror or one_line(e)
    return ConfigError(f"--out {text!r} cannot be written: cannot create a directory in "
                       f"{str(directory)!r}: {reason}")


@contextlib.contextmanager
def _interrupts_deferred():
    """SIGINT / SIGTERM arriving inside the block are delivered when it ends (main thread
    only), so a rename sequence is never cut in half."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    sigs = [s for s in (signal.SIGINT, getattr(signal, "SIGTERM", None)) if s is not None]
    old = {s: signal.getsignal(s) for s in sigs}
    for s in sigs:
        if old[s] is None:  # a handler set outside Python: it cannot be restored, leave it
            del old[s]
        else:
            signal.signal(s, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        for s in dict.fromkeys(pending):
            signal.raise_signal(s)


def _commit(stage: pathlib.Path, out: pathlib.Path, overwrite: bool, kind: str) -> None:
    """Moves the finished `stage` onto `out` (re-checked now: the run took a while)."""
    try:
        check_output_dir(out, overwrite, kind)
    except OutputExistsError as e:
        # Something appeared at `out` meanwhile: keep the results beside it, visibly.
        keep = pathlib.Path(tempfile.mkdtemp(dir=out.parent, prefix=f"{out.name}.new-"))
        os.replace(stage, keep / out.name)
        raise OutputExistsError(f"{one_line(e)} (it changed during the run; the output was "
                                f"kept in {str(keep / out.name)!r})") from None
    if out.exists() or out.is_symlink():
        trash = pathlib.Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old-"))
        try:
            os.replace(out, trash / "old")
            try:
                os.replace(stage, out)
            except BaseException:
                os.replace(trash / "old", out)  # the old output stays where it was
                raise
        finally:
            shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(stage, out)


@contextlib.contextmanager
def staged_dir(out: str | os.PathLike, overwrite: bool = False, kind: str = "run"):
    """Yields a new staging directory that replaces `out` only if the block completes.

    The location is checked (`check_output_dir`) and the staging directory created before the
    block runs, so a bad or unwritable `out` fails at once with a `ConfigError`. On success
    the staging directory gets the `kind` marker and is renamed onto `out`. On any exception
    (KeyboardInterrupt included) it is removed, with any parent directories it created, and
    `out` is left exactly as it was.
    """
    text = os.fspath(out)
    out = check_output_dir(out, overwrite, kind)
    created: list[pathlib.Path] = []
    stage = None
    tokens: list[int] = []
    try:
        with _interrupts_deferred(), interrupts.write_lock:
            try:
                created = _make_parents(out.parent)
                tokens.append(interrupts.remove_on_interrupt(*created, tree=False))
                stage = pathlib.Path(tempfile.mkdtemp(dir=out.parent,
                                                      prefix=f".{out.name}.staging-"))
                tokens.append(interrupts.remove_on_interrupt(stage, tree=True))
                os.chmod(stage, dir_mode())
            except OSError as e:
                raise _cannot_write(text, e, _nearest_existing(out.parent)) from None
        yield stage
        write_marker(stage, kind)
        with _interrupts_deferred(), interrupts.write_lock:
            _commit(stage, out, overwrite, kind)
            for token in tokens:  # `out` is complete: an interrupt from now on keeps it
                interrupts.forget(token)
    except BaseException:
        with interrupts.write_lock:
            if stage is not None:
                shutil.rmtree(stage, ignore_errors=True)
            _remove_dirs(created)
            for token in tokens:
                interrupts.forget(token)
        raise


def open_dir(out: str | os.PathLike, kind: str) -> tuple[pathlib.Path, bool]:
    """A `kind` directory written in place (a resumable sweep): returns ``(path, resumed)``.

    A new path or an empty directory is created and marked; an existing `kind` directory this
    program wrote is resumed (``resumed=True``). Anything else raises `OutputExistsError`,
    an unwritable location `ConfigError`; nothing is touched.
    """
    text = os.fspath(out)
    path = check_output_dir(out, overwrite=True, kind=kind)
    resumed = path.is_dir() and not _is_empty_dir(path)
    created: list[pathlib.Path] = []
    with interrupts.write_lock:
        try:
            created = _make_parents(path)
            write_marker(path, kind)  # (re)written: also proves the directory is writable
        except OSError as e:
            _remove_dirs(created)
            raise _cannot_write(text, e, _nearest_existing(path.parent)) from None
    return path, resumed
