"""Shared test helpers."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest


@pytest.fixture
def viewer_status(tmp_path):
    """Open an HTML report in headless Debian chromium; returns the viewer's status attributes.

    Fails in CI when chromium is missing (CI must install it), skips elsewhere.
    """
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (CI must install Debian's chromium)")
        pytest.skip("chromium not installed (apt-get install chromium)")

    def run(html: Path) -> dict[str, str]:
        out = subprocess.run(
            [
                exe,
                "--headless",
                "--no-sandbox",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                f"--user-data-dir={tmp_path / 'chromium-profile'}",
                "--virtual-time-budget=8000",
                "--window-size=1200,1200",
                "--dump-dom",
                Path(html).resolve().as_uri(),
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        m = re.search(r'<div id="viewer-status"([^>]*)>', out.stdout)
        assert m, out.stderr[-2000:]
        return dict(re.findall(r'data-([a-z-]+)="([^"]*)"', m.group(1)))

    return run
