"""`coexist serve --workers N`: a supervisor over N worker processes on the same ports.

:func:`supervise` binds the REST and gRPC ports once (SO_REUSEPORT,
:func:`service.serve.reuse_port_socket`; port 0 picks one), forks N workers, each running
:func:`service.serve.serve` over a store of its own, forwards SIGTERM/SIGINT to every worker,
restarts one that dies unexpectedly (with a bounded backoff) and exits 0 once all have drained.
docs/service.md, "Workers", is the reference.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import select
import signal
import socket
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field, replace
from typing import Any

from policy_store.errors import StoreError
from policy_store.store import PolicyStore
from service.config import ServiceSettings
from service.serve import ServeOptions, reuse_port_socket, serve, serving_line

log = logging.getLogger("coexist.serve")

RESTART_FIRST_S = 0.5
"""A worker that died is restarted after this long, doubling for each death in a row ..."""
RESTART_MOST_S = 30.0
"""... up to this long."""
STABLE_S = 60.0
"""A worker that served this long before it died starts its backoff over."""


def supervise(settings: ServiceSettings, options: ServeOptions, database_url: str | None = None,
              artifact_root: str | None = None) -> int:
    """Serve with ``options.workers`` worker processes until SIGTERM/SIGINT; the exit status.

    The ports are bound here first (port 0 picks one), so every worker binds the same; OSError
    when they cannot be. Each worker is a fork of this process running :func:`serve` over a store
    of its own. 0 once every worker drained and exited 0.

    A fork rather than a new interpreter: one would import torch and the service again (about
    10 s a worker on this 2-core machine beside training, and as long for every restart), where a
    fork serves within a few seconds. This process runs no event loop, holds no store connection
    and has run no torch operation when it forks, as a fork needs.
    """
    held = [reuse_port_socket(options.rest_host, options.rest_port)]
    try:
        options = replace(options, rest_port=held[0].getsockname()[1])
        if options.grpc_port is not None:
            held.append(reuse_port_socket(options.grpc_host, options.grpc_port))
            options = replace(options, grpc_port=held[1].getsockname()[1])
        return _Supervisor(settings, options, database_url, artifact_root, held).run()
    finally:
        for sock in held:
            sock.close()


@dataclass
class _Worker:
    index: int
    pid: int = 0
    """0 while not running."""
    ready_fd: int = -1
    """The supervisor's end of the pipe the worker writes to once it serves."""
    started: float = 0.0
    ready: bool = False
    failures: int = 0
    restart_at: float | None = None
    fds: list[int] = field(default_factory=list)
    """The supervisor's ends of the worker's pipes: the ready one, and a lifeline that only the
    supervisor holds open: when it closes (the supervisor is gone), the worker drains."""


def _describe(code: int) -> str:
    return (f"exited with status {code}" if code >= 0
            else f"was killed by {signal.Signals(-code).name}")


class _Supervisor:
    def __init__(self, settings: ServiceSettings, options: ServeOptions, database_url: str | None,
                 artifact_root: str | None, held: list[socket.socket]) -> None:
        self.settings, self.options = settings, options
        self.database_url, self.artifact_root = database_url, artifact_root
        self.held = held
        self.workers = [_Worker(i) for i in range(1, options.workers + 1)]
        self.signals: list[int] = []
        self.stopping = False
        self.result = 0

    def run(self) -> int:
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            for worker in self.workers:
                self._spawn(worker)
            return self._loop()
        finally:
            for worker in self.workers:  # only after an error of the supervisor's own
                if worker.pid:
                    with contextlib.suppress(OSError):
                        os.kill(worker.pid, signal.SIGKILL)
                        os.waitpid(worker.pid, 0)
                    self._closed(worker)
            for sig, handler in previous.items():
                if handler is not None:  # None: not installed from Python, left as it is
                    signal.signal(sig, handler)

    def _on_signal(self, signum: int, _frame: Any) -> None:
        self.signals.append(signum)

    def _spawn(self, worker: _Worker) -> None:
        ready_r, ready_w = os.pipe()
        life_r, life_w = os.pipe()
        sys.stdout.flush()  # or the worker would write what is buffered here a second time
        sys.stderr.flush()
        # Until the worker has put its own handlers in place, a signal waits (not this process's).
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
        try:
            pid = os.fork()
            if pid == 0:  # the worker: never returns into the supervisor's stack
                os._exit(self._worker(worker.index, mask, ready_w, life_r, [ready_r, life_w]))
        except BaseException:
            for fd in (ready_r, ready_w, life_r, life_w):
                os.close(fd)
            raise
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        with contextlib.suppress(OSError):
            os.setpgid(pid, pid)  # as the worker does itself: whichever comes first
        os.close(ready_w)
        os.close(life_r)
        worker.pid, worker.ready, worker.started = pid, False, time.monotonic()
        worker.ready_fd, worker.fds = ready_r, [ready_r, life_w]
        log.info("worker %d started (pid %d)", worker.index, pid)

    def _worker(self, index: int, mask: Any, ready_fd: int, lifeline_fd: int, theirs: list[int]) -> int:
        code = 1
        try:
            # Its own process group: a terminal's Ctrl-C reaches the supervisor, which forwards it.
            os.setpgid(0, 0)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)  # serve() puts its own in place
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            for fd in theirs + [fd for w in self.workers for fd in w.fds]:
                os.close(fd)
            for sock in self.held:
                sock.close()
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            code = _run_worker(index, self.settings, self.options, self.database_url,
                               self.artifact_root, ready_fd, lifeline_fd)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        except BaseException:
            traceback.print_exc()
        finally:
            with contextlib.suppress(Exception):
                logging.shutdown()
                sys.stdout.flush()
                sys.stderr.flush()
        return code

    def _closed(self, worker: _Worker) -> None:
        for fd in worker.fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        worker.pid, worker.fds, worker.ready_fd = 0, [], -1

    def _stop(self, why: str) -> None:
        self.stopping = True
        running = [w for w in self.workers if w.pid]
        log.info("%s: draining %d workers", why, len(running))
        for worker in running:
            with contextlib.suppress(ProcessLookupError):
                os.kill(worker.pid, signal.SIGTERM)

    def _loop(self) -> int:
        announced = False
        deadline = float("inf")
        while True:
            now = time.monotonic()
            if self.signals and not self.stopping:
                self._stop(signal.Signals(self.signals[0]).name)
                o = self.options
                deadline = now + o.drain_delay_s + 2 * o.grace_s + 15  # drain (REST, then gRPC), engine stop
            for worker in self.workers:
                if worker.pid:
                    self._reap(worker, announced, now)
                elif not self.stopping and worker.restart_at is not None and now >= worker.restart_at:
                    worker.restart_at = None
                    self._spawn(worker)
            if self.stopping and not any(w.pid for w in self.workers):
                return self.result
            if self.stopping and now > deadline:
                for worker in self.workers:
                    if worker.pid:
                        log.error("worker %d (pid %d) did not drain in time: killed", worker.index,
                                  worker.pid)
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(worker.pid, signal.SIGKILL)
                self.result = 1
                deadline = float("inf")
            self._read_ready(0.1, announced)
            if not announced and not self.stopping and all(w.ready for w in self.workers):
                announced = True
                print(serving_line(self.options, self.options.grpc_port), flush=True)

    def _reap(self, worker: _Worker, announced: bool, now: float) -> None:
        pid, status = os.waitpid(worker.pid, os.WNOHANG)
        if pid == 0:
            return
        code = os.waitstatus_to_exitcode(status)
        self._closed(worker)
        if self.stopping:
            # Killed by the forwarded SIGTERM before it had its handler: it was not serving yet.
            if code not in (0, -signal.SIGTERM):
                log.warning("worker %d (pid %d) %s while draining", worker.index, pid, _describe(code))
                self.result = 1
        elif not announced:
            log.error("worker %d (pid %d) %s before it served: stopping", worker.index, pid,
                      _describe(code))
            self.result = code if code > 0 else 1
            self._stop("a worker failed to start")
        else:
            worker.failures = 1 if now - worker.started >= STABLE_S else worker.failures + 1
            delay = min(RESTART_MOST_S, RESTART_FIRST_S * 2 ** (worker.failures - 1))
            worker.restart_at = now + delay
            log.warning("worker %d (pid %d) %s; restarting it in %.1f s", worker.index, pid,
                        _describe(code), delay)

    def _read_ready(self, timeout: float, announced: bool) -> None:
        watched = {w.ready_fd: w for w in self.workers if w.ready_fd >= 0}
        readable, _, _ = select.select(list(watched), [], [], timeout)
        for fd in readable:
            worker = watched[fd]
            data = os.read(fd, 64)
            if data and not worker.ready:
                worker.ready = True
                if announced:
                    log.info("worker %d serves again (pid %d)", worker.index, worker.pid)
            if not data:  # it exited: reaped on the next turn
                os.close(fd)
                worker.fds.remove(fd)
                worker.ready_fd = -1


class _Tagged(logging.Formatter):
    """A worker's log lines: the supervisor's format, behind ``[worker N]``."""

    def __init__(self, inner: logging.Formatter | None, tag: str) -> None:
        super().__init__()
        self.inner, self.tag = inner or logging.Formatter(), tag

    def format(self, record: logging.LogRecord) -> str:
        return f"{self.tag} {self.inner.format(record)}"


def _follow_supervisor(lifeline_fd: int) -> None:
    """Until the supervisor is gone (its end of the pipe closes); then drain as on SIGTERM."""
    with contextlib.suppress(OSError):
        while os.read(lifeline_fd, 64):
            pass
    os.kill(os.getpid(), signal.SIGTERM)


def _run_worker(index: int, settings: ServiceSettings, options: ServeOptions, database_url: str | None,
                artifact_root: str | None, ready_fd: int, lifeline_fd: int) -> int:
    """One worker, in its process: a store of its own, then :func:`serve`; the exit status."""
    for handler in logging.getLogger().handlers:
        handler.setFormatter(_Tagged(handler.formatter, f"[worker {index}]"))
    threading.Thread(target=_follow_supervisor, args=(lifeline_fd,), name="coexist-lifeline",
                     daemon=True).start()
    try:
        store = PolicyStore.open(database_url, artifact_root)
    except StoreError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 1

    def ready() -> None:
        os.write(ready_fd, b"1")

    try:
        asyncio.run(serve(store, settings, replace(options, worker=index), ready=ready))
    except OSError as exc:
        print(f"error: cannot listen: {exc}", file=sys.stderr, flush=True)
        return 1
    finally:
        store.close()
    return 0
