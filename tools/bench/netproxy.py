"""A network model for benchmarks and tests: an HTTP proxy on loopback in front of an S3
endpoint (the moto server) that adds a delay to each response's first byte and caps each
connection's bandwidth, and records requests, bytes and concurrency.

    python tools/bench/netproxy.py --upstream 127.0.0.1:5000 [--latency-ms 30] [--mbps 50] [--port 0]

or in-process: ``with NetProxy("127.0.0.1:5000", latency=0.03, bandwidth=50e6) as p:``,
then point ``AWS_ENDPOINT_URL`` at ``p.url``; ``p.stats()`` / ``p.reset()``.

Keep-alive. moto's server closes the connection after every response; real S3 keeps it
open. The proxy parses HTTP/1.1 and keeps the client's connection open across requests
(each request opens a fresh connection upstream, on loopback, outside the modelled
network), so a client that reuses connections is seen doing so (``connections`` against
``requests``). ``stall=True`` accepts requests and never answers (a stalled server).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import threading
import time

CHUNK = 1 << 16


class Stats:
    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.requests, self.connections, self.bytes_down, self.bytes_up = 0, 0, 0, 0
        # active is a gauge: a request answered before the reset may still be finishing
        # (its decrement would follow a zeroed count and leave it below zero)
        self.active = getattr(self, "active", 0)
        self.max_active = self.active
        self.methods: dict[str, int] = {}
        self.paths: dict[str, int] = {}  # bytes sent per object path (query stripped)

    def as_dict(self) -> dict:
        return {"requests": self.requests, "connections": self.connections, "bytes_down": self.bytes_down,
                "bytes_up": self.bytes_up, "max_concurrency": self.max_active, "methods": dict(self.methods),
                "paths": dict(self.paths)}


async def _read_head(r: asyncio.StreamReader) -> tuple[bytes, dict[str, str]] | None:
    try:
        head = await r.readuntil(b"\r\n\r\n")
    except (asyncio.IncompleteReadError, ConnectionError):
        return None
    lines = head.decode("latin-1").split("\r\n")
    headers = {}
    for ln in lines[1:]:
        if ":" in ln:
            k, v = ln.split(":", 1)
            headers[k.strip().lower()] = v.strip()
    return head, headers


async def _body(r: asyncio.StreamReader, headers: dict[str, str], until_eof: bool):
    """The message body's raw bytes, piece by piece (Content-Length, chunked, or to EOF)."""
    if "content-length" in headers:
        n = int(headers["content-length"])
        while n:
            b = await r.read(min(n, CHUNK))
            if not b:
                raise ConnectionError("upstream closed mid-body")
            n -= len(b)
            yield b
    elif headers.get("transfer-encoding", "").lower() == "chunked":
        while True:
            size_line = await r.readuntil(b"\r\n")
            n = int(size_line.split(b";")[0], 16)
            data = await r.readexactly(n + 2)
            yield size_line + data
            if n == 0:
                break
    elif until_eof:
        while b := await r.read(CHUNK):
            yield b


def _rewrite(head: bytes, drop=("connection", "keep-alive"), add: dict[str, str] | None = None) -> bytes:
    lines = head.decode("latin-1").split("\r\n")[:-2]
    out = [lines[0]] + [ln for ln in lines[1:] if ln.split(":", 1)[0].strip().lower() not in drop]
    out += [f"{k}: {v}" for k, v in (add or {}).items()]
    return ("\r\n".join(out) + "\r\n\r\n").encode("latin-1")


class NetProxy:
    def __init__(self, upstream: str, latency: float = 0.030, bandwidth: float = 50e6, port: int = 0, stall: bool = False):
        host, _, p = upstream.replace("http://", "").rstrip("/").partition(":")
        self.upstream = (host, int(p or 80))
        self.latency, self.bandwidth, self.port, self.stall = latency, bandwidth, port, stall
        self.stats_ = Stats()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def stats(self) -> dict:
        with self._lock:
            return self.stats_.as_dict()

    def reset(self) -> None:
        with self._lock:
            self.stats_.reset()

    async def _send(self, w: asyncio.StreamWriter, data: bytes, clock: list[float]) -> None:
        """Write ``data`` at no more than the bandwidth (``clock``: when this connection may send next)."""
        for i in range(0, len(data), CHUNK):
            piece = data[i:i + CHUNK]
            if self.bandwidth:
                now = time.monotonic()
                clock[0] = max(clock[0], now) + len(piece) / self.bandwidth
                if clock[0] > now:
                    await asyncio.sleep(clock[0] - now)
            w.write(piece)
            await w.drain()
            with self._lock:
                self.stats_.bytes_down += len(piece)

    async def _client(self, cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        with self._lock:
            self.stats_.connections += 1
        clock = [0.0]
        try:
            while (got := await _read_head(cr)) is not None:
                head, headers = got
                t0 = time.monotonic()
                method, path = head.split(b" ", 2)[:2]
                with self._lock:
                    s = self.stats_
                    s.requests += 1
                    s.methods[method.decode()] = s.methods.get(method.decode(), 0) + 1
                    s.active += 1
                    s.max_active = max(s.max_active, s.active)
                try:
                    if self.stall:
                        await asyncio.Event().wait()
                    keep = headers.get("connection", "").lower() != "close"
                    if headers.get("expect", "").lower() == "100-continue":  # botocore's uploads ask for it
                        cw.write(b"HTTP/1.1 100 Continue\r\n\r\n")
                        await cw.drain()
                    ur, uw = await asyncio.open_connection(*self.upstream)
                    uw.write(_rewrite(head, drop=("connection", "keep-alive", "expect"), add={"Connection": "close"}))
                    async for b in _body(cr, headers, until_eof=False):
                        with self._lock:
                            self.stats_.bytes_up += len(b)
                        uw.write(b)
                    await uw.drain()
                    rgot = await _read_head(ur)
                    if rgot is None:
                        raise ConnectionError("upstream closed without a response")
                    rhead, rheaders = rgot
                    status = int(rhead.split(b" ", 2)[1])
                    no_body = method == b"HEAD" or status in (204, 304) or 100 <= status < 200
                    chunks = [] if no_body else [b async for b in _body(ur, rheaders, until_eof=True)]
                    uw.close()
                    add = {"Connection": "keep-alive" if keep else "close"}
                    if not no_body and "content-length" not in rheaders and "transfer-encoding" not in rheaders:
                        add["Content-Length"] = str(sum(map(len, chunks)))
                    wait = self.latency - (time.monotonic() - t0)
                    if wait > 0:
                        await asyncio.sleep(wait)
                    cw.write(_rewrite(rhead, add=add))
                    body = b"".join(chunks)
                    await self._send(cw, body, clock)
                    with self._lock:
                        p = path.decode("latin-1").split("?", 1)[0]
                        self.stats_.paths[p] = self.stats_.paths.get(p, 0) + len(body)
                finally:
                    with self._lock:
                        self.stats_.active -= 1
                if not keep:
                    break
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        except asyncio.CancelledError:  # stop() with a client's keep-alive connection still open: not an error
            pass
        finally:
            cw.close()

    async def _serve(self, ready: threading.Event) -> None:
        server = await asyncio.start_server(self._client, "127.0.0.1", self.port)
        self.port = server.sockets[0].getsockname()[1]
        self._done = asyncio.Event()
        ready.set()
        await self._done.wait()
        server.close()
        tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    def start(self) -> NetProxy:
        ready = threading.Event()
        self._loop = asyncio.new_event_loop()

        def run():
            asyncio.set_event_loop(self._loop)
            self._loop.run_until_complete(self._serve(ready))

        self._thread = threading.Thread(target=run, daemon=True, name="netproxy")
        self._thread.start()
        ready.wait(10)
        return self

    def stop(self) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._done.set)
            self._thread.join(10)
            self._loop = None

    def __enter__(self) -> NetProxy:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--upstream", required=True, help="host:port of the S3 endpoint (e.g. the moto server)")
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--latency-ms", type=float, default=30.0, help="delay to each response's first byte")
    ap.add_argument("--mbps", type=float, default=50.0, help="bandwidth cap per connection, MB/s (0: none)")
    args = ap.parse_args()
    p = NetProxy(args.upstream, args.latency_ms / 1000, args.mbps * 1e6, args.port).start()
    print(f"proxy on {p.url} -> {args.upstream} ({args.latency_ms:g} ms, {args.mbps:g} MB/s per connection); Ctrl-C prints stats", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        stats = p.stats()
        stats.pop("paths")
        print(json.dumps(stats))


if __name__ == "__main__":
    main()
