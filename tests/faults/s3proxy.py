"""A fault-injecting HTTP proxy on 127.0.0.1 in front of the test's real S3 server (moto's server mode).

Commands under test are pointed at the proxy (``AWS_ENDPOINT_URL``); it forwards every request to the
server as received and passes the reply back, unless a rule says otherwise for that request:

- ``lose``: forward the request (the server acts on it), then close the client's connection without a
  reply, as a dropped connection after a successful write does;
- ``trickle``: pass the reply back at a few bytes a second.

Rules match the method, a part of the path and the presence of a header, and may be limited to their
first N matches. Every connection and every trickle is bounded in time, and :meth:`FaultProxy.stop`
ends the proxy and its threads (the test that starts it stops it).
"""

from __future__ import annotations

import socket
import socketserver
import threading
import time
import urllib.parse
from dataclasses import dataclass, field

MAX_TRICKLE_S = 600.0
"""Longest a trickled reply is drawn out (the proxy stops by itself)."""


@dataclass
class Rule:
    """What to do with matching requests."""

    action: str
    """``lose`` or ``trickle``."""
    method: str | None = None
    """HTTP method to match (None: any)."""
    path_part: str = ""
    """A substring of the request path to match."""
    header: str | None = None
    """A request header that must be present (lower case), e.g. ``if-none-match``."""
    times: int | None = None
    """Match only the first N requests (None: all)."""
    bytes_per_s: float = 40.0
    """Rate of a trickle."""
    matched: int = field(default=0)

    def applies(self, method: str, path: str, headers: dict[str, str]) -> bool:
        if self.method is not None and method != self.method:
            return False
        if self.path_part not in urllib.parse.unquote(path):
            return False
        if self.header is not None and self.header not in headers:
            return False
        if self.times is not None and self.matched >= self.times:
            return False
        self.matched += 1
        return True


class FaultProxy:
    """The proxy. ``with FaultProxy(upstream) as proxy:`` starts it; ``proxy.url`` is its endpoint."""

    def __init__(self, upstream: str) -> None:
        parts = urllib.parse.urlparse(upstream)
        self.upstream = (parts.hostname, parts.port)
        self.rules: list[Rule] = []
        self.log: list[tuple[str, str, str]] = []
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        proxy = self

        class Handler(socketserver.BaseRequestHandler):
            def handle(self) -> None:
                proxy._serve(self.request)

        class Server(socketserver.ThreadingTCPServer):
            daemon_threads = True
            allow_reuse_address = True

        self.server = Server(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self) -> FaultProxy:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        """Stop serving and end every trickle."""
        self._stopped.set()
        self.server.shutdown()
        self.server.server_close()

    def add(self, rule: Rule) -> Rule:
        with self._lock:
            self.rules.append(rule)
        return rule

    def clear(self) -> None:
        with self._lock:
            self.rules.clear()

    def _action(self, method: str, path: str, headers: dict[str, str]) -> Rule | None:
        with self._lock:
            for rule in self.rules:
                if rule.applies(method, path, headers):
                    return rule
        return None

    def _serve(self, client: socket.socket) -> None:
        client.settimeout(120)
        reader = client.makefile("rb")
        try:
            while not self._stopped.is_set():
                request = _read_message(reader, request=True)
                if request is None:
                    return
                head, body, method, path, headers = request
                rule = self._action(method, path, headers)
                reply = self._forward(head + body, method)
                self.log.append((method, path, rule.action if rule else "pass"))
                if rule is not None and rule.action == "lose":
                    return                                  # the server acted; the client hears nothing
                if rule is not None and rule.action == "trickle":
                    self._trickle(client, reply, rule.bytes_per_s)
                else:
                    client.sendall(reply)
        except OSError:
            return
        finally:
            reader.close()
            client.close()

    def _forward(self, raw: bytes, method: str) -> bytes:
        with socket.create_connection(self.upstream, timeout=60) as up:
            up.sendall(raw)
            reader = up.makefile("rb")
            while True:                  # an interim "100 Continue" is not the reply (the body is sent)
                reply = _read_message(reader, request=False, head_only=method == "HEAD")
                if reply is None or not reply[0].split(b" ", 2)[1].startswith(b"1"):
                    break
            reader.close()
        if reply is None:
            raise OSError("upstream closed")
        return reply[0] + reply[1]

    def _trickle(self, client: socket.socket, data: bytes, rate: float) -> None:
        step = max(1, int(rate / 10))
        started = time.monotonic()
        for at in range(0, len(data), step):
            if self._stopped.is_set() or time.monotonic() - started > MAX_TRICKLE_S:
                return
            client.sendall(data[at:at + step])
            time.sleep(step / rate)


def _read_message(reader, request: bool, head_only: bool = False):
    """One HTTP/1.1 message: (head bytes, body bytes, method, path, lower-case headers), None at EOF."""
    head = b""
    while not head.endswith(b"\r\n\r\n"):
        line = reader.readline()
        if not line:
            return None
        head += line
        if head == b"\r\n":       # a stray line break between messages
            head = b""
    lines = head.decode("latin-1").split("\r\n")
    first = lines[0].split(" ")
    headers = {}
    for line in lines[1:]:
        if ":" in line:
            k, v = line.split(":", 1)
            headers[k.strip().lower()] = v.strip()
    method, path = (first[0], first[1]) if request else ("", "")
    body = b""
    status = int(first[1]) if not request and len(first) > 1 and first[1].isdigit() else 0
    if head_only or status in (204, 304) or 100 <= status < 200:
        return head, body, method, path, headers
    if headers.get("transfer-encoding", "").lower() == "chunked":
        while True:
            size_line = reader.readline()
            body += size_line
            size = int(size_line.split(b";")[0].strip() or b"0", 16)
            if size == 0:
                while True:                 # trailers, then the blank line
                    trailer = reader.readline()
                    body += trailer
                    if trailer in (b"\r\n", b""):
                        break
                break
            body += reader.read(size + 2)
    elif "content-length" in headers:
        body = reader.read(int(headers["content-length"]))
    elif not request:
        body = reader.read()                # until the server closes
    return head, body, method, path, headers
