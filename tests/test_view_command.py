"""closecap view serves a run's report over HTTP on localhost."""

import http.client
import threading
import urllib.request

import pytest

from closecap import cli
from closecap.commands.view import make_server, parse_range
from closecap.errors import InputError


def test_serves_report_and_its_files(tmp_path):
    (tmp_path / "report_files").mkdir()
    (tmp_path / "report.html").write_text("<html>closecap report</html>")
    (tmp_path / "report_files" / "viewer.js").write_text("// js")
    server = make_server(tmp_path, 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        port = server.server_address[1]
        base = f"http://127.0.0.1:{port}"
        assert b"closecap report" in urllib.request.urlopen(f"{base}/report.html").read()
        assert urllib.request.urlopen(f"{base}/report_files/viewer.js").read() == b"// js"
    finally:
        server.shutdown()
        server.server_close()


def test_folder_without_report_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(InputError, match="no report.html"):
        make_server(tmp_path, 0)
    assert cli.main(["view", str(tmp_path), "--no-browser"]) == 2
    assert "closecap run" in capsys.readouterr().err


# ---- what the server refuses (issue #20) -------------------------------------------------------


@pytest.fixture
def served(tmp_path):
    """A report folder with a video, a secret next to it, and the running server."""
    root = tmp_path / "out"
    (root / "report_files").mkdir(parents=True)
    (root / "report.html").write_text("<html>closecap report</html>")
    (root / "report_files" / "clip.mp4").write_bytes(bytes(range(256)) * 4)
    secret = tmp_path / "secret.txt"
    secret.write_text("private")
    (root / "leak.txt").symlink_to(secret)
    (root / "leakdir").symlink_to(tmp_path, target_is_directory=True)
    (root / "alias.html").symlink_to(root / "report.html")
    server = make_server(root, 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield server.server_address[1]
    finally:
        server.shutdown()
        server.server_close()


def _get(port, path, host=None, method="GET", headers=None):
    """(status, headers, body) of one raw request (the path is sent as written)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        if host is not False:
            conn.putheader("Host", host or f"127.0.0.1:{port}")
        for key, value in (headers or {}).items():
            conn.putheader(key, value)
        conn.endheaders()
        resp = conn.getresponse()
        return resp.status, resp.headers, resp.read()
    finally:
        conn.close()


def test_symlinks_out_of_the_folder_are_not_followed(served):
    assert _get(served, "/leak.txt")[0] == 404
    status, _, body = _get(served, "/leakdir/secret.txt")
    assert status == 404 and b"private" not in body
    # a link that stays inside the folder is served
    assert _get(served, "/alias.html")[2] == b"<html>closecap report</html>"


def test_no_directory_listings(served):
    for path in ("/report_files/", "/report_files", "/leakdir/", "/."):
        status, _, body = _get(served, path)
        assert status == 404, path
        assert b"clip.mp4" not in body
    status, headers, _ = _get(served, "/")
    assert status == 302 and headers["Location"] == "/report.html"


def test_traversal_stays_inside(served):
    for path in ("/../secret.txt", "/report_files/../../secret.txt", "/%2e%2e/secret.txt"):
        status, _, body = _get(served, path)
        assert status == 404 and b"private" not in body, path


def test_host_header_must_be_the_loopback_address(served):
    for host in (f"evil.example:{served}", "127.0.0.1", "127.0.0.1:1", f"10.0.0.1:{served}"):
        status, _, body = _get(served, "/report.html", host=host)
        assert status in (400, 403) and b"closecap report" not in body, host
    assert _get(served, "/report.html", host=False)[0] == 400
    assert _get(served, "/report.html", host=f"localhost:{served}")[0] == 200
    assert _get(served, "/report.html", host=f"LOCALHOST:{served}")[0] == 200


def test_range_requests(served):
    data = bytes(range(256)) * 4
    url = "/report_files/clip.mp4"
    status, headers, body = _get(served, url)
    assert status == 200 and body == data and headers["Accept-Ranges"] == "bytes"
    cases = {"bytes=10-19": (10, 19), "bytes=1000-": (1000, 1023), "bytes=-5": (1019, 1023)}
    cases["bytes=1020-5000"] = (1020, 1023)
    for header, (first, last) in cases.items():
        status, headers, body = _get(served, url, headers={"Range": header})
        assert status == 206, header
        assert headers["Content-Range"] == f"bytes {first}-{last}/1024"
        assert body == data[first : last + 1] and int(headers["Content-Length"]) == len(body)
    for header in ("bytes=1024-", "bytes=5000-6000", "bytes=-0"):
        status, headers, body = _get(served, url, headers={"Range": header})
        assert status == 416 and headers["Content-Range"] == "bytes */1024", header
    # malformed or multiple ranges: the whole file
    for header in ("bytes=5-2", "items=0-1", "bytes=0-1,4-5"):
        status, _, body = _get(served, url, headers={"Range": header})
        assert status == 200 and body == data, header
    status, headers, body = _get(served, url, method="HEAD", headers={"Range": "bytes=0-9"})
    assert status == 206 and headers["Content-Length"] == "10" and body == b""


def test_range_parser_edge_cases():
    assert parse_range(None, 10) is None
    assert parse_range("bytes=0-0", 10) == (0, 0)
    assert parse_range("bytes=-20", 10) == (0, 9)
    assert parse_range("bytes=0-", 0) == "unsatisfiable"
    assert parse_range("bytes=-3", 0) == "unsatisfiable"
