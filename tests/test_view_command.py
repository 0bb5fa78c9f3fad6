"""closecap view serves a run's report over HTTP on localhost."""

import threading
import urllib.request

import pytest

from closecap import cli
from closecap.commands.view import make_server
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
