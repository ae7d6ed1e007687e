"""Launching the processes of a local jax.distributed test (tests/test_parallel.py,
tests/test_trade.py)."""

import os
import socket
import subprocess
import sys


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_workers(script, args_of, n: int = 2, timeout: float = 300) -> None:
    """Runs ``python script port pid *args_of(pid)`` for pid in range(n) with one CPU device
    each (XLA_FLAGS dropped); asserts that every process exits 0 (the logs' tail if not)."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    procs = [subprocess.Popen([sys.executable, str(script), str(port), str(pid),
                               *map(str, args_of(pid))], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT) for pid in range(n)]
    logs = []
    for p in procs:
        try:
            logs.append(p.communicate(timeout=timeout)[0].decode(errors="replace"))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            tails = [f"process {i} (exit {q.wait()}):\n" + q.communicate()[0].decode(
                errors="replace")[-2000:] for i, q in enumerate(procs)]
            raise AssertionError(f"a worker ran past {timeout} s (a process that failed "
                                 "leaves the others waiting at a barrier):\n"
                                 + "\n".join(tails)) from None
    assert all(p.returncode == 0 for p in procs), "\n".join(logs)[-3000:]
