"""Distributed runs on Ray, run by tests/test_distributed.py inside a namespace of their own
(tests/_netns.py): ``python _ray_cases.py CASE OUT -- CLOSECAP-RUN-ARGS``.

Each case prints one JSON line of what it saw; the test compares the outputs with a
single-process run made outside. Cases:

cluster       a head and a second node (``ray start``, one CPU each) on 127.0.0.1, the run with
              ``--ray ADDRESS``; then a run against an address where nothing answers, and one
              with a third node that cannot see the input (a mount namespace hides it);
              ``ray stop`` at the end, even on failure.
workers       ``--workers 2`` (a local Ray instance the run starts).
worker_kill   ``--workers 2``; the worker process of the first fit task is killed (SIGKILL)
              while it runs.
driver_kill   ``--workers 2``; the driver is killed (SIGKILL) once some fit chunks are
              recorded, then the same command is run again.
export_kill   ``--workers 2``; the driver is killed once a chunk of the export's bodies
              phase is recorded; the rerun's log says which export chunks it redid.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

PY = sys.executable
RAY = str(Path(sys.executable).parent / "ray")
PORT = 6390


def closecap(args: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [PY, "-m", "closecap", "run", "--no-progress", *args],
        capture_output=True,
        text=True,
        timeout=900,
        **kw,
    )


def start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [PY, "-m", "closecap", "run", "--no-progress", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def ray_start(*args: str, prefix: tuple[str, ...] = ()) -> None:
    cmd = [*prefix, RAY, "start", "--num-cpus", "1", "--disable-usage-stats", *args]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if res.returncode != 0:
        raise RuntimeError(f"ray start failed: {res.stdout[-2000:]} {res.stderr[-2000:]}")


def processes(title: str) -> list[int]:
    """Processes of this namespace whose command line starts with ``title``."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
            except OSError:
                continue
            if cmd.startswith(title):
                found.append(int(d.name))
    return found


def chunks_done(out: Path, stage: str) -> int:
    try:
        stages = json.loads((out / "manifest.json").read_text())["stages"]
    except (OSError, ValueError, KeyError):
        return 0
    return sum(b - a + 1 for k, v in stages.items() if k.startswith(stage + "@") for a, b in v)


def ours(stderr: str) -> list[str]:
    """The lines of ``stderr`` but Ray's own C++ log lines (``[2026-12-18 11:50:12,630 W
    ...] network_util.cc: ...``: in the namespace Ray finds no route to guess its address)."""
    return [x for x in stderr.strip().splitlines() if not re.match(r"\[\d{4}-\d\d-\d\d ", x)]


def last_line(res) -> str:
    return (ours(res.stderr) or [""])[-1]


def case_cluster(out: Path, args: list[str]) -> dict:
    seen: dict = {}
    address = f"127.0.0.1:{PORT}"
    try:
        ray_start("--head", "--port", str(PORT), "--node-ip-address", "127.0.0.1")
        ray_start("--address", address, "--node-ip-address", "127.0.0.1")
        res = closecap([*args, "--out", str(out), "--ray", address])
        seen["code"], seen["stderr"] = res.returncode, res.stderr[-3000:]
        res = closecap([*args, "--out", str(out.parent / "nowhere"), "--ray", "127.0.0.1:1"])
        seen["bad_address"] = [res.returncode, last_line(res), len(ours(res.stderr))]
        seen["bad_stderr"] = res.stderr[-2000:]
        # a third node in a mount namespace where the input folder is an empty tmpfs
        hidden = str(Path(args[args.index("--keypoints") + 1]).parent)
        hide = f'mount -t tmpfs tmpfs {hidden} && exec "$@"'
        ray_start(
            "--address", address, "--node-ip-address", "127.0.0.1",
            prefix=("unshare", "--mount", "sh", "-c", hide, "sh"),
        )  # fmt: skip
        res = closecap([*args, "--out", str(out.parent / "hidden"), "--ray", address])
        seen["hidden"] = [res.returncode, last_line(res), len(ours(res.stderr))]
        seen["hidden_stderr"] = res.stderr[-2000:]
    finally:
        subprocess.run([RAY, "stop", "--force"], capture_output=True, timeout=120)
    return seen


def case_workers(out: Path, args: list[str]) -> dict:
    res = closecap([*args, "--out", str(out), "--workers", "2"])
    return {"code": res.returncode, "stderr": res.stderr[-3000:]}


def case_worker_kill(out: Path, args: list[str]) -> dict:
    proc = start([*args, "--out", str(out), "--workers", "2"])
    killed = None
    deadline = time.monotonic() + 600
    while proc.poll() is None and killed is None and time.monotonic() < deadline:
        pids = processes("ray::fit_task")
        if pids:
            time.sleep(0.5)  # inside the task: it has read and maybe written some frames
            os.kill(pids[0], signal.SIGKILL)
            killed = pids[0]
        time.sleep(0.05)
    _, err = proc.communicate(timeout=900)
    return {"code": proc.returncode, "killed": killed, "stderr": err[-3000:]}


def case_driver_kill(out: Path, args: list[str]) -> dict:
    proc = start([*args, "--out", str(out), "--workers", "2"])
    deadline = time.monotonic() + 600
    while proc.poll() is None and chunks_done(out, "fit") < 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    before = chunks_done(out, "fit")
    proc.kill()
    proc.communicate()
    recorded = chunks_done(out, "fit")
    res = closecap([*args, "--out", str(out), "--workers", "2"])
    timings = json.loads((out / "timings.json").read_text()) if res.returncode == 0 else []
    fitted = next((t["frames"] for t in timings if t["stage"] == "fit"), None)
    return {
        "code": res.returncode,
        "before_kill": before,
        "recorded": recorded,
        "fitted_after": fitted,
        "stderr": res.stderr[-3000:],
    }


def export_done(out: Path, phase: str) -> int:
    """Chunks of the export's ``phase`` recorded in the manifest."""
    try:
        stages = json.loads((out / "manifest.json").read_text())["stages"]
    except (OSError, ValueError, KeyError):
        return 0
    return sum(
        b - a + 1
        for k, v in stages.items()
        if k.startswith("export@") and f":{phase}" in k
        for a, b in v
    )


def case_export_kill(out: Path, args: list[str]) -> dict:
    proc = start([*args, "--out", str(out), "--workers", "2"])
    deadline = time.monotonic() + 600
    while proc.poll() is None and export_done(out, "bodies") < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.kill()
    proc.communicate()
    recorded = {p: export_done(out, p) for p in ("gather", "bodies", "text")}
    res = closecap([*args, "--out", str(out), "--workers", "2"])
    redone = {
        m.group(1): int(m.group(2))
        for m in re.finditer(r"export: (\w+), (\d+) of \d+ chunks", res.stderr)
    }
    return {"code": res.returncode, "recorded": recorded, "redone": redone,
            "stderr": res.stderr[-3000:]}  # fmt: skip


def main() -> None:
    case, out = sys.argv[1], Path(sys.argv[2])
    args = sys.argv[sys.argv.index("--") + 1 :]
    seen = globals()[f"case_{case}"](out, args)
    print(json.dumps(seen))


if __name__ == "__main__":
    main()
