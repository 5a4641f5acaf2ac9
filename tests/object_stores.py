"""Local object-storage servers for the tests: Google's storage API (gcp-storage-emulator)
and S3 (moto's server mode), each a subprocess on 127.0.0.1 with a bounded lifetime.

A server exits on its own after `lifetime_s`, or within a second of the process that
started it ending (a killed pytest leaves no server behind); `Server.stop` ends it at once.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import socket
import subprocess
import sys
import time

# The server process: a watchdog thread (lifetime, parent gone), then the server itself.
_SERVER = r"""
import os, sys, threading, time
kind, port, lifetime, parent = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
def watchdog():
    end = time.monotonic() + lifetime
    while time.monotonic() < end and os.getppid() == parent:
        time.sleep(0.5)
    os._exit(3)
threading.Thread(target=watchdog, daemon=True).start()
if kind == "gcs":
    import socketserver
    from gcp_storage_emulator.server import create_server
    # The emulator serves one request at a time from a listen queue of socketserver's
    # default 5: gcsfs's parallel requests (a loader reading while a run uploads) would
    # be refused or reset beyond it.
    socketserver.TCPServer.request_queue_size = 128
    import gcp_storage_emulator.server as gse
    # The emulator parses an upload's multipart body with the email package, which takes
    # a line break before the closing boundary to be the content's: an object whose last
    # byte is "\r" (gcsfs ends the content with "\n--boundary--") loses it. The content is
    # cut from the raw body instead, less the one line break the delimiter begins with.
    read_raw, read_data = gse._read_raw_data, gse._read_data
    def keep_raw(handler):
        handler.raw_body = read_raw(handler)
        return handler.raw_body
    def exact_content(handler, query):
        data = read_data(handler, query)
        ctype = handler.headers.get("Content-Type") or ""
        if isinstance(data, dict) and "content" in data and ctype.startswith("multipart/related") \
                and not handler.headers.get("Content-Encoding"):
            boundary = ctype.split("boundary=", 1)[1].strip('"')
            body, mark = handler.raw_body, b"--" + boundary.encode()
            first = body.index(mark)
            eol = b"\r\n" if body[first + len(mark):].startswith(b"\r\n") else b"\n"
            second = body.index(eol + mark, first + len(mark))
            start = body.index(eol + eol, second + len(eol) + len(mark)) + 2 * len(eol)
            data["content"] = body[start:body.rindex(eol + mark + b"--")]
        return data
    gse._read_raw_data, gse._read_data = keep_raw, exact_content
    create_server("127.0.0.1", port, in_memory=True).run()
else:
    from moto.server import main
    main(["-H", "127.0.0.1", "-p", str(port)])
"""

MODULES = {"gcs": "gcp_storage_emulator", "s3": "moto.server"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclasses.dataclass
class Server:
    kind: str  # "gcs" or "s3"
    port: int
    process: subprocess.Popen

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def scheme(self) -> str:
        return "gs" if self.kind == "gcs" else "s3"

    def environ(self) -> dict[str, str]:
        """The variables that point the storage layer (and gcsfs / s3fs) at it."""
        if self.kind == "gcs":
            return {"STORAGE_EMULATOR_HOST": self.url}
        return {
            "AWS_ENDPOINT_URL_S3": self.url,
            "AWS_ACCESS_KEY_ID": "testing",
            "AWS_SECRET_ACCESS_KEY": "testing",
            "AWS_DEFAULT_REGION": "us-east-1",
        }

    def wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"{self.kind} server exited ({self.process.returncode})")
            with contextlib.suppress(OSError):
                socket.create_connection(("127.0.0.1", self.port), 0.2).close()
                return
            time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"{self.kind} server not listening on {self.url} in {timeout_s} s")

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)


def start(kind: str, lifetime_s: float = 3600.0) -> Server:
    """A `kind` server ("gcs" or "s3") starting on a free loopback port (not waited for:
    `Server.wait_ready`)."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-c", _SERVER, kind, str(port), str(lifetime_s), str(os.getpid())],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        stdin=subprocess.DEVNULL,
    )
    return Server(kind, port, proc)


class DelayProxy:
    """An HTTP proxy on 127.0.0.1 in front of `upstream` (a server's url) that holds every
    request `delay_s` before forwarding it: a remote store's per-request latency, on
    loopback (benchmarks/loader.py). Each request is forwarded whole and answered with a
    Content-Length; `stop()` shuts it down."""

    def __init__(self, upstream: str, delay_s: float):
        import http.client
        import http.server
        import threading
        import urllib.parse

        up = urllib.parse.urlsplit(upstream)
        delay = float(delay_s)
        proxy = self
        self.requests: list[str] = []  # "METHOD path" of every request forwarded

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def _forward(self):
                n = int(self.headers.get("Content-Length") or 0)
                body = self.rfile.read(n) if n else None
                proxy.requests.append(f"{self.command} {self.path}")
                time.sleep(delay)
                conn = http.client.HTTPConnection(up.hostname, up.port, timeout=60)
                try:
                    headers = {k: v for k, v in self.headers.items() if k.lower() != "host"}
                    headers["Host"] = up.netloc
                    conn.request(self.command, self.path, body=body, headers=headers)
                    resp = conn.getresponse()
                    data = resp.read()
                finally:
                    conn.close()
                self.send_response(resp.status, resp.reason)
                for k, v in resp.getheaders():
                    if k.lower() not in ("transfer-encoding", "content-length", "connection"):
                        self.send_header(k, v)
                self.send_header("Content-Length", str(len(data)))
                try:
                    self.end_headers()
                    if self.command != "HEAD":
                        self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # a client that went away (a grain worker shut down)

            do_GET = do_HEAD = do_PUT = do_POST = do_DELETE = do_PATCH = _forward

            def log_message(self, *args):
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", free_port()), Handler)
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}"

    def stop(self) -> None:
        self.server.shutdown()
        self.server.server_close()
