"""Fault injectors on loopback, for the outage tests (tests/service/test_auth_outage.py,
tests/service/test_serve.py) and the fault benchmark (benchmarks/bench_faults.py); test support,
not part of the product.

- :class:`TcpProxy` forwards to a server (PostgreSQL) and can cut or hang what it forwards.
- :func:`slow_client` sends a request's headers, then its body one byte every half second."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
import time


class TcpProxy:
    """Forwards 127.0.0.1:<port> to ``target``; ``cut()`` drops every connection and refuses new
    ones (the database gone), ``restore()`` accepts again. Stops by itself on ``close()``."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.listener.settimeout(0.1)
        self._open = threading.Event()
        self._open.set()
        self._closed = threading.Event()
        self._hung = threading.Event()
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                client, _ = self.listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if not self._open.is_set():
                client.close()  # refused: the server is down
                continue
            upstream = socket.create_connection(self.target, timeout=5)
            upstream.settimeout(None)  # idle pooled connections stay open, as without the proxy
            client.settimeout(None)
            with self._lock:
                self._conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    def _pipe(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                while self._hung.is_set() and not self._closed.is_set():
                    time.sleep(0.01)  # holds the bytes: the database seems to hang
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.close()

    def cut(self) -> None:
        self._open.clear()
        with self._lock:
            conns, self._conns = self._conns, []
        for s in conns:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def restore(self) -> None:
        self._open.set()
        self._hung.clear()

    def hang(self) -> None:
        """Keep every connection open but forward nothing (a database that stops answering)."""
        self._hung.set()

    def close(self) -> None:
        self._closed.set()
        self.cut()
        self.listener.close()


async def slow_client(port: int, path: str, body_bytes: int, give_up_s: float) -> tuple[int | str, float]:
    """``POST path`` announcing ``body_bytes``, then one byte every 0.5 s until an answer (or
    ``give_up_s``): (the answer's status, or 'held' / 'reset' / 'closed'; seconds until then)."""
    start = time.monotonic()
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
    except OSError as exc:
        return f"connect: {exc.errno}", time.monotonic() - start
    writer.write(f"POST {path} HTTP/1.1\r\nhost: 127.0.0.1\r\ncontent-type: application/json\r\n"
                 f"content-length: {body_bytes}\r\n\r\n".encode())
    status: int | str = "held"
    try:
        while time.monotonic() - start < give_up_s:
            with contextlib.suppress(TimeoutError):
                line = await asyncio.wait_for(reader.readline(), 0.5)
                status = int(line.split()[1]) if line.startswith(b"HTTP/") else "closed"
                break
            writer.write(b" ")
            await writer.drain()
    except (ConnectionError, IndexError, ValueError):
        status = "reset"
    finally:
        writer.close()
    return status, time.monotonic() - start
