"""``closecap view OUT``: serve a run's report on localhost."""

from __future__ import annotations

import functools
import http.server
import threading
import webbrowser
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


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:  # keep the terminal readable
        pass


def make_server(out: Path, port: int) -> http.server.ThreadingHTTPServer:
    report = Path(out) / "report.html"
    if not report.is_file():
        raise InputError(
            "no report.html here", path=out, fix="run closecap run ... --out this folder first"
        )
    handler = functools.partial(_Quiet, directory=str(Path(out).resolve()))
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
