"""Driver memory and time per frame of ``closecap run --keypoints`` over a long take.

Usage::

    python benchmarks/synth_long.py --frames 54000 --out /tmp/long      # the take (streamed)
    python benchmarks/bench_memory.py --scene /tmp/long --frames 10000 [--write]
    python benchmarks/bench_memory.py --scene /tmp/long --export-only 54000 [--rev main]
    python benchmarks/bench_memory.py --scene /tmp/long --frames 300 --export-only 54000 \
        --workers 2          # the driver of a chunked run (Ray, in a namespace of its own)

The run is a child process; every ``--every`` seconds this script reads its resident memory
(``/proc/PID/status``), its CPU time (``/proc/PID/stat``) and the frames each stage has
finished (``OUT/manifest.json``, rewritten after every frame). Peak RSS is the kernel's
high-water mark of the child (``wait4``). Time per frame (wall and CPU) of the track and fit
stages is interpolated from those samples over the first and the last 1000 frames: equal
figures mean the stage's cost does not grow with the length of the take.

``--export-only N``: the streaming stages of a short real run (``--frames`` of them) are
replicated to N frames with hard links (tracks, fits, diagnostics, the take's keypoint files,
frame ``f`` a copy of frame ``f % frames``), then the same command runs again and only the
export (whole-sequence files: BVH, TRC, C3D, npz, glb, report) has work: its peak memory at
length N without hours of fitting. ``--rev REV`` runs the code of git revision REV instead
of this checkout (the baseline, side by side).

``--workers N``: the runs are chunked runs on N local Ray workers (``--chunk-frames``);
the child is then Ray's driver, and its peak is its own high-water mark (``VmHWM``:
``wait4``'s would include Ray's daemons, which the driver starts and waits for). Ray runs
inside network, PID and mount namespaces of their own (tests/_netns.py, root only).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

from _bench import revision_source, write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from _netns import run_isolated, unavailable  # noqa: E402  tests/_netns.py

_INSIDE = "CLOSECAP_BENCH_MEMORY_INSIDE"  # set inside the namespace (--workers)
TICK = os.sysconf("SC_CLK_TCK")


def _proc(pid: int) -> tuple[float, float, float] | None:
    """(RSS MB, CPU seconds, high-water mark MB) of process ``pid``, None once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None

    def mb(key: str) -> float:
        return int(status.split(key)[1].split()[0]) / 1024 if key in status else 0.0

    fields = stat.rsplit(")", 1)[1].split()
    return mb("VmRSS:"), (int(fields[11]) + int(fields[12])) / TICK, mb("VmHWM:")


def _done(manifest: Path) -> dict[str, int]:
    """Frames finished per stage (the manifest's ranges), {} while unreadable."""
    try:
        stages = json.loads(manifest.read_text()).get("stages", {})
    except (OSError, ValueError):
        return {}
    return {s: sum(b - a + 1 for a, b in r) for s, r in stages.items()}


def run_and_sample(
    cmd: list[str], env: dict, out: Path, every: float, trace: Path | None = None
) -> dict:
    """Run ``cmd``; samples of (wall s, RSS MB, CPU s, frames done per stage), the peak RSS
    (the kernel's high-water mark of the child) and the tail of its log. trace: a file
    that gets one JSON line per sample as they come (a run stopped before its end)."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile() as log:
        child = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
        samples, hwm = [], 0.0
        sink = open(trace, "a") if trace is not None else None  # noqa: SIM115 - closed below
        while True:
            pid, status, usage = os.wait4(child.pid, os.WNOHANG)
            if pid:
                break
            p = _proc(child.pid)
            if p is not None:
                samples.append((time.perf_counter() - t0, *p[:2], _done(out / "manifest.json")))
                hwm = max(hwm, p[2])
                if sink is not None:
                    sink.write(json.dumps([*samples[-1], hwm]) + "\n")
                    sink.flush()
            time.sleep(every)
        if sink is not None:
            sink.close()
        child.returncode = os.waitstatus_to_exitcode(status)
        log.seek(0)
        tail = log.read().decode(errors="replace")[-2000:]
    return {"rc": child.returncode, "wall": time.perf_counter() - t0, "hwm_mb": hwm,
            "peak_mb": usage.ru_maxrss / 1024, "samples": samples, "log": tail}  # fmt: skip


def _at(samples, stage: str, frame: int) -> tuple[float, float] | None:
    """(wall, CPU) when ``stage`` had finished ``frame`` frames, interpolated."""
    prev = None
    for wall, _, cpu, done in samples:
        n = done.get(stage, 0)
        if n >= frame:
            if prev is None or prev[2] == n:
                return wall, cpu
            w = (frame - prev[2]) / (n - prev[2])
            return prev[0] + w * (wall - prev[0]), prev[1] + w * (cpu - prev[1])
        prev = (wall, cpu, n)
    return None


def per_frame(samples, stage: str, total: int, window: int) -> dict[str, float]:
    """Wall and CPU ms per frame of ``stage`` over its first and last ``window`` frames."""
    out = {}
    for name, a, b in (("first", 0, window), ("last", total - window, total)):
        ta, tb = _at(samples, stage, max(a, 1)), _at(samples, stage, b)
        if ta and tb and b > max(a, 1) and tb[0] > ta[0]:
            n = b - max(a, 1)
            out[f"{name}_wall_ms"] = 1000 * (tb[0] - ta[0]) / n
            out[f"{name}_cpu_ms"] = 1000 * (tb[1] - ta[1]) / n
    return out


def phase_peaks(samples, total: int) -> dict[str, float]:
    """Highest sampled RSS while tracking, fitting and after (export)."""
    peaks = {"track": 0.0, "fit": 0.0, "export": 0.0}
    for _, rss, _, done in samples:
        phase = (
            "track"
            if done.get("track", 0) < total
            else "fit"
            if done.get("fit", 0) < total
            else "export"
        )
        peaks[phase] = max(peaks[phase], rss)
    return peaks


def replicate(scene: Path, out: Path, short: int, total: int, fab: Path) -> tuple[Path, Path]:
    """A take of ``total`` frames and a run folder whose tracks and fits are those of the
    ``short``-frame run in ``out`` repeated (hard links); returns (keypoints, run folder)."""
    keys = fab / "keypoints"
    for view in sorted(p for p in (scene / "keypoints").iterdir() if p.is_dir()):
        names = sorted(os.listdir(view))[:short]
        (keys / view.name).mkdir(parents=True, exist_ok=True)
        for f in range(total):
            dst = keys / view.name / f"{view.name}_{f:012d}_keypoints.json"
            if not dst.exists():
                os.link(view / names[f % short], dst)
    run = fab / "out"
    for sub, pattern in (
        ("tracks", "tracks_{:06d}.json"),
        ("smpl", "{:06d}.json"),
        ("diagnostics", "{:06d}.json"),
        ("keypoints3d", "{:06d}.json"),
    ):
        (run / sub).mkdir(parents=True, exist_ok=True)
        for f in range(total):
            src, dst = out / sub / pattern.format(f % short), run / sub / pattern.format(f)
            if src.exists() and not dst.exists():
                os.link(src, dst)
    for name in ("fit_end.npz", "timings.json"):
        if (out / name).exists():
            shutil.copy(out / name, run / name)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["meta"]["input"]["input"] = [str(keys.resolve())]
    manifest["meta"].pop("exported", None)
    manifest["stages"] = {"track": [[0, total - 1]], "fit": [[0, total - 1]]}
    (run / "manifest.json").write_text(json.dumps(manifest))
    return keys, run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, required=True, help="a take of synth_long.py")
    ap.add_argument("--frames", type=int, default=10000, help="frames of the real run")
    ap.add_argument("--export-only", type=int, metavar="N", help="replicate to N frames")
    ap.add_argument("--out", type=Path, help="run folder (default: a temporary one)")
    ap.add_argument("--rev", help="git revision to run instead of this checkout")
    ap.add_argument("--window", type=int, default=1000, help="frames of the first/last windows")
    ap.add_argument("--every", type=float, default=0.5, help="seconds between samples")
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/memory.md")
    ap.add_argument("--workers", type=int, help="chunked runs on N local Ray workers")
    ap.add_argument("--chunk-frames", type=int, default=500, help="with --workers")
    ap.add_argument("--trace", type=Path, help="append each sample to this file (JSON lines)")
    args = ap.parse_args()
    if args.workers and not os.environ.get(_INSIDE):
        why = unavailable()
        if why is not None:
            sys.exit(f"bench_memory: Ray must run in a namespace of its own: {why}")
        res = run_isolated(__file__, *sys.argv[1:], timeout=6 * 3600, env={_INSIDE: "1"})
        sys.stdout.write(res.stdout)
        sys.stderr.write(res.stderr[-4000:])
        sys.exit(res.returncode)
    with ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(dir=args.scene.parent)))
        src, commit = ROOT / "src", "this checkout"
        if args.rev:
            src, commit = stack.enter_context(revision_source(ROOT, args.rev))
        env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": "1"}
        out = args.out or tmp / "out"
        cmd = [sys.executable, "-m", "closecap", "run", "--no-progress", "--calib",
               str(args.scene / "calib"), "--out", str(out), "--overlays", "none"]  # fmt: skip
        if args.workers:
            cmd += ["--workers", str(args.workers), "--chunk-frames", str(args.chunk_frames)]
        keys = args.scene / "keypoints"
        load0 = os.getloadavg()
        first = run_and_sample(
            [*cmd, "--keypoints", str(keys), "--frames", f"0:{args.frames}"],
            env,
            out,
            args.every,
            args.trace,
        )
        rows = [("run", args.frames, first)]
        if args.export_only:
            keys, run = replicate(args.scene, out, args.frames, args.export_only, tmp / "long")
            cmd[cmd.index("--out") + 1] = str(run)
            again = run_and_sample([*cmd, "--keypoints", str(keys)], env, run, args.every)
            rows.append(("export only", args.export_only, again))
        load1 = os.getloadavg()
    lines = [
        f"## Driver memory over a long take ({datetime.date.today()})",
        "",
        f"{platform.platform()}, {cpu_name()}, {os.cpu_count()} cores; code: {commit}; load "
        f"average before / after: {' '.join(f'{x:.1f}' for x in load0)} / "
        f"{' '.join(f'{x:.1f}' for x in load1)} (a shared machine: wall times grow with the "
        "load, CPU times much less). Synthetic 2-person take of `benchmarks/synth_long.py`, "
        f"{len(list((args.scene / 'keypoints').iterdir()))} views; `closecap run --keypoints "
        f"... --overlays none{' --workers ' + str(args.workers) if args.workers else ''}` in a "
        "child process (peak RSS: the child's own high-water mark, VmHWM); "
        f"`python benchmarks/bench_memory.py {' '.join(sys.argv[1:])}`.",
        "",
        "| run | frames | peak RSS MB | RSS MB track / fit / export | wall s | "
        f"track ms/frame, first / last {args.window} frames (half a shorter run) (CPU) | "
        "fit ms/frame, first / last (CPU) |",
        "|---|---:|---:|---|---:|---|---|",
    ]
    for name, n, r in rows:
        peaks = phase_peaks(r["samples"], n)
        cells = []
        for stage in ("track", "fit"):
            pf = per_frame(r["samples"], stage, n, min(args.window, n // 2))
            cells.append(
                f"{pf['first_wall_ms']:.1f} / {pf['last_wall_ms']:.1f} "
                f"({pf['first_cpu_ms']:.1f} / {pf['last_cpu_ms']:.1f})"
                if "last_cpu_ms" in pf
                else "-"
            )
        lines.append(
            f"| {name} | {n} | {r['hwm_mb']:.0f} | {peaks['track']:.0f} / {peaks['fit']:.0f} / "
            f"{peaks['export']:.0f} | {r['wall']:.0f} | {cells[0]} | {cells[1]} |"
        )
        if r["rc"] != 0:
            lines.append(f"\nrun {name} failed (exit {r['rc']}): {r['log'][-500:]}")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        write_result(f"memory{'_' + args.rev if args.rev else ''}.md", text)


if __name__ == "__main__":
    main()
