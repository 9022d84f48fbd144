"""Replicas of `coexist serve` on loopback sharing one store, and a round-robin client over them.

The client does what a load balancer does for the tests: each call goes to the next replica, and
a call that cannot reach one (refused, reset, closed before an answer) goes to the next, so a
replica that dies or drains costs no request. Calls that a replica answered are never retried.
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from service import process
from service.process import free_port

REPO = Path(__file__).resolve().parents[2]


@dataclass
class Replica:
    """One `coexist serve` process."""

    index: int
    database_url: str
    artifact_root: str
    log_path: Path
    extra_env: dict[str, str] = field(default_factory=dict)
    rest_port: int = 0
    grpc_port: int = 0
    proc: subprocess.Popen[bytes] | None = None

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.rest_port}"

    def start(self) -> None:
        """Start the process on fresh ports (returns at once; see :meth:`wait_ready`)."""
        self.rest_port, self.grpc_port = free_port(), free_port()
        env = {**os.environ, "COEXIST_DATABASE_URL": self.database_url,
               "COEXIST_ARTIFACT_ROOT": self.artifact_root, "COEXIST_RELOAD_INTERVAL_S": "0.25",
               "PYTHONPATH": str(REPO), **self.extra_env}
        log = self.log_path.open("ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--rest-port", str(self.rest_port),
             "--grpc-port", str(self.grpc_port), "--grace", "10", "--log-level", "warning"],
            env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        log.close()

    def wait_ready(self, timeout_s: float = 90.0) -> None:
        """Until /readyz answers 200; fails with the log if the process dies or takes too long."""
        assert self.proc is not None
        try:
            process.wait_ready(self.base, self.proc, timeout=timeout_s)
        except RuntimeError as exc:
            raise AssertionError(f"replica {self.index}: {exc}:\n{self.log()}") from None

    def signal(self, sig: signal.Signals) -> None:
        assert self.proc is not None
        self.proc.send_signal(sig)

    def stop(self) -> None:
        """Kill the process if it still runs, and reap it."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
        if self.proc is not None:
            self.proc.wait(timeout=30)

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-4000:]
        except OSError:
            return ""


class RoundRobin:
    """Sends each call to the next replica; on a connection failure, to the one after."""

    RETRYABLE = (httpx.ConnectError, httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError,
                 httpx.ConnectTimeout)

    def __init__(self, bases: list[str]) -> None:
        self.bases = list(bases)
        self._next = itertools.count()
        self._lock = threading.Lock()
        self.failovers = 0

    def set_bases(self, bases: list[str]) -> None:
        with self._lock:
            self.bases = list(bases)

    def request(self, client: httpx.Client, method: str, path: str, **kwargs: Any
                ) -> tuple[httpx.Response, str]:
        """(the response, the base URL of the replica that gave it)."""
        with self._lock:
            bases = list(self.bases)
        start = next(self._next)
        last: Exception | None = None
        for k in range(len(bases)):
            base = bases[(start + k) % len(bases)]
            try:
                return client.request(method, base + path, **kwargs), base
            except self.RETRYABLE as exc:
                last = exc
                with self._lock:
                    self.failovers += 1
        assert last is not None
        raise last
