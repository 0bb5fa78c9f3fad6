"""Quality without ground truth on a real take (and a synthetic one), before and after.

    python benchmarks/bench_real_quality.py --run OUT [--baseline REV] [--synth DIR]

OUT: a ``closecap run`` folder of the demo (its ``tracks/`` are reused; the videos and
calibration default to the Pose2Sim demo's). For each revision (this checkout, and REV
unpacked with ``git archive``) the sequence is fitted from the same tracks in a worker
process (this checkout: with keypoints only, and with silhouettes from the segmentation
model, ``closecap masks install``), then measured with this checkout's
:mod:`closecap.eval.quality`: per view leave-one-view-out median error (the sequence
refitted without the view), joint speed percentiles and the largest jump, fitted
heights, and silhouette precision / recall against the segmentation model's masks
(``--no-lovo``: without the refits, LOVO then reads as the plain reprojection error).
``--synth DIR``: a ``closecap synth --images --vertices`` scene, fitted from its true
tracks (after: with silhouettes from its known background), scored against its true masks.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import revision_source, write_result  # noqa: E402
from _machine import cpu_name  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / ".." / "shared" / "data" / "pose2sim" / "Demo_MultiPerson"


# ---- worker: fit with whatever closecap is on the path -----------------------------------
def child(args) -> None:
    from closecap.body import load_body_model
    from closecap.calib import read_calibration
    from closecap.fit.sequence import SequenceFitter
    from closecap.track.records import read_tracks_frame

    cams = read_calibration(args.calib)
    model = load_body_model("default")
    files = sorted(Path(args.tracks).glob("*.json"))
    tracks = [read_tracks_frame(f) for f in files]
    if args.drop is not None:
        for ft in tracks:
            for p in ft.people:
                p.keypoints2d[args.drop, :, 2] = 0.0  # the records hold arrays: edited in place
    kw = {}
    if args.background or args.take or args.segment:  # this checkout only: silhouettes
        from closecap.detect.masks import open_mask_source
        from closecap.io.frames import open_views
        from closecap.pipeline.masks import track_boxes

        names = [c.name for c in cams]
        reader = open_views(find_views(Path(args.images), names), names)
        sizes = [(c.width, c.height) for c in cams]
        if args.take:  # the take's median with its length check lifted
            src = open_mask_source(names, sizes, reader, min_frames=1)
        elif args.segment:  # the segmentation model on the tracked people's boxes
            boxes = track_boxes(Path(args.tracks), len(cams))
            src = open_mask_source(names, sizes, reader, boxes_of=boxes, source="segment")
        else:
            src = open_mask_source(names, sizes, reader, None, args.background)

        def masks(f):
            fm = src.masks(f, reader[f])
            if args.drop is None:
                return fm
            views = list(fm.views)  # the held-out view's masks are held out too
            views[args.drop] = None
            return replace(fm, views=tuple(views))

        kw = {
            "masks": masks,
            "silhouette_weight": args.weight,
            "frame_silhouette_weight": args.frame_weight,
        }
    fitter = SequenceFitter(cams, model, None, **kw)
    out = {}
    for ft in tracks:
        for bodies in fitter.push(ft):
            out[bodies.frame] = bodies
    for bodies in fitter.flush():
        out[bodies.frame] = bodies
    arrays = {}
    for f, bodies in out.items():
        for b in bodies.people:
            arrays[f"{f}/{b.id}"] = np.concatenate([b.poses, b.shapes, b.Rh, b.Th])
    np.savez(args.child, **arrays)


def find_views(folder: Path, names) -> list[Path]:
    """Per view its video (``<name>.mp4``) or image folder (``<name>/``) in ``folder``."""
    return [folder / f"{n}.mp4" if (folder / f"{n}.mp4").is_file() else folder / n for n in names]


def fit(
    src: Path | None,
    calib,
    tracks,
    drop=None,
    images=None,
    background=None,
    take=False,
    segment=False,
    weight=1.0,
    frame_weight=0.0,
) -> dict:
    """{frame: {id: (poses, shapes, Rh, Th)}} fitted by the closecap of ``src``."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "fit.npz"
        cmd = [sys.executable, __file__, "--child", str(out), "--calib", str(calib)]
        cmd += ["--tracks", str(tracks)]
        if drop is not None:
            cmd += ["--drop", str(drop)]
        if background is not None:
            cmd += ["--background", str(background), "--images", str(images)]
        if take:
            cmd += ["--take", "--images", str(images)]
        if segment:
            cmd += ["--segment", "--images", str(images)]
        cmd += ["--weight", str(weight)]
        if frame_weight > 0:
            cmd += ["--frame-weight", str(frame_weight)]
        env = {"PYTHONPATH": str(src or ROOT / "src"), "PATH": "/usr/bin:/bin"}
        subprocess.run(cmd, check=True, env=env, cwd=tmp)
        res: dict = {}
        with np.load(out) as z:
            for k in z.files:
                f, pid = (int(x) for x in k.split("/"))
                res.setdefault(f, {})[pid] = z[k]
    return res


# ---- measures -----------------------------------------------------------------------------
def unpack(model, vec):
    nj3, nb = model.num_joints * 3, model.num_betas
    return vec[:nj3], vec[nj3 : nj3 + nb], vec[nj3 + nb : nj3 + nb + 3], vec[nj3 + nb + 3 :]


def keypoints_of(model, fitted):
    return {
        f: {pid: model.keypoints(*(a[None] for a in unpack(model, v)))[0] for pid, v in ps.items()}
        for f, ps in fitted.items()
    }


def measure(model, cams, tracks, fitted, lovo, fps, masks_of):
    from closecap.eval.quality import (
        body_height,
        motion_stats,
        projection_error,
        silhouette_picks,
        silhouette_scores,
    )

    kps = keypoints_of(model, fitted)
    frames = sorted(kps)
    ids = sorted({pid for f in frames for pid in kps[f]})
    res = {"lovo": {}, "motion": {}, "height": {}, "silhouette": {}}
    for v, cam in enumerate(cams):
        k = keypoints_of(model, lovo[v])
        errs = [
            projection_error(cam, k[f][p.id], p.keypoints2d[v])
            for f, ft in tracks.items()
            for p in ft.people
            if f in k and p.id in k[f]
        ]
        e = np.concatenate(errs) if errs else np.zeros(0)
        res["lovo"][cam.name] = float(np.median(e)) if e.size else float("nan")
    for pid in ids:
        X = np.stack([kps[f].get(pid, np.zeros((23, 3))) for f in frames])
        present = np.array([pid in kps[f] for f in frames])
        res["motion"][pid] = motion_stats(X[:, :17], present, fps)
        shapes = [unpack(model, fitted[f][pid])[1] for f in frames if pid in fitted[f]]
        res["height"][pid] = body_height(model, np.median(shapes, axis=0))
    faces = np.asarray(model.faces)
    for f in (frames[t] for t in silhouette_picks(len(frames))):  # the report's frames
        fm = masks_of(f)
        if fm is None:
            continue
        verts = {
            pid: model.forward(*(a[None] for a in unpack(model, v))).vertices[0]
            for pid, v in fitted[f].items()
        }
        for v, cam in enumerate(cams):
            if fm[v] is None:
                continue
            for pid, pr in silhouette_scores(cam, fm[v], verts, faces).items():
                res["silhouette"].setdefault(f"{cam.name}/{pid}", []).append(pr)
    res["silhouette"] = {
        k: [float(np.nanmean([a[0] for a in v])), float(np.nanmean([a[1] for a in v]))]
        for k, v in res["silhouette"].items()
    }
    return res


def table(name: str, results: dict[str, dict]) -> str:
    cols = list(results)
    lines = [
        f"### {name}",
        "",
        "| measure | " + " | ".join(cols) + " |",
        "|---" * (len(cols) + 1) + "|",
    ]
    first = results[cols[0]]
    for view in first["lovo"]:
        lines.append(
            f"| LOVO median px, {view} | "
            + " | ".join(f"{results[c]['lovo'][view]:.1f}" for c in cols)
            + " |"
        )
    med = {c: float(np.nanmedian(list(results[c]["lovo"].values()))) for c in cols}
    lines.append(
        "| LOVO median px, median of views | " + " | ".join(f"{med[c]:.1f}" for c in cols) + " |"
    )
    for pid in first["motion"]:
        for key in ("p50", "p95", "p99", "max"):
            lines.append(
                f"| person {pid} speed {key} m/s | "
                + " | ".join(f"{results[c]['motion'][pid][key]:.2f}" for c in cols)
                + " |"
            )
        lines.append(
            f"| person {pid} largest jump m (frame) | "
            + " | ".join(
                "{jump_m:.3f} ({jump_frame})".format(**results[c]["motion"][pid]) for c in cols
            )
            + " |"
        )
        lines.append(
            f"| person {pid} height m | "
            + " | ".join(f"{results[c]['height'][pid]:.2f}" for c in cols)
            + " |"
        )
    for key in first["silhouette"]:
        lines.append(
            f"| silhouette precision / recall, {key} | "
            + " | ".join(
                "{:.0%} / {:.0%}".format(*results[c]["silhouette"].get(key, [np.nan, np.nan]))
                for c in cols
            )
            + " |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, help="a closecap run folder of the demo (tracks/)")
    ap.add_argument("--videos", type=Path, default=DEMO / "videos")
    ap.add_argument("--calib", type=Path, default=DEMO / "calibration" / "Calib.qca.txt")
    ap.add_argument("--baseline", default=None, help="git revision to compare with")
    ap.add_argument("--synth", type=Path, help="a closecap synth --images --vertices scene")
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--tracks", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--drop", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--background", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--images", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--take", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--segment", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument(
        "--weight", type=float, default=1.0, help="silhouette weight of the shape (after)"
    )
    ap.add_argument(
        "--frame-weight",
        type=float,
        default=0.0,
        help="weight of the per-frame limb silhouettes (after; 0: off)",
    )
    ap.add_argument(
        "--no-lovo", action="store_true", help="skip the leave-one-view-out refits (4 per column)"
    )
    ap.add_argument(
        "--force-take",
        action="store_true",
        help="demo: also fit with the take-median masks the run refuses (a third column)",
    )
    args = ap.parse_args()
    if args.child:
        return child(args)
    sys.path.insert(0, str(ROOT / "src"))
    from closecap.body import load_body_model
    from closecap.calib import read_calibration
    from closecap.detect.masks import open_mask_source
    from closecap.io.frames import open_views
    from closecap.pipeline.masks import track_boxes
    from closecap.track.records import read_tracks_frame

    model = load_body_model("default")
    out = [f"Machine: {cpu_name()} (shared with other sessions: loaded)", ""]
    revs = [("after", None)]
    ctx = None
    if args.baseline:
        ctx = revision_source(ROOT, args.baseline)
        src, commit = ctx.__enter__()
        revs.insert(0, (f"before ({commit})", src))
    try:
        if args.run:
            cams = read_calibration(args.calib)
            names = [c.name for c in cams]
            tdir = args.run / "tracks"
            tracks = {
                ft.frame: ft for ft in (read_tracks_frame(f) for f in sorted(tdir.glob("*.json")))
            }
            reader = open_views([args.videos / f"{n}.mp4" for n in names], names)
            sizes = [(c.width, c.height) for c in cams]
            take = open_mask_source(names, sizes, reader, source="take")
            out.append("Demo take-median masks: " + json.dumps(take.refused))
            # the best source on the demo: the segmentation model (closecap masks install)
            best = open_mask_source(
                names, sizes, reader, boxes_of=track_boxes(tdir, len(cams)), source="segment"
            )
            masks_of = lambda f: best.masks(f, reader[f]).views  # noqa: E731
            results = {}
            runs = [(label, src, {}) for label, src in revs]
            runs[-1] = (runs[-1][0] + ", segmentation masks", None, {"segment": True})
            runs.insert(-1, ("after, keypoints only", None, {}))
            if args.force_take:
                runs.append(("after, take-median masks forced", None, {"take": True}))
            for label, src, opts in runs:
                kw = (
                    dict(
                        opts, images=args.videos, weight=args.weight, frame_weight=args.frame_weight
                    )
                    if opts
                    else {}
                )
                fitted = fit(src, args.calib, tdir, **kw)
                lovo = [
                    fitted if args.no_lovo else fit(src, args.calib, tdir, drop=v, **kw)
                    for v in range(len(cams))
                ]
                results[label] = measure(
                    model, cams, tracks, fitted, lovo, reader.fps or 60.0, masks_of
                )
            out += [
                "",
                table(
                    "Demo_MultiPerson (silhouette scores against the segmentation masks)", results
                ),
            ]
        if args.synth:
            out += ["", synth_table(args.synth, revs, model)]
    finally:
        if ctx is not None:
            ctx.__exit__(None, None, None)
    text = "\n".join(out)
    print(text)
    write_result("real_quality.md", text + "\n")


def synth_table(scene: Path, revs, model) -> str:
    import cv2

    from closecap.calib import read_calibration
    from closecap.eval.images import background
    from closecap.eval.occlusion import depth_buffers
    from closecap.io.keypoints import read_keypoints_dir
    from closecap.track import TrackConfig, track_sequence
    from closecap.track.records import write_tracks_frame

    calib = scene / "calib"
    cams = read_calibration(calib)
    names = [c.name for c in cams]
    gt = np.load(scene / "gt.npz")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        bg = tmp / "background"
        bg.mkdir()
        for c in cams:  # the synth rig's camera index: camNN is index NN - 1 (seed 0)
            index = int("".join(ch for ch in c.name if ch.isdigit())) - 1
            cv2.imwrite(str(bg / f"{c.name}.png"), background(c, index, 0))
        source = read_keypoints_dir(scene / "keypoints", names)
        tdir = tmp / "tracks"
        fts = list(track_sequence((source[i] for i in range(len(source))), cams, TrackConfig()))
        for ft in fts:
            write_tracks_frame(tdir, ft, names)
        tracks = {ft.frame: ft for ft in fts}
        verts_gt = gt["vertices"]  # (T, P, N, 3)
        faces = np.asarray(model.faces)

        def masks_of(f):
            return [
                (np.isfinite(depth_buffers(c, list(verts_gt[f]), faces, 0.25).min(0))).astype(
                    np.uint8
                )
                for c in cams
            ]

        results = {}
        for label, src in revs:
            kw = {} if src is not None else {"images": scene / "images", "background": bg}
            fitted = fit(src, calib, tdir, **kw)
            lovo = [fit(src, calib, tdir, drop=v, **kw) for v in range(len(cams))]
            results[label] = measure(model, cams, tracks, fitted, lovo, 30.0, masks_of)
    return table(f"synthetic {scene.name} (silhouettes against the true masks)", results)


if __name__ == "__main__":
    main()
