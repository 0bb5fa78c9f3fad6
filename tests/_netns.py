"""Run a script inside network, PID and mount namespaces of its own, where only loopback
exists (tests and benchmarks that start Ray).

Ray 2.60 advertises and listens on the machine's network address whatever
``--node-ip-address`` says, and turns token authentication on by default. In a namespace made
by ``unshare -n -p -f -m --mount-proc`` it sees only ``lo`` (brought up here), so every Ray
process, local instance or two-node cluster, talks over 127.0.0.1 and nothing leaves the
machine; ``RAY_AUTH_MODE=disabled`` lets a second node join. The PID namespace bounds
``ray stop`` to the namespace's processes and ends them all when the script exits, failed or
not; ``/tmp/ray`` is a private tmpfs (Ray's session files are not shared with other runs).

Needs root (CI runs as root) and util-linux ``unshare``; :func:`unavailable` says why not.
Whatever needs the package index (installs, ``closecap detect export``) stays outside.
"""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import sys
from pathlib import Path

SRC = str(Path(__file__).resolve().parents[1] / "src")
_PREFIX = [
    "unshare",
    "--net",
    "--pid",
    "--fork",
    "--mount",
    "--mount-proc",
    "--kill-child=SIGKILL",  # a killed test (timeout) ends the namespace's processes too
    "sh",
    "-c",
    'ip link set lo up && mkdir -p /tmp/ray && mount -t tmpfs tmpfs /tmp/ray && exec "$@"',
    "sh",
]


@functools.cache
def unavailable() -> str | None:
    """Why a namespace cannot be made here (None when it can)."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "needs util-linux unshare and iproute2 ip"
    if os.geteuid() != 0:
        return "needs root for unshare --net (CI runs as root)"
    try:
        res = subprocess.run([*_PREFIX, "true"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as err:
        return f"unshare failed: {err}"
    if res.returncode != 0:
        return f"unshare failed: {res.stderr.strip()[:200]}"
    return None


def run_isolated(
    script: str | Path, *args: str, timeout: float = 600, env: dict | None = None
) -> subprocess.CompletedProcess:
    """``python SCRIPT ARGS`` inside the namespaces, with this tree's ``src`` on the path."""
    full = {
        **os.environ,
        "PYTHONPATH": SRC,
        "RAY_AUTH_MODE": "disabled",
        "RAY_USAGE_STATS_ENABLED": "0",
        **(env or {}),
    }
    cmd = [*_PREFIX, sys.executable, str(script), *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=full)
