"""Ctrl-C and SIGTERM in the command line: stop at once, remove what the run made, exit 130/143.

Why not Python's KeyboardInterrupt: it is raised in whatever Python code the main thread runs
next, and that may be JAX's garbage-collection callback (``_xla_gc_callback``: the exception
is printed as "Exception ignored" and dropped, and the run goes on to exit 0), an import that
guards its optional engines with ``except BaseException`` (dropped without a word), or an
extension's initialisation (jaxlib's: turned into an ImportError). It cannot arrive at all
while the main thread waits in XLA, and while it unwinds, XLA's and Embree's threads keep
running into the interpreter's teardown, which crashed (SIGSEGV) twice in 23 tries.

So, once `install` has run (in the main thread), a signal never raises anything. Python's C
handler writes its number to a pipe the moment it arrives (`signal.set_wakeup_fd`), whatever
the main thread is doing, and a watcher thread reading that pipe ends the run: it takes
`write_lock` (held by every file or directory change of `io`, so nothing is half-made and
nothing new appears afterwards), removes every path registered with `remove_on_interrupt`
(the staging directories and the parent directories they created), writes one line on stderr
and ends the process with ``os._exit(130)`` (SIGTERM: 143): no unwinding, no atexit, no
interpreter teardown while XLA's threads run.

`install_for_cli` is called by ``skylight_jax/__init__.py`` before it imports JAX, so that a
signal during the imports is handled too; it does nothing unless this process is the
``skylight-jax`` command (the console script or ``python -m skylight_jax.cli``). The CLI's
`main` installs it as well (for the experiment scripts and in-process calls) and removes what
it installed when it returns. Standard library only: it must be importable before anything
heavy.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import pathlib
import shutil
import signal
import sys
import threading

PROG = "skylight-jax"
EXIT_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}
LOCK_WAIT_S = 10.0  # a file being written when the signal came (a model .npz) may finish
FLUSH_WAIT_S = 1.0  # stdout may be a pipe nobody reads: do not wait for it forever

# Held by every change of the file system that `io` makes (reentrant: write_atomic holds it
# around atomic_path). The watcher takes it and never gives it back.
write_lock = threading.RLock()
# When True, a progress bar may own stderr's last line: the interrupt line starts a new one.
progress_line = False

_paths: dict[int, tuple[tuple[pathlib.Path, ...], bool]] = {}
_tokens = itertools.count()
_installed: dict | None = None


def remove_on_interrupt(*paths: str | os.PathLike, tree: bool) -> int:
    """Registers `paths` to be removed if the process is interrupted; returns a token for
    `forget`. tree: remove each path with everything in it (a staging directory), else only
    if it is empty (a parent directory the run created). Later registrations are removed
    first, and `paths` in the order given (give parents deepest first)."""
    token = next(_tokens)
    _paths[token] = (tuple(pathlib.Path(p) for p in paths), tree)
    return token


def forget(token: int | None) -> None:
    """The paths of `token` are no longer removed on an interrupt (committed, or gone)."""
    if token is not None:
        _paths.pop(token, None)


def _remove_registered() -> None:
    for token in sorted(_paths, reverse=True):
        paths, tree = _paths[token]
        for p in paths:
            if tree:
                shutil.rmtree(p, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):
                    p.rmdir()


def _flush_std_streams() -> None:
    def flush():
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()

    t = threading.Thread(target=flush, daemon=True)
    t.start()
    t.join(FLUSH_WAIT_S)


def _stop(signum: int) -> None:
    """The end of an interrupted process (the watcher thread): clean up, one line, exit."""
    write_lock.acquire(timeout=LOCK_WAIT_S)  # never released: no file is written after this
    _remove_registered()
    _flush_std_streams()
    name = signal.Signals(signum).name
    line = f"{PROG}: interrupted ({name}); no partial output was left\n"
    with contextlib.suppress(OSError):
        os.write(2, (("\n" if progress_line else "") + line).encode())
    os._exit(EXIT_STATUS[signum])


def _watch(read_fd: int) -> None:
    try:
        while True:
            try:
                data = os.read(read_fd, 64)
            except InterruptedError:
                continue
            if not data:  # uninstalled: the write end was closed
                return
            for signum in data:
                if signum in EXIT_STATUS:
                    _stop(signum)
    finally:
        with contextlib.suppress(OSError):
            os.close(read_fd)


def _note(signum, frame) -> None:
    """The Python-level handler: raises nothing (the watcher ends the process). It must be a
    Python callable: only then does Python's C handler run and write to the wakeup pipe."""


def installed() -> bool:
    return _installed is not None


def install() -> bool:
    """Makes SIGINT and SIGTERM end the process as described above. Returns True if this call
    installed it, False if it was installed already or this is not the main thread (where
    Python cannot set signal handlers)."""
    global _installed
    if _installed is not None or threading.current_thread() is not threading.main_thread():
        return False
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)  # set_wakeup_fd requires it: the C handler never blocks
    watcher = threading.Thread(target=_watch, args=(read_fd,), daemon=True,
                               name="skylight-jax-interrupts")
    watcher.start()
    old_fd = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    old = {s: signal.signal(s, _note) for s in EXIT_STATUS}
    _installed = {"write_fd": write_fd, "old_fd": old_fd, "old": old, "watcher": watcher}
    return True


def uninstall() -> None:
    """Restores the handlers and the wakeup fd that `install` replaced; stops the watcher."""
    global _installed
    if _installed is None:
        return
    state, _installed = _installed, None
    for s, h in state["old"].items():
        signal.signal(s, signal.SIG_DFL if h is None else h)
    signal.set_wakeup_fd(state["old_fd"])
    os.close(state["write_fd"])
    state["watcher"].join()


def _is_cli_process() -> bool:
    if sys.argv and os.path.basename(sys.argv[0]) == PROG:  # the console script
        return True
    argv = list(getattr(sys, "orig_argv", ()))
    return any(a == "-mskylight_jax.cli" or (a == "-m" and argv[i + 1:i + 2] == [
        "skylight_jax.cli"]) for i, a in enumerate(argv))


def install_for_cli() -> bool:
    """`install`, when this process is the ``skylight-jax`` command; a no-op otherwise (a
    library never takes over a program's signals)."""
    return install() if _is_cli_process() else False


# Imported first by skylight_jax/__init__.py, so this runs before JAX is imported.
install_for_cli()
