"""The paper's spatio-temporal tracker (``--track-mode paper``) on the real Demo_MultiPerson videos.

Usage::

    closecap detect --videos ../shared/data/pose2sim/Demo_MultiPerson/videos --out /tmp/paper_kp
    python benchmarks/bench_paper_track.py --detections /tmp/paper_kp            # tracking
    python benchmarks/bench_paper_track.py --detections /tmp/paper_kp --fit      # + both fits
    python benchmarks/bench_paper_track.py --detections /tmp/paper_kp --matchers # matcher table
    python benchmarks/bench_paper_track.py --table2 60 --noise hard --fit        # synthetic

Reference: the default (geometric) tracker on the same detections, whose labels were verified
on overlays (docs/tracking.md). Printed per paper-mode person:

* identity changes: per view, the frames where the person's detection belongs to a different
  reference person than on the previous frame it was seen, summed over the 4 views;
* % right: person-views whose detection is the reference person's (majority mapping);
* mean 3D distance (mm) to the default mode's keypoints (triangulated keypoints; with
  ``--fit``, the body-model keypoints of ``--track-mode paper --fit-mode paper`` against those
  of the default track and fit);
* tracking time per frame (process time of the tracker, video decoding not counted).

``--table2 N``: Table 2's synthetic scene (the CMU salsa pair of ``closecap bench``, rendered
images): per tracker the share of true person-views with their person's label, and with
``--fit`` the MPJPE after the default fit.

``--matchers``: for every ordered view pair of a few frames, the Eq. 6 ratio (matched evidence
of a box over its evidence) of the right and of the wrong person pairs, per cross-view matcher
of :mod:`closecap.track.matching`, with and without the epipolar band.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from _machine import cpu_name  # benchmarks/_machine.py

from closecap.body import load_body_model
from closecap.calib import read_calibration
from closecap.fit import FitConfig, fit_sequence
from closecap.io import find_view_paths, open_views, read_keypoints_dir
from closecap.keypoints import COCO23_NAMES
from closecap.track import TrackConfig, matching, track_sequence

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / ".." / "shared" / "data" / "pose2sim" / "Demo_MultiPerson"
DEMO_FPS = 60.0


class TimedImages:
    """Iterates the views' frames and accumulates the process time spent decoding."""

    def __init__(self, reader, frames: int):
        self.it = reader.frames(0, frames)
        self.seconds = 0.0

    def __iter__(self):
        return self

    def __next__(self):
        t0 = time.process_time()
        try:
            return next(self.it)[1]
        finally:
            self.seconds += time.process_time() - t0


def load(dets_dir: Path, frames: int):
    cams = read_calibration(DEMO / "calibration" / "Calib.qca.txt")
    names = [c.name for c in cams]
    src = read_keypoints_dir(dets_dir, names)
    _, paths = find_view_paths(DEMO / "videos", names)
    return cams, names, [src[i] for i in range(min(frames, len(src)))], paths


def reference_ids(ref_tracks) -> list[list[dict[int, int]]]:
    """Per frame, per view: detection index -> reference person id."""
    out = []
    for ft in ref_tracks:
        V = len(ft.people[0].detection_index) if ft.people else 0
        per = [{} for _ in range(V)]
        for p in ft.people:
            for v, d in enumerate(p.detection_index):
                if d >= 0:
                    per[v][int(d)] = p.id
        out.append(per)
    return out


def identity_stats(tracks, ref) -> dict[int, tuple[int, float]]:
    """Per tracked id: (identity changes summed over views, % person-views right)."""
    seen: dict[int, list[list[int]]] = {}
    for ft, rf in zip(tracks, ref, strict=True):
        for p in ft.people:
            per = seen.setdefault(p.id, [[] for _ in range(len(rf))])
            for v, d in enumerate(p.detection_index):
                if d >= 0 and int(d) in rf[v]:
                    per[v].append(rf[v][int(d)])
    out = {}
    for pid, per in seen.items():
        flat = [x for seq in per for x in seq]
        if not flat:
            continue
        major = max(set(flat), key=flat.count)
        changes = sum(int(a != b) for seq in per for a, b in zip(seq, seq[1:], strict=False))
        out[pid] = (changes, 100.0 * flat.count(major) / len(flat), major)
    return out


def mean_distance(a, b, mapping: dict[int, int]) -> float:
    """Mean distance (mm) between keypoints of mapped people (a: id -> (K, 3+) per frame)."""
    d = []
    for fa, fb in zip(a, b, strict=True):
        for pid, ref in mapping.items():
            if pid in fa and ref in fb:
                x, y = fa[pid], fb[ref]
                ok = np.isfinite(x[:, :3]).all(-1) & np.isfinite(y[:, :3]).all(-1)
                if x.shape[1] > 3:
                    ok &= x[:, 3] > 0
                if y.shape[1] > 3:
                    ok &= y[:, 3] > 0
                d.extend(np.linalg.norm(x[ok, :3] - y[ok, :3], axis=-1))
    return 1000.0 * float(np.mean(d)) if d else float("nan")


def joint_distances(a, b, mapping: dict[int, int]) -> np.ndarray:
    """(person-frames, K) distances (mm) between the keypoints of mapped people (NaN where
    either is missing); a, b: per frame id -> (K, 3+)."""
    rows = []
    for fa, fb in zip(a, b, strict=True):
        for pid, ref in mapping.items():
            if pid in fa and ref in fb:
                x, y = np.asarray(fa[pid], float), np.asarray(fb[ref], float)
                e = np.linalg.norm(x[:, :3] - y[:, :3], axis=-1)
                rows.append(np.where(np.isfinite(e), e, np.nan))
    return 1000.0 * np.array(rows) if rows else np.zeros((0, len(COCO23_NAMES)))


def observed_joints(dets) -> np.ndarray:
    """(K,) bool: the keypoints the detector gives (confidence > 0 somewhere); YOLO-pose's
    COCO17 layout leaves the 6 foot points of COCO23 at 0."""
    seen = np.zeros(len(COCO23_NAMES), bool)
    for fd in dets:
        for view in fd.views:
            for p in view:
                seen |= np.asarray(p.keypoints)[:, 2] > 0
    return seen


def split_line(name: str, d: np.ndarray, seen: np.ndarray) -> str:
    """One summary line: mean over all keypoints, the observed ones and the others."""
    un = f", unobserved {np.nanmean(d[:, ~seen]):.1f}" if (~seen).any() else ""
    return (
        f"- {name}: all {len(seen)} keypoints {np.nanmean(d):.1f} mm, the {seen.sum()} the "
        f"detector observes {np.nanmean(d[:, seen]):.1f} mm{un}"
    )


def joint_table(rows: list[tuple[str, np.ndarray]]) -> list[str]:
    """Per-keypoint mean distances (mm), one row per comparison."""
    head = "| keypoint | " + " | ".join(n for n, _ in rows) + " |"
    out = [head, "|---|" + "---|" * len(rows)]
    for k, name in enumerate(COCO23_NAMES):
        cells = " | ".join(f"{np.nanmean(d[:, k]):.0f}" for _, d in rows)
        out.append(f"| {name} | {cells} |")
    return out


def fitted_keypoints(tracks, cams, mode: str, **overrides):
    """Per frame id -> (K, 3) body-model keypoints of ``FitConfig.for_mode(mode, **overrides)``."""
    model = load_body_model("default")
    out = []
    config = FitConfig.for_mode(mode, **overrides)
    for fb in fit_sequence(tracks, cams, model, config, fps=DEMO_FPS):
        kd = {}
        if fb.people:
            o = model.forward(
                np.stack([b.poses for b in fb.people]),
                np.stack([b.shapes for b in fb.people]),
                np.stack([b.Rh for b in fb.people]),
                np.stack([b.Th for b in fb.people]),
            )
            kd = {b.id: o.keypoints[i] for i, b in enumerate(fb.people)}
        out.append(kd)
    return out


def bench_tracking(dets_dir: Path, frames: int, fit: bool, config: TrackConfig) -> list[str]:
    cams, names, dets, paths = load(dets_dir, frames)
    ref = list(track_sequence(dets, cams, TrackConfig()))
    with open_views(paths, names) as reader:
        images = TimedImages(reader, len(dets))
        t0 = time.process_time()
        tracks = list(track_sequence(dets, cams, config, images=images))
        seconds = (time.process_time() - t0 - images.seconds) / len(dets)
    stats = identity_stats(tracks, reference_ids(ref))
    mapping = {pid: s[2] for pid, s in stats.items()}
    k3 = lambda ts: [{p.id: p.keypoints3d for p in ft.people} for ft in ts]  # noqa: E731
    dist = mean_distance(k3(tracks), k3(ref), mapping)
    lines = [
        f"Demo_MultiPerson, {len(dets)} frames, 4 views 1088x1920, matcher "
        f"{config.spatial_matcher!r}, epipolar band {config.match_epipolar}, "
        f"epsilon {config.epsilon}",
        "",
        "| person (ref) | identity changes (sum of 4 views) | % person-views right |",
        "|---|---|---|",
    ]
    for pid, (ch, right, major) in sorted(stats.items()):
        lines.append(f"| {pid} ({major}) | {ch} | {right:.1f} |")
    lines += [
        "",
        f"tracking time: {seconds:.3f} s/frame (process time, decoding excluded)",
        f"mean 3D distance of the triangulated keypoints to the default mode's: {dist:.1f} mm",
    ]
    if fit:
        t0 = time.process_time()
        kp_paper = fitted_keypoints(tracks, cams, "paper")
        kp_def = fitted_keypoints(ref, cams, "default")
        kp_ref_paper = fitted_keypoints(ref, cams, "paper")
        kp_def_gmm = fitted_keypoints(ref, cams, "default", pose_prior="auto")
        same = {p: p for p in mapping.values()}
        seen = observed_joints(dets)
        d_all = joint_distances(kp_paper, kp_def, mapping)
        d_track = joint_distances(kp_paper, kp_ref_paper, mapping)
        d_fit = joint_distances(kp_ref_paper, kp_def, same)
        d_prior = joint_distances(kp_def_gmm, kp_def, same)
        lines += [
            "",
            f"distance of the fitted body keypoints (fits took {time.process_time() - t0:.0f} s):",
            split_line("paper track + paper fit vs default track + default fit", d_all, seen),
            split_line("paper track + paper fit vs default track + paper fit", d_track, seen),
            split_line("default track + paper fit vs default track + default fit", d_fit, seen),
            split_line("default fit with the paper's GMM pose prior vs default fit", d_prior, seen),
            "",
            *joint_table(
                [
                    ("paper+paper vs default+default", d_all),
                    ("paper vs default track (paper fit)", d_track),
                    ("default fit + GMM prior vs default fit", d_prior),
                ]
            ),
        ]
    return lines


def ratio_row(name, band, right, wrong, ordered, pairs, seconds) -> str:
    """One table row: the Eq. 6 ratios of right and wrong pairs (NaN: no evidence)."""
    r, w = np.array(right, float), np.array(wrong, float)
    nr, nw = np.isnan(r).mean(), np.isnan(w).mean()
    r, w = r[np.isfinite(r)], w[np.isfinite(w)]
    med = lambda x, f: f"{np.median(x):.2f} ({f(x):.2f})" if len(x) else "-"  # noqa: E731
    return (
        f"| {name} | {band if band else '-'} | {med(r, np.min)} | "
        f"{100 * np.mean(r >= 0.3) if len(r) else 0:.0f}% | {med(w, np.max)} | "
        f"{100 * np.mean(w < 0.3) if len(w) else 0:.0f}% | {100 * nr:.0f}% / {100 * nw:.0f}% | "
        f"{ordered}/{pairs} | {seconds:.2f} |"
    )


HEADER = [
    "| matcher | band | right: median (min) | right >= 0.3 | wrong: median (max) "
    "| wrong < 0.3 | no evidence (right / wrong) | pairs ordered right | s / frame |",
    "|---|---|---|---|---|---|---|---|---|",
]


def pair_ratios(ev, V: int, ids_of) -> tuple[list, list, int, int]:
    """Eq. 6 ratios of every ordered view pair; ids_of(v) -> true person per detection."""
    right, wrong, ordered, pairs = [], [], 0, 0
    for a in range(V):
        for b in range(V):
            if a == b:
                continue
            R = ev.ratio(a, b)
            ia, ib = ids_of(a), ids_of(b)
            for i, pa in enumerate(ia):
                for j, pb in enumerate(ib):
                    if pa >= 0 and pb >= 0:
                        (right if pa == pb else wrong).append(R[i, j])
            # the two participants: is the right pairing the better one (Eq. 7's choice)?
            try:
                i0, i1 = list(ia).index(0), list(ia).index(1)
                j0, j1 = list(ib).index(0), list(ib).index(1)
            except ValueError:
                continue
            S = np.nan_to_num(R[np.ix_([i0, i1], [j0, j1])])
            pairs += 1
            ordered += int(S[0, 0] + S[1, 1] > S[0, 1] + S[1, 0])
    return right, wrong, ordered, pairs


def bench_matchers(dets_dir: Path, frames: list[int], specs: list[str]) -> list[str]:
    cams, names, dets, paths = load(dets_dir, max(frames) + 1)
    ref = list(track_sequence(dets, cams, TrackConfig()))
    ims = {}
    with open_views(paths, names) as reader:
        for f, imgs in reader.frames(0, max(frames) + 1):
            if f in frames:
                ims[f] = imgs
    F = matching.fundamental_matrices(cams)
    V = len(cams)
    cfg = TrackConfig(mode="paper")
    lines = [
        f"Eq. 6 ratios on Demo_MultiPerson frames {frames} (every ordered view pair; right = "
        "the same person, wrong = another; reference: the default tracker's labels)",
        "",
        *HEADER,
    ]
    for spec in specs:
        name, _, band_s = spec.partition(":")
        band = float(band_s) if band_s else None
        right, wrong, ordered, pairs, t = [], [], 0, 0, 0.0
        for f in frames:
            kps = [np.array([p.keypoints for p in ps]).reshape(-1, 23, 3) for ps in dets[f].views]
            boxes = [np.array([p.bbox() for p in ps]).reshape(-1, 4) for ps in dets[f].views]
            rid = reference_ids([ref[f]])[0]

            counts = [len(k) for k in kps]

            def ids_of(v, rid=rid, counts=counts):
                return [rid[v].get(d, -1) for d in range(counts[v])]

            t0 = time.process_time()
            ev = matching.frame_evidence(
                name,
                ims[f],
                kps,
                boxes,
                cams if band else None,
                F,
                band,
                colour_threshold=cfg.part_colour_threshold,
                min_conf=cfg.part_min_conf,
            )
            r, w, o, n = pair_ratios(ev, V, ids_of)
            t += time.process_time() - t0
            right, wrong, ordered, pairs = right + r, wrong + w, ordered + o, pairs + n
        lines.append(ratio_row(name, band, right, wrong, ordered, pairs, t / len(frames)))
    return lines


def bench_synthetic(frames: int, specs: list[str]) -> list[str]:
    """The same table on a synthetic textured pair (toy body, 4 views 90 degrees apart),
    in distinct clothes and in identical clothes (the same base colour)."""
    from closecap.eval import images as synth_images
    from closecap.eval import rigs, synth
    from closecap.eval.noise import NoiseConfig
    from closecap.eval.toybody import toy_body_model

    model = toy_body_model()
    cams = rigs.ring_rig(4, size=(648, 486))
    sc = synth.procedural_scene(model, cams, frames=frames, seed=0)
    dets = synth.render_detections(sc, NoiseConfig())
    F = matching.fundamental_matrices(cams)
    cfg = TrackConfig(mode="paper")
    lines = [
        f"Synthetic: toy bodies 0.7 m apart face to face, orbiting, 4 views 90 degrees apart "
        f"648x486, {frames} frames, noise 'default' (occlusion, swaps)",
        "",
    ]
    base = synth_images._BASE.copy()
    try:
        for clothes in ("distinct", "identical"):
            if clothes == "identical":
                synth_images._BASE[1] = synth_images._BASE[0]
            ims = list(synth_images.scene_images(sc))
            lines += ["", f"Clothes: {clothes}", "", *HEADER]
            for spec in specs:
                name, _, band_s = spec.partition(":")
                band = float(band_s) if band_s else None
                right, wrong, ordered, pairs, t = [], [], 0, 0, 0.0
                for f, fd in enumerate(dets.frames):
                    kps = [
                        np.array([p.keypoints for p in ps]).reshape(-1, 23, 3) for ps in fd.views
                    ]
                    boxes = [np.array([p.bbox() for p in ps]).reshape(-1, 4) for ps in fd.views]
                    t0 = time.process_time()
                    ev = matching.frame_evidence(
                        name,
                        ims[f],
                        kps,
                        boxes,
                        cams if band else None,
                        F,
                        band,
                        colour_threshold=cfg.part_colour_threshold,
                        min_conf=cfg.part_min_conf,
                        scale=1.0,
                    )
                    r, w, o, n = pair_ratios(ev, 4, lambda v, f=f: dets.view_ids[f][v])
                    t += time.process_time() - t0
                    right, wrong, ordered, pairs = right + r, wrong + w, ordered + o, pairs + n
                lines.append(ratio_row(name, band, right, wrong, ordered, pairs, t / frames))
    finally:
        synth_images._BASE[:] = base
    return lines


def bench_table2(frames: int, noise: str, views: int, fit: bool) -> list[str]:
    """Table 2's scene (``closecap bench``: CMU salsa pair, ``views`` of the 12-view ring,
    rendered images): per tracker the share of true person-views carrying their person's
    label, wrong labels, 2D switches; with ``fit``, MPJPE after the default fit."""
    from closecap.cameras import Rig
    from closecap.eval import synth
    from closecap.eval.bench import BenchConfig, _row, build_bench_scene
    from closecap.eval.images import scene_images
    from closecap.eval.markers import model_marker_vertices
    from closecap.eval.noise import NoiseConfig
    from closecap.eval.tables import run_pipeline
    from closecap.track.spatial import SpatioTemporalTracker

    cfg = BenchConfig(frames=frames, noise=noise, data_root=str(ROOT / ".." / "shared" / "data"))
    full, model, desc = build_bench_scene(cfg)
    dets_full = synth.render_detections(full, NoiseConfig.preset(noise), seed=cfg.seed)
    idx = [int(i) for i in np.floor(np.arange(views) * len(full.cams) / views)]
    sc = full.with_cams([full.cams[i] for i in idx])
    d = synth.subset_detections(dets_full, idx)
    ims = list(scene_images(sc, seed=cfg.seed, camera_index=idx))
    total = sum(int((np.asarray(ids) >= 0).sum()) for fr in d.view_ids for ids in fr)
    lines = [
        f"{desc}, {frames} frames, noise {noise!r}, {views} views; {total} true person-views",
        "",
        "| tracker | right | wrong | false positives labelled | 2D switches | s / frame |",
        "|---|---|---|---|---|---|",
    ]
    for mode in ("temporal", "paper", "geometric"):
        tc = TrackConfig(mode=mode)
        rig = Rig.from_cameras(list(sc.cams))
        t0 = time.process_time()
        if mode == "geometric":
            out = list(track_sequence(list(d.frames), rig, tc))
        else:
            tr = SpatioTemporalTracker(rig, tc, spatial=mode == "paper")
            out = [tr.step(fd, im) for fd, im in zip(d.frames, ims, strict=True)]
        dt = (time.process_time() - t0) / len(out)
        seq: dict[tuple[int, int], list[int]] = {}
        for f, ft in enumerate(out):
            for p in ft.people:
                for v, di in enumerate(p.detection_index):
                    if di >= 0:
                        seq.setdefault((p.id, v), []).append(int(d.view_ids[f][v][di]))
        own: dict[int, list[int]] = {}
        for (pid, _), ts in seq.items():
            own.setdefault(pid, []).extend(t for t in ts if t >= 0)
        major = {pid: max(set(ts), key=ts.count) for pid, ts in own.items() if ts}
        right = wrong = fp = switches = 0
        for (pid, _), ts in seq.items():
            true = [t for t in ts if t >= 0]
            fp += len(ts) - len(true)
            right += sum(t == major.get(pid) for t in true)
            wrong += sum(t != major.get(pid) for t in true)
            switches += sum(int(a != b) for a, b in zip(true, true[1:], strict=False))
        lines.append(
            f"| {mode} | {100 * right / total:.2f}% | {wrong} | {fp} | {switches} | {dt:.3f} |"
        )
    if fit:
        markers = model_marker_vertices(model)
        lines += ["", "| tracker + default fit | MPJPE mm | 2D switches | IDF1 2D |"]
        lines += ["|---|---|---|---|"]
        for mode in ("none", "temporal", "paper", "geometric"):
            im = ims if mode in ("temporal", "paper") else None
            res = run_pipeline(sc, d, mode, fit=True, model=model, images=im, name=mode)
            r = _row(sc, d, res, "tracking", mode, markers)
            lines.append(
                f"| {mode} | {r['mpjpe']:.2f} | {r['id_switches_2d']} | {r['idf1_2d']:.3f} |"
            )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--detections", type=Path, default=Path("/tmp/paper_kp"))
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--fit", action="store_true", help="also fit both (slow)")
    ap.add_argument("--matchers", action="store_true", help="the matcher comparison table")
    ap.add_argument("--matcher-frames", default="0,20,40,60,80")
    ap.add_argument(
        "--specs",
        default="parts,parts:0.06,sift,sift:0.06,orb:0.06,asift:0.06",
        help="matcher[:epipolar band] list for --matchers",
    )
    ap.add_argument(
        "--synthetic", type=int, default=0, help="the matcher table on N synthetic frames"
    )
    ap.add_argument(
        "--table2", type=int, default=0, help="Table 2's synthetic scene, N frames (tracking)"
    )
    ap.add_argument("--noise", default="hard", help="--table2 noise preset")
    ap.add_argument("--views", type=int, default=8, help="--table2 views")
    ap.add_argument("--matcher", default="parts", help="paper mode's spatial matcher")
    ap.add_argument("--orb-features", type=int, default=None, help="ORB features per image")
    args = ap.parse_args()
    real = not (args.synthetic or args.table2)
    if real and (not (DEMO / "videos").exists() or not args.detections.exists()):
        sys.exit(f"needs {DEMO / 'videos'} and detections in {args.detections} (closecap detect)")
    load_avg = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"{datetime.date.today()}, {cpu_name()} ({os.cpu_count()} cores, load average "
        f"{load_avg:.1f}), Python {platform.python_version()}"
    )
    print()
    if args.table2:
        print("\n".join(bench_table2(args.table2, args.noise, args.views, args.fit)))
        return
    if args.synthetic:
        print("\n".join(bench_synthetic(args.synthetic, args.specs.split(","))))
        return
    if args.matchers:
        frames = [int(x) for x in args.matcher_frames.split(",")]
        print("\n".join(bench_matchers(args.detections, frames, args.specs.split(","))))
        return
    kw = {} if args.orb_features is None else {"orb_features": args.orb_features}
    cfg = TrackConfig(mode="paper", spatial_matcher=args.matcher, **kw)
    print("\n".join(bench_tracking(args.detections, args.frames, args.fit, cfg)))


if __name__ == "__main__":
    main()
