"""Tracking parameters: one frozen dataclass built at the edge (CLI, pipeline).

Distances in image space are *normalised*: pixels divided by the camera's focal
length, i.e. roughly metres of error per metre of depth (0.02 is about 6 cm for a
person 3 m from the camera). This keeps the thresholds independent of the image
resolution.
"""

from __future__ import annotations

from dataclasses import dataclass

from closecap.errors import InputError

MODES = ("geometric", "paper", "temporal", "none")


@dataclass(frozen=True)
class TrackConfig:
    """How :func:`closecap.track.track_sequence` associates detections.

    mode: "geometric" (default; needs a calibration, images optional),
        "paper" (the paper's spatio-temporal tracker, Eq. 1-7; needs images),
        "temporal" (per-view temporal Hungarian only, views labelled jointly on
        the start frame; Table 2 ablation), "none" (every frame associated on
        its own, identities by detection order).
    min_keypoint_conf: keypoints below this confidence are ignored.
    min_views: views a known person needs in a frame to be reported.
    min_views_new: views a new person needs to be given an identity (clipped to
        the number of cameras), each fitting the triangulated skeleton within
        ``epipolar_threshold``; rejects false positives and bystanders seen by
        few views.
    epipolar_threshold: gate on the robust mean symmetric epipolar distance
        between two detections (normalised units, see module docstring).
    epipolar_clip: per-keypoint epipolar distances are clipped to this before
        averaging, so that a few wrong keypoints cannot dominate.
    reprojection_threshold: gate on the robust mean distance between a person's
        (predicted) 3D skeleton projected into a view and a detection there.
    fix_left_right: compare detections also with their left and right sides
        swapped, and swap those that agree better so (a detector's usual
        mistake on people seen from behind); ``keypoints2d`` are then swapped.
    fix_limb_pairs: also swap back a single left/right keypoint pair (e.g. only the
        wrists) of one view when the swap fits the triangulated skeleton clearly better
        (off by default: on the demo it crossed the man's shoulders in two frames, see
        docs/tracking.md).
    min_shared_keypoints: keypoints two detections must share to be compared.
    outlier_px: reprojection error (pixels) above which a view's keypoint is an
        outlier in the robust triangulation.
    triangulation: "fast" (confidence-weighted DLT that drops the worst view
        while it is an outlier; default) or "ransac"
        (:meth:`closecap.cameras.Rig.triangulate` ``"ransac"``, exhaustive over view
        pairs).
    max_track_distance: gate (metres) on the mean keypoint distance between a
        new 3D skeleton and a track's constant-velocity prediction.
    confirm_frames: frames a new person must be seen in (within a few
        frames) before getting an identity; 1 reports people at once. People
        present on the first frame get theirs at once.
    max_lost_frames: frames a track is kept after it was last seen.
    reid_distance: gate (metres) on the pelvis distance for re-identifying a
        lost track; grows by ``reid_speed`` metres per lost frame up to 3x.
    reid_speed: assumed walking speed for the re-identification gate (m/frame).
    reid_bone_tolerance: gate on the relative mean bone-length difference.
    volume: capture volume (xmin, ymin, zmin, xmax, ymax, zmax) in metres, or
        None for no limit; people whose pelvis lies outside are not reported.
    use_appearance: in geometric mode, use colour histograms of the boxes when
        images are given (for re-identification and tie-breaking).
    segment_starts: frames that do not follow the previous frame in time (the
        first frame after a gap of unknown length; snapshots: every frame). No
        track is predicted across such a gap: every identity is re-identified
        there by shape and, with images, appearance (the position is not used
        when both sides have an appearance).
    hold_frames: geometric mode: a known person whom only one view sees keeps
        the identity for up to this many consecutive frames, reported with that
        view and a skeleton back-projected to the predicted depth
        (:mod:`closecap.track.holdover`); 0 = such a person is not reported.
    reid_appearance: gate on the appearance distance
        (:func:`closecap.track.appearance.appearance_distance`, 0-1) for
        re-identifying a person after a gap of unknown length; a person farther
        from every lost track gets a new identity.
    keypoint_box_frac: paper Eq. 1, keypoint box side as a fraction of the
        person box size (10%, after PCK).
    orb_features: ORB features detected per image (paper Eq. 1-2).
    spatial_matcher: cross-view evidence of paper Eq. 5-7 (the paper used
        DeepMatching; :mod:`closecap.track.matching`): "parts" (body-part
        colour samples on the skeleton; default), "sift" or "asift" (ratio
        test; ASIFT is affine-simulated SIFT) or "orb" (cross-checked).
    ratio_test: Lowe's ratio for the SIFT/ASIFT matchers.
    match_epipolar: paper mode: cross-view evidence counts only where the two
        points lie within this distance (normalised units) of each other's
        epipolar lines, using the calibration (guided matching); None matches
        on appearance alone.
    part_colour_threshold: "parts" matcher: Lab colour distance (lightness
        weighted by 1/2, plus half the lightness-spread difference) under which
        two samples match.
    part_radius: "parts" matcher: patch radius as a fraction of the person's
        height in the image.
    part_min_conf: "parts" matcher: keypoint confidence a sample's keypoints
        need (occluded keypoints are detected with low confidence and their
        samples would land on whoever is in front).
    epsilon: paper Eq. 6 verification threshold (0.3).
    carry_frames: paper Eq. 4, frames a lost pose is carried from the previous
        frame with its confidence penalised.
    num_people: paper/temporal modes: number of people to track (None: the most
        detections of one view on the start frame).
    image_scale: images are resized by this factor before feature matching.
    """

    mode: str = "geometric"
    min_keypoint_conf: float = 0.1
    min_views: int = 2
    min_views_new: int = 3
    epipolar_threshold: float = 0.04
    epipolar_clip: float = 0.1
    reprojection_threshold: float = 0.08
    min_shared_keypoints: int = 4
    fix_left_right: bool = True
    fix_limb_pairs: bool = False
    outlier_px: float = 25.0
    triangulation: str = "fast"
    max_track_distance: float = 0.5
    confirm_frames: int = 2
    max_lost_frames: int = 600
    reid_distance: float = 0.8
    reid_speed: float = 0.02
    reid_bone_tolerance: float = 0.2
    volume: tuple[float, float, float, float, float, float] | None = None
    use_appearance: bool = True
    segment_starts: tuple[int, ...] = ()
    reid_appearance: float = 0.2
    hold_frames: int = 30
    keypoint_box_frac: float = 0.1
    orb_features: int = 1500
    spatial_matcher: str = "parts"
    ratio_test: float = 0.8
    match_epipolar: float | None = 0.06
    part_colour_threshold: float = 15.0
    part_radius: float = 0.03
    part_min_conf: float = 0.3
    epsilon: float = 0.3
    carry_frames: int = 30
    num_people: int | None = None
    image_scale: float = 0.5

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise InputError(
                f"unknown tracking mode {self.mode!r}", fix=f"use one of {', '.join(MODES)}"
            )
        if self.spatial_matcher not in ("parts", "sift", "asift", "orb"):
            raise InputError(
                f"unknown spatial matcher {self.spatial_matcher!r}",
                fix="use 'parts', 'sift', 'asift' or 'orb'",
            )
        if self.triangulation not in ("fast", "ransac"):
            raise InputError(
                f"unknown triangulation {self.triangulation!r}", fix="use 'fast' or 'ransac'"
            )
        if self.hold_frames < 0:
            raise InputError("hold_frames must be 0 or more")
        if self.min_views < 1 or self.min_views_new < 1:
            raise InputError("min_views and min_views_new must be at least 1")
        if self.volume is not None and len(self.volume) != 6:
            raise InputError("volume needs 6 numbers", fix="give xmin ymin zmin xmax ymax zmax")
        if not 0 < self.image_scale <= 1:
            raise InputError("image_scale must be in (0, 1]")
