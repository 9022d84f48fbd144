"""Start `coexist serve` as a child process and wait until it is ready — for the demo, the tests
and the benchmarks, which all run the real server on loopback."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]


def free_port(preferred: int | None = None) -> int:
    """``preferred`` if it is free on loopback, else a free ephemeral port."""
    for candidate in ([preferred] if preferred else []) + [0]:
        with socket.socket() as sock:
            try:
                sock.bind(("127.0.0.1", candidate))
            except OSError:
                continue
            return int(sock.getsockname()[1])
    raise OSError("no free port on 127.0.0.1")


def spawn_serve(rest_port: int, grpc_port: int = 0, *, env: Mapping[str, str] | None = None,
                extra: Sequence[str] = (), **popen: Any) -> subprocess.Popen[bytes]:
    """`python -m service.cli serve` with this checkout importable; not yet waited for."""
    child_env = {**os.environ, **(env or {}), "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "service.cli", "serve", "--rest-port", str(rest_port),
           "--grpc-port", str(grpc_port), "--log-level", "warning", *extra]
    return subprocess.Popen(cmd, env=child_env, cwd=REPO, **popen)


def wait_ready(base_url: str, proc: subprocess.Popen[Any] | None = None, timeout: float = 60.0,
               path: str = "/readyz") -> None:
    """Until ``base_url + path`` answers 200; RuntimeError if the process exits or time runs out."""
    deadline = time.monotonic() + timeout
    while True:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the server exited with status {proc.returncode} before it was ready")
        try:
            if httpx.get(f"{base_url}{path}", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError(f"{base_url} was not ready within {timeout:.0f} s")
        time.sleep(0.1)


def stop(proc: subprocess.Popen[Any], timeout: float = 30.0) -> int:
    """SIGTERM (the server drains), then SIGKILL if it does not exit in time; the exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    return int(proc.returncode)
