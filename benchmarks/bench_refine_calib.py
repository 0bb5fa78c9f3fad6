"""The given calibration refined on the people (``closecap run --refine-calib``), side by side.

    python benchmarks/bench_refine_calib.py --keypoints KP [--write]

KP: the demo's 2D detections (``closecap detect --videos examples/demo/videos --out KP``);
both columns start from them. Demo_MultiPerson (Calib.qca.txt):

- two whole runs, ``--no-refine-calib`` (before: today's code) and ``--refine-calib``
  (after), their time per stage and CPU; from their outputs: fitted heights, joint
  speeds, planted-foot drift (benchmarks/bench_real_motion.py's measures);
- leave-one-view-out (LOVO): the run's tracks refitted without view v, projected into v
  (its camera of the run's rig), median distance (px) to v's detections (conf >= 0.3);
- strict LOVO, no leakage of v's detections into the rig: the rig refined on the other
  views only (v keeps its given pose), tracked and fitted without v, projected through v's
  given camera: whether the refinement of the others makes the 3D agree better with what
  v sees through its given calibration (it cannot correct v's own error);
- time split: the rig refined on frames 0-49 only, LOVO scored on frames 50-99 (v's
  pose learned from other frames than those it is scored on), before and after;
- silhouette precision / recall per view and person against the segmentation model's
  masks (``closecap masks install``; boxes of the before run's tracks), 10 frames;
- synthetic scenes with an exact calibration (salsa pair, 8 and 4 views; toy-free default
  model): what the refinement would move (raw adjustment) and whether it is kept.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import write_result  # noqa: E402
from _machine import cpu_name  # noqa: E402
from bench_real_motion import measure as motion_measure  # noqa: E402

from closecap.body import load_body_model  # noqa: E402
from closecap.calib import read_calibration  # noqa: E402
from closecap.eval.quality import drop_view, projection_error, silhouette_scores  # noqa: E402
from closecap.fit.sequence import fit_sequence  # noqa: E402
from closecap.io.keypoints import read_keypoints_dir  # noqa: E402
from closecap.pipeline.refine import refine_rig  # noqa: E402
from closecap.track import TrackConfig, track_sequence  # noqa: E402
from closecap.track.records import read_tracks_frame  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / ".." / "shared" / "data" / "pose2sim" / "Demo_MultiPerson"


def whole_run(kp: Path, videos: Path, calib: Path, out: Path, refine: bool) -> dict:
    """One ``closecap run`` in a child process: its timings and CPU seconds."""
    cmd = [sys.executable, "-m", "closecap", "run", "--no-progress", "--keypoints", str(kp)]
    cmd += ["--videos", str(videos), "--calib", str(calib), "--out", str(out)]
    cmd += ["--refine-calib" if refine else "--no-refine-calib"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env={"PYTHONPATH": str(ROOT / "src"), "PATH": "/usr/bin:/bin"})
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    stages = {r["stage"]: r["seconds"] for r in json.loads((out / "timings.json").read_text())}
    return {"wall": wall, "cpu": cpu, "stages": stages}


def tracks_of(out: Path) -> list:
    return [read_tracks_frame(f) for f in sorted((out / "tracks").glob("tracks_*.json"))]


def lovo(tracks, cams, model, views, score_cams=None, frames=None) -> dict[str, float]:
    """{view: median px} of each view's detections to the keypoints of the sequence fitted
    without it (projected through ``score_cams[v]``, default ``cams[v]``), on ``frames``."""
    out = {}
    for v in views:
        cam = (score_cams or cams)[v]
        by_frame = {ft.frame: {p.id: p for p in ft.people} for ft in tracks}
        errs = []
        for bodies in fit_sequence(drop_view(tracks, v), cams, model, None, fps=60.0):
            if frames is not None and bodies.frame not in frames:
                continue
            for b in bodies.people:
                tp = by_frame[bodies.frame].get(b.id)
                if tp is not None:
                    kp = model.keypoints(b.poses[None], b.shapes[None], b.Rh[None], b.Th[None])
                    errs.append(projection_error(cam, kp[0], tp.keypoints2d[v]))
        e = np.concatenate(errs) if errs else np.zeros(0)
        out[cam.name] = float(np.median(e)) if e.size else float("nan")
    return out


def silhouettes(out: Path, cams, model, masks_of, frames) -> dict[str, tuple[float, float]]:
    """{'view/person': (precision, recall)} of the run in ``out`` over ``frames``."""
    people = {}
    for path in sorted((out / "people").glob("person_*.npz")):
        d = np.load(path)
        people[int(path.stem.split("_")[1])] = d
    faces = np.asarray(model.faces)
    acc: dict[str, list] = {}
    for f in frames:
        fm = masks_of(f)
        verts = {}
        for pid, d in people.items():
            t = int(np.flatnonzero(d["frames"] == f)[0])
            if d["present"][t]:
                verts[pid] = model.forward(
                    d["poses"][t][None], d["betas"][None], d["Rh"][t][None], d["Th"][t][None]
                ).vertices[0]
        for v, cam in enumerate(cams):
            if fm[v] is None:
                continue
            for pid, pr in silhouette_scores(cam, fm[v], verts, faces).items():
                acc.setdefault(f"{cam.name}/{pid}", []).append(pr)
    return {
        k: (float(np.nanmean([a[0] for a in v])), float(np.nanmean([a[1] for a in v])))
        for k, v in sorted(acc.items())
    }


def retrack(kp_source, cams, n) -> list:
    return list(track_sequence((kp_source[i] for i in range(n)), cams, TrackConfig()))


def demo(args, model) -> list[str]:
    from closecap.detect.masks import open_mask_source
    from closecap.io.frames import open_views
    from closecap.pipeline.masks import track_boxes

    given = read_calibration(args.calib)
    names = [c.name for c in given]
    V = len(given)
    src = read_keypoints_dir(args.keypoints, names)
    n = len(src)
    lines: list[str] = []
    with tempfile.TemporaryDirectory() as scratch:
        tmp = Path(args.work or scratch)
        cache_path = tmp / "results.json"
        cache = json.loads(cache_path.read_text()) if cache_path.is_file() else {}

        def cached(key, compute):
            if key not in cache:
                cache[key] = compute()
                cache_path.write_text(json.dumps(cache))
                print(key, cache[key], flush=True)
            return cache[key]

        runs = {
            label: cached(
                f"run {label}",
                lambda label=label, refine=refine: whole_run(
                    args.keypoints, args.videos, args.calib, tmp / label, refine
                ),
            )
            for label, refine in (("before", False), ("after", True))
        }
        out_b, out_a = tmp / "before", tmp / "after"
        refined = read_calibration(out_a / "calibration_refined.toml")
        info = json.loads((out_a / "calibration_refined.json").read_text())
        tb, ta = tracks_of(out_b), tracks_of(out_a)

        def timed_lovo():
            t0 = time.process_time()
            r = lovo(tb, given, model, range(V))
            return {"lovo": r, "cpu": time.process_time() - t0}

        first = cached("lovo before", timed_lovo)
        lovo_cpu = first["cpu"]  # V sequence fits
        res = {
            "before": first["lovo"],
            "after": cached("lovo after", lambda: lovo(ta, refined, model, range(V))),
        }

        def strict_view(v):
            r = refine_rig(given, tb, use_views=[u for u in range(V) if u != v])
            tv = retrack(src, list(r.cameras), n)
            return lovo(tv, list(r.cameras), model, [v], score_cams=given)

        res["strict"] = {}
        for v in range(V):
            res["strict"].update(cached(f"strict {v}", lambda v=v: strict_view(v)))
        late = set(range(n // 2, n))

        def split_after():
            half = refine_rig(given, [ft for ft in tb if ft.frame < n // 2])
            th = retrack(src, list(half.cameras), n)
            return lovo(th, list(half.cameras), model, range(V), frames=late)

        res["split before"] = cached(
            "split before", lambda: lovo(tb, given, model, range(V), frames=late)
        )
        res["split after"] = cached("split after", split_after)
        motion = {
            label: {
                int(k): v
                for k, v in cached(
                    f"motion {label}", lambda label=label: motion_measure(tmp / label, model)
                ).items()
            }
            for label in runs
        }
        reader = open_views([args.videos / f"{c}.mp4" for c in names], names)
        seg = open_mask_source(
            names,
            [(c.width, c.height) for c in given],
            reader,
            boxes_of=track_boxes(out_b / "tracks", V),
            source="segment",
        )

        def masks_of(f):
            return seg.masks(f, reader[f]).views

        picks = [int(x) for x in np.linspace(0, n - 1, 10).round()]
        sil = {
            "before": cached(
                "silhouettes before", lambda: silhouettes(out_b, given, model, masks_of, picks)
            ),
            "after": cached(
                "silhouettes after", lambda: silhouettes(out_a, refined, model, masks_of, picks)
            ),
        }
    lines += [
        "### Demo_MultiPerson, same detections",
        "",
        "Refinement: "
        + info["reason"]
        + "; "
        + "; ".join(
            f"{c['name']} {c['centre_moved_cm']:.1f} cm, {c['rotated_deg']:.2f} deg, "
            f"{c['median_error_px']['before']:.1f} -> {c['median_error_px']['after']:.1f} px"
            for c in info["cameras"]
        ),
        "",
        "| measure | before (given rig) | after (--refine-calib) |",
        "|---|---|---|",
    ]
    for name in names:
        lines.append(
            f"| LOVO median px, {name} | {res['before'][name]:.1f} | {res['after'][name]:.1f} |"
        )
    med = {k: float(np.median(list(v.values()))) for k, v in res.items()}
    lines.append(f"| LOVO median px, median of views | {med['before']:.1f} | {med['after']:.1f} |")
    lines.append(
        "| strict LOVO (v's keypoints not in the refinement, scored through v's given camera), "
        "per view / median | "
        + " / ".join(f"{res['before'][k]:.1f}" for k in names)
        + f" / {med['before']:.1f} | "
        + " / ".join(f"{res['strict'][k]:.1f}" for k in names)
        + f" / {med['strict']:.1f} |"
    )
    lines.append(
        "| time split (refined on frames 0-49, scored on 50-99), per view / median | "
        + " / ".join(f"{res['split before'][k]:.1f}" for k in names)
        + f" / {med['split before']:.1f} | "
        + " / ".join(f"{res['split after'][k]:.1f}" for k in names)
        + f" / {med['split after']:.1f} |"
    )
    for key in sil["before"]:
        b, a = sil["before"][key], sil["after"].get(key, (np.nan, np.nan))
        lines.append(
            f"| silhouette precision / recall, {key} | {b[0]:.0%} / {b[1]:.0%} | "
            f"{a[0]:.0%} / {a[1]:.0%} |"
        )
    for pid in sorted(motion["before"]):
        for k in (
            "height m",
            "speed p95 m/s",
            "speed max m/s",
            "joint-frames > 8 m/s",
            "foot drift mean cm/s",
        ):
            b = motion["before"][pid][k]
            a = motion["after"].get(pid, {}).get(k, np.nan)
            lines.append(f"| person {pid} {k} | {b:.2f} | {a:.2f} |")
    for label in ("before", "after"):
        st = runs[label]["stages"]
        runs[label]["line"] = ", ".join(f"{s} {t:.1f}" for s, t in st.items())
    lines.append(
        f"| whole run: wall s (stages) | {runs['before']['wall']:.1f} ({runs['before']['line']}) | "
        f"{runs['after']['wall']:.1f} ({runs['after']['line']}) |"
    )
    lines.append(f"| whole run: CPU s | {runs['before']['cpu']:.1f} | {runs['after']['cpu']:.1f} |")
    lines.append(f"| one sequence fit (a LOVO refit), CPU s | {lovo_cpu / V:.1f} | - |")
    return lines


def synthetic(model) -> list[str]:
    from closecap.eval import rigs, synth

    lines = [
        "",
        "### Synthetic scenes with the exact calibration",
        "",
        "| scene | kept | gain | raw adjustment: centre moved mm, max | rotated deg, max | CPU s |",
        "|---|---|---|---|---|---|",
    ]
    for views in (8, 4):
        cams = rigs.select_views(rigs.ring_rig(12), views)
        scene = synth.salsa_scene(model, cams, frames=60)
        dets = synth.render_detections(scene, seed=0)
        tracks = list(track_sequence(iter(dets.frames), cams, TrackConfig()))
        t0 = time.process_time()
        r = refine_rig(cams, tracks)
        cpu = time.process_time() - t0
        mm = max(100 * m.centre_m * 10 for m in r.moves)
        deg = max(m.rotation_deg for m in r.moves)
        gain = 1 - r.after_px / r.before_px
        lines.append(
            f"| salsa, {views} views, 60 frames | {'yes' if r.accepted else 'no'} | "
            f"{100 * gain:.1f} % | {mm:.2f} | {deg:.3f} | {cpu:.1f} |"
        )
        print(lines[-1], flush=True)
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keypoints", type=Path, help="the demo's 2D detections (closecap detect)")
    ap.add_argument("--videos", type=Path, default=DEMO / "videos")
    ap.add_argument("--calib", type=Path, default=DEMO / "calibration" / "Calib.qca.txt")
    ap.add_argument("--no-synth", action="store_true")
    ap.add_argument(
        "--work", type=Path, help="keep the runs and the measures here (a rerun reuses them)"
    )
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    model = load_body_model("default")
    text = [f"Machine: {cpu_name()} (shared with other sessions)", ""]
    if args.keypoints:
        text += demo(args, model)
        print("\n".join(text), flush=True)
    if not args.no_synth:
        text += synthetic(model)
    out = "\n".join(text)
    print(out)
    if args.write:
        write_result("refine_calib.md", out + "\n")


if __name__ == "__main__":
    main()
