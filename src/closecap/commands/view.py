"""``closecap view OUT``: serve a run's report on localhost.

The server binds ``127.0.0.1`` only and answers GET and HEAD under these rules
(``docs/security.md``):

- only regular files whose real path (symlinks resolved) lies inside ``OUT``
  are served; anything else, folders included, is 404 (no listings; ``/``
  redirects to ``/report.html``). ``..`` segments are dropped from the URL path
  before that check, as :class:`http.server.SimpleHTTPRequestHandler` does;
- the ``Host`` header must be ``127.0.0.1:PORT`` or ``localhost:PORT`` (the
  port it bound), so a web page that rebinds its own DNS name to 127.0.0.1 is
  refused (403; 400 without a Host);
- single byte ranges (``Range: bytes=a-b``, ``a-``, ``-n``) are answered with
  206 and ``Content-Range``, unsatisfiable ones with 416, so browsers can seek
  in the report's videos.
"""

from __future__ import annotations

import functools
import http.server
import os
import re
import stat
import threading
import urllib.parse
import webbrowser
from http import HTTPStatus
from pathlib import Path

from closecap.errors import InputError


def register(sub) -> None:
    p = sub.add_parser(
        "view",
        help="serve a run's report.html on localhost",
        description="Serve OUT/report.html (and its files) over HTTP on "
        "127.0.0.1 and open it in a browser; Ctrl-C stops.",
    )
    p.add_argument("out", type=Path, help="output folder of closecap run")
    p.add_argument("--port", type=int, default=8765, help="port (0 picks a free one)")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser")
    p.add_argument(
        "--once",
        action="store_true",
        help="serve until the report was fetched once, then stop (for scripts)",
    )
    p.set_defaults(func=main)


_RANGE = re.compile(r"bytes=(\d*)-(\d*)")


class _RangeFile:
    """At most ``length`` bytes of ``fh`` from its current position (for copyfile)."""

    def __init__(self, fh, length: int):
        self._fh = fh
        self._left = length

    def read(self, n: int = -1) -> bytes:
        if self._left <= 0:
            return b""
        n = self._left if n is None or n < 0 else min(n, self._left)
        data = self._fh.read(n)
        self._left -= len(data)
        return data

    def close(self) -> None:
        self._fh.close()


def parse_range(header: str | None, size: int) -> tuple[int, int] | None | str:
    """The inclusive byte span ``(first, last)`` a ``Range`` header asks of a file of
    ``size`` bytes; None to send the whole file (no header, a malformed one, or
    several ranges, which a server may ignore); ``"unsatisfiable"`` for 416."""
    if not header:
        return None
    m = _RANGE.fullmatch(header.strip())
    if m is None or not (m[1] or m[2]):
        return None
    if not m[1]:  # suffix: the last n bytes
        n = int(m[2])
        if n == 0 or size == 0:
            return "unsatisfiable"
        return max(0, size - n), size - 1
    first = int(m[1])
    last = int(m[2]) if m[2] else size - 1
    if m[2] and last < first:
        return None
    if first >= size:
        return "unsatisfiable"
    return first, min(last, size - 1)


class ReportHandler(http.server.SimpleHTTPRequestHandler):
    """Serves the report folder under the rules of the module docstring."""

    def log_message(self, *args) -> None:  # keep the terminal readable
        pass

    def list_directory(self, path):  # never list a folder
        self.send_error(HTTPStatus.NOT_FOUND, "File not found")
        return None

    def _host_ok(self) -> bool:
        host = (self.headers.get("Host") or "").strip().lower()
        if not host:
            self.send_error(HTTPStatus.BAD_REQUEST, "Host header required")
            return False
        port = self.server.server_address[1]
        allowed = {f"127.0.0.1:{port}", f"localhost:{port}"}
        if port == 80:
            allowed |= {"127.0.0.1", "localhost"}
        if host not in allowed:
            self.send_error(HTTPStatus.FORBIDDEN, f"Host must be 127.0.0.1:{port}")
            return False
        return True

    def _inside_file(self) -> str | None:
        """The real path of the requested regular file inside the folder, or None."""
        url_path = urllib.parse.urlsplit(self.path).path
        if url_path.endswith("/"):
            return None
        try:
            real = os.path.realpath(self.translate_path(self.path))
        except (OSError, ValueError):  # e.g. a NUL byte in the path
            return None
        root = os.path.realpath(self.directory)
        if os.path.commonpath([root, real]) != root or real == root:
            return None
        return real

    def send_head(self):
        if not self._host_ok():
            return None
        if urllib.parse.urlsplit(self.path).path == "/":
            self.send_response(HTTPStatus.FOUND)
            self.send_header("Location", "/report.html")
            self.send_header("Content-Length", "0")
            self.end_headers()
            return None
        path = self._inside_file()
        fh = None
        try:
            if path is not None:
                fh = open(path, "rb")
                fs = os.fstat(fh.fileno())
                if not stat.S_ISREG(fs.st_mode):
                    fh.close()
                    fh = None
        except OSError:
            fh = None
        if fh is None:
            self.send_error(HTTPStatus.NOT_FOUND, "File not found")
            return None
        size = fs.st_size
        span = parse_range(self.headers.get("Range"), size)
        if span == "unsatisfiable":
            fh.close()
            self.send_response(HTTPStatus.REQUESTED_RANGE_NOT_SATISFIABLE)
            self.send_header("Content-Range", f"bytes */{size}")
            self.send_header("Content-Length", "0")
            self.end_headers()
            return None
        if span is None:
            self.send_response(HTTPStatus.OK)
            first, length = 0, size
        else:
            first, last = span
            length = last - first + 1
            self.send_response(HTTPStatus.PARTIAL_CONTENT)
            self.send_header("Content-Range", f"bytes {first}-{last}/{size}")
        self.send_header("Content-Type", self.guess_type(path))
        self.send_header("Content-Length", str(length))
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Last-Modified", self.date_time_string(fs.st_mtime))
        self.end_headers()
        fh.seek(first)
        return _RangeFile(fh, length)


def make_server(out: Path, port: int) -> http.server.ThreadingHTTPServer:
    report = Path(out) / "report.html"
    if not report.is_file():
        raise InputError(
            "no report.html here", path=out, fix="run closecap run ... --out this folder first"
        )
    handler = functools.partial(ReportHandler, directory=str(Path(out).resolve()))
    try:
        return http.server.ThreadingHTTPServer(("127.0.0.1", port), handler)
    except OSError as err:
        raise InputError(
            f"cannot listen on port {port} ({err.strerror})",
            fix="pick another --port, or --port 0 for a free one",
        ) from None


def main(args) -> int:
    server = make_server(args.out, args.port)
    url = f"http://127.0.0.1:{server.server_address[1]}/report.html"
    print(f"serving {args.out} at {url} (Ctrl-C stops)", flush=True)
    if args.once:
        done = threading.Event()
        orig = server.RequestHandlerClass

        class Once(orig):  # type: ignore[misc,valid-type]
            def do_GET(self):
                super().do_GET()
                if self.path.startswith("/report.html"):
                    done.set()

        server.RequestHandlerClass = Once
        threading.Thread(target=server.serve_forever, daemon=True).start()
        done.wait()
        server.shutdown()
        return 0
    if not args.no_browser:
        threading.Timer(0.5, lambda: webbrowser.open(url)).start()
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0
