"""Intrinsic calibration from board images: synthetic renders through a known camera
(any machine) and the Pose2Sim demo's checkerboard images (needs_data)."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from closecap import cli
from closecap.calib import read_calibration
from closecap.calib.intrinsics import (
    BoardView,
    calibrate,
    calibrate_views,
    detect_board,
    parse_board,
    select_frames,
)
from closecap.commands.calibrate import _strip_common
from closecap.errors import InputError

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
DEMO = DATA / "pose2sim" / "Demo_SinglePerson" / "calibration"

W, H = 640, 480
H_IMG = H
K_TRUE = np.array([[610.0, 0, 331.0], [0, 607.0, 236.0], [0, 0, 1]])
DIST_TRUE = np.array([-0.12, 0.05, 0.001, -0.0015, 0.0])
BOARD = "checkerboard:7x5:30"


def board_texture(board, px_per_square=40):
    """(texture, metres per texture pixel): the printed board with a white margin."""
    cols, rows = board.pattern
    nx, ny = cols + 1, rows + 1
    margin = 1
    tex = np.full(((ny + 2 * margin) * px_per_square, (nx + 2 * margin) * px_per_square), 255)
    for j in range(ny):
        for i in range(nx):
            if (i + j) % 2 == 0:
                y0, x0 = (j + margin) * px_per_square, (i + margin) * px_per_square
                tex[y0 : y0 + px_per_square, x0 : x0 + px_per_square] = 0
    return tex.astype(np.float32), board.square / px_per_square, margin * px_per_square


def render(board, rvec, tvec, K=K_TRUE, dist=DIST_TRUE, fisheye=False):
    """Image (H, W) uint8 of the board seen by camera K, dist at pose (rvec, tvec), board
    frame -> camera; each pixel's ray is intersected with the board plane (exact with
    distortion). The board's first inner corner is at the texture's square (1, 1)."""
    tex, m_per_px, off = board_texture(board)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    px = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2)
    if fisheye:
        xy = cv2.fisheye.undistortPoints(px, K, dist).reshape(-1, 2)
    else:
        xy = cv2.undistortPoints(px, K, dist).reshape(-1, 2)
    R = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    t = np.asarray(tvec, dtype=np.float64)
    d = np.hstack([xy, np.ones((len(xy), 1))]) @ R  # ray directions in the board frame
    o = -R.T @ t
    lam = -o[2] / d[:, 2]
    X = o + lam[:, None] * d
    # texture pixel i spans [i, i + 1) while remap samples at pixel centres (-0.5); the
    # inner corner (0, 0) is the far corner of the first square (+1 square)
    map_x = (X[:, 0] / m_per_px + off - 0.5).reshape(H, W).astype(np.float32)
    map_y = (X[:, 1] / m_per_px + off - 0.5).reshape(H, W).astype(np.float32)
    sq = board.square / m_per_px
    img = cv2.remap(tex, map_x + sq, map_y + sq, cv2.INTER_LINEAR, borderValue=255)
    img[lam.reshape(H, W) <= 0] = 255
    return np.clip(img, 0, 255).astype(np.uint8)


def poses(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        rvec = rng.uniform(-0.5, 0.5, 3)
        rvec[2] = rng.uniform(-0.3, 0.3)
        z = rng.uniform(0.45, 0.7)
        tx = rng.uniform(-0.2, 0.05)
        ty = rng.uniform(-0.12, 0.02)
        out.append((rvec, np.array([tx, ty, z])))
    return out


@pytest.fixture(scope="module")
def synthetic_images():
    board = parse_board(BOARD)
    return board, [(f"img{i:02d}.png", render(board, r, t)) for i, (r, t) in enumerate(poses(14))]


def test_parse_board():
    b = parse_board("checkerboard:4x7:60")
    assert (b.kind, b.pattern, b.square) == ("checkerboard", (4, 7), 0.06)
    assert b.object_points().shape == (28, 3)
    assert np.allclose(b.object_points()[1], [0.06, 0, 0])
    c = parse_board("charuco:5x7:40:30:DICT_5X5_100")
    assert (c.pattern, c.marker, c.dictionary) == ((4, 6), 0.03, "DICT_5X5_100")
    for bad in ("checkerboard:4x7", "chess:4x7:60", "checkerboard:4-7:60", "checkerboard:4x7:-1"):
        with pytest.raises(InputError):
            parse_board(bad)


def test_detect_board_corner_positions(synthetic_images):
    board, images = synthetic_images
    rvec, tvec = poses(14)[0]
    corners = detect_board(images[0][1], board)
    assert corners is not None
    truth, _ = cv2.projectPoints(board.object_points(), rvec, tvec, K_TRUE, DIST_TRUE)
    assert np.abs(corners - truth.reshape(-1, 2)).max() < 0.3


def test_synthetic_pinhole_recovers_the_camera(synthetic_images):
    board, images = synthetic_images
    res = calibrate_views(images, board, "synth")
    K = res.camera.K
    assert res.rms < 0.3
    assert abs(K[0, 0] / K_TRUE[0, 0] - 1) < 0.01 and abs(K[1, 1] / K_TRUE[1, 1] - 1) < 0.01
    assert abs(K[0, 2] - K_TRUE[0, 2]) < 4 and abs(K[1, 2] - K_TRUE[1, 2]) < 4
    assert abs(res.camera.dist[0] - DIST_TRUE[0]) < 0.03
    assert (res.camera.width, res.camera.height) == (W, H)
    assert len(res.view_rms) + len(res.rejected) == len(images)


def test_synthetic_fisheye():
    board = parse_board(BOARD)
    K = np.array([[330.0, 0, 322.0], [0, 330.0, 241.0], [0, 0, 1]])
    dist = np.array([0.05, -0.02, 0.01, -0.003])
    images = []
    for i, (r, t) in enumerate(poses(12, seed=3)):
        images.append((f"f{i}", render(board, r, t * [1, 1, 0.55], K, dist, fisheye=True)))
    res = calibrate_views(images, board, "fish", model="fisheye")
    assert res.camera.model == "fisheye" and res.camera.dist.shape == (4,)
    assert res.rms < 0.3
    assert abs(res.camera.K[0, 0] / 330.0 - 1) < 0.02


def test_synthetic_charuco():
    """ChArUco views: OpenCV's board image warped by the homography K [r1 r2 t] of each
    pose (a pinhole camera without distortion)."""
    board = parse_board("charuco:7x5:40:30")
    aruco = cv2.aruco
    dictionary = aruco.getPredefinedDictionary(aruco.DICT_4X4_50)
    cb = aruco.CharucoBoard((7, 5), 0.04, 0.03, dictionary)
    px_per_m = 2000.0
    tex = cb.generateImage((560, 400), marginSize=0)  # 0.28 x 0.20 m at 2000 px/m
    A = np.diag([1 / px_per_m, 1 / px_per_m, 1.0])  # texture pixel -> board metres
    K = np.array([[600.0, 0, 318.0], [0, 600.0, 243.0], [0, 0, 1]])
    images = []
    for i, (r, t) in enumerate(poses(10, seed=7)):
        R = cv2.Rodrigues(r)[0]
        H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
        img = cv2.warpPerspective(tex, H, (W, H_IMG), borderValue=255)
        images.append((f"c{i}", img))
    res = calibrate_views(images, board, "charuco", max_views=40)
    assert res.rms < 0.5
    assert abs(res.camera.K[0, 0] / 600.0 - 1) < 0.02
    # the corners of ChArUco id order match the board's object points
    found = detect_board(images[0][1], board)
    R = cv2.Rodrigues(poses(10, seed=7)[0][0])[0]
    truth, _ = cv2.projectPoints(
        np.asarray(cb.getChessboardCorners()), R, poses(10, seed=7)[0][1], K, None
    )
    ok = np.isfinite(found[:, 0])
    assert ok.sum() >= 6
    assert np.abs(found[ok] - truth.reshape(-1, 2)[ok]).max() < 1.0


def test_no_board_is_one_clear_error():
    board = parse_board(BOARD)
    blank = [(f"blank{i}.png", np.full((H, W), 128, np.uint8)) for i in range(4)]
    with pytest.raises(InputError, match="INNER corners") as err:
        calibrate_views(blank, board, "camX", source="imgs/camX")
    assert "camX" in str(err.value) and "blank0.png" in str(err.value)


def test_too_few_views():
    board = parse_board(BOARD)
    v = BoardView("a", np.zeros((35, 2)), board.object_points())
    with pytest.raises(InputError, match="3 are needed"):
        calibrate([v, v], (W, H), "cam")


def test_select_frames_covers_the_image():
    board = parse_board(BOARD)
    obj = board.object_points()
    rng = np.random.default_rng(1)
    views = []
    # 30 views in the top-left corner, one in each other quadrant
    for i in range(30):
        views.append(BoardView(f"tl{i}", rng.uniform(0, 150, (35, 2)), obj))
    for name, (x, y) in {"tr": (500, 0), "bl": (0, 350), "br": (500, 350)}.items():
        views.append(BoardView(name, rng.uniform(0, 130, (35, 2)) + [x, y], obj))
    chosen = select_frames(views, (W, H), max_views=6)
    labels = {views[i].label for i in chosen}
    assert {"tr", "bl", "br"} <= labels and len(chosen) == 6


def test_strip_common_folder_names():
    assert _strip_common(["int_cam01_img", "int_cam02_img"]) == ["cam01", "cam02"]
    assert _strip_common(["left", "right"]) == ["left", "right"]
    assert _strip_common(["cam1"]) == ["cam1"]


def test_cli_two_cameras_into_one_file(tmp_path, synthetic_images, capsys):
    board, images = synthetic_images
    for cam, sl in (("camA", slice(0, 7)), ("camB", slice(7, 14))):
        (tmp_path / "imgs" / cam).mkdir(parents=True)
        for name, img in images[sl]:
            cv2.imwrite(str(tmp_path / "imgs" / cam / name), img)
    out = tmp_path / "out" / "intr.toml"
    args = ["calib", "intrinsics", "--images", str(tmp_path / "imgs"), "--board", BOARD]
    assert cli.main([*args, "--out", str(out)]) == 0
    cams = read_calibration(out)
    assert [c.name for c in cams] == ["camA", "camB"]
    for c in cams:
        assert abs(c.K[0, 0] / K_TRUE[0, 0] - 1) < 0.02
    assert "RMS" in capsys.readouterr().out
    # one camera again, under a new name: the others stay in the file
    one = ["--images", str(tmp_path / "imgs" / "camA"), "--camera", "camC"]
    assert cli.main(["calib", "intrinsics", *one, "--board", BOARD, "--out", str(out)]) == 0
    assert [c.name for c in read_calibration(out)] == ["camA", "camB", "camC"]


def test_cli_bad_board_leaves_nothing(tmp_path, synthetic_images):
    board, images = synthetic_images
    (tmp_path / "imgs").mkdir()
    for name, img in images[:3]:
        cv2.imwrite(str(tmp_path / "imgs" / name), img)
    out = tmp_path / "o" / "intr.toml"
    args = ["--images", str(tmp_path / "imgs"), "--board", "checkerboard:8x5:30"]
    assert cli.main(["calib", "intrinsics", *args, "--out", str(out)]) == 2
    assert not out.exists()


@pytest.mark.needs_data
@pytest.mark.slow
def test_demo_intrinsics_match_qualisys(tmp_path):
    """Demo_SinglePerson's boards (Config.toml: 4x7 inner corners, 60 mm): RMS <= 1 px,
    focal lengths within 2 % of Calib.qca.txt. The principal points here differ from the
    Qualisys file's by up to 42 px on cam03 (see BENCHMARKS.md), so they are checked
    loosely."""
    if not (DEMO / "intrinsics").exists():
        pytest.skip("demo data not available")
    out = tmp_path / "intr.toml"
    args = ["--images", str(DEMO / "intrinsics"), "--board", "checkerboard:4x7:60"]
    assert cli.main(["calib", "intrinsics", *args, "--out", str(out)]) == 0
    ref = {c.name: c for c in read_calibration(DEMO / "Calib.qca.txt")}
    cams = read_calibration(out)
    assert sorted(c.name for c in cams) == sorted(ref)
    for c in cams:
        r = ref[c.name]
        assert abs(c.K[0, 0] / r.K[0, 0] - 1) < 0.02 and abs(c.K[1, 1] / r.K[1, 1] - 1) < 0.02
        assert np.abs(c.K[:2, 2] - r.K[:2, 2]).max() < 0.05 * c.width


def test_a_board_ordered_from_the_other_end_gives_the_same_camera(synthetic_images):
    """The exhaustive search may start a view's corners at the opposite corner of the
    board: a rotation of the board by 180 degrees in its own plane, which a board pose
    absorbs, so it cannot move the principal point."""
    board, images = synthetic_images
    views = []
    for label, img in images[:8]:
        corners = detect_board(img, board)
        views.append(BoardView(label, corners, board.object_points()))
    flipped = [BoardView(v.label, v.corners[::-1], v.object_points) for v in views[:3]]
    a = calibrate(views, (W, H), "a").camera.K
    b = calibrate(flipped + views[3:], (W, H), "b").camera.K
    assert np.allclose(a, b, atol=1e-3)


@pytest.mark.needs_data
@pytest.mark.slow
def test_demo_cam03_principal_point_of_the_reference_does_not_fit_its_boards():
    """cam03's board images against Calib.qca.txt's principal point (cx 513 px, the
    boards give 555): held at the reference's, the fit's RMS grows by more than a third
    (0.19 -> 0.29 px), the same on the other cameras (BENCHMARKS.md): the reference,
    not the board detection, is off."""
    folder = DEMO / "intrinsics" / "int_cam03_img"
    if not folder.exists():
        pytest.skip("demo data not available")
    board = parse_board("checkerboard:4x7:60")
    ref = {c.name: c for c in read_calibration(DEMO / "Calib.qca.txt")}["cam03"]
    obj, img = [], []
    for f in sorted(folder.glob("*.jpg")):
        corners = detect_board(cv2.imread(str(f)), board)
        if corners is not None:
            obj.append(board.object_points().astype(np.float32))
            img.append(corners.astype(np.float32))
    assert len(obj) >= 6
    free, K, *_ = cv2.calibrateCamera(obj, img, (1088, 1920), None, None)
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT
    held, *_ = cv2.calibrateCamera(obj, img, (1088, 1920), ref.K.copy(), np.zeros(5), flags=flags)
    assert abs(K[0, 2] - 555) < 8 and abs(ref.K[0, 2] - 513.2) < 0.5
    assert held > 1.3 * free, (free, held)
