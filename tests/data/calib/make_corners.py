"""Build demo_checkerboard_corners.npz: checkerboard corners found in Pose2Sim's
Demo_SinglePerson intrinsic calibration images (4x7 inner corners, 60 mm squares)."""

from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "pose2sim"
IMAGES = ROOT / "Demo_SinglePerson" / "calibration" / "intrinsics"
OUT = Path(__file__).resolve().parent / "demo_checkerboard_corners.npz"
CRIT = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)


def main() -> None:
    views, corners, names = [], [], []
    for cam in ("cam01", "cam02", "cam03", "cam04"):
        found = []
        for f in sorted((IMAGES / f"int_{cam}_img").glob("*.jpg")):
            img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            ok, c = cv2.findChessboardCorners(img, (4, 7))
            if ok:
                found.append(cv2.cornerSubPix(img, c, (11, 11), (-1, -1), CRIT).reshape(-1, 2))
                names.append(f.name)
        views.append(cam)
        corners.append(np.stack(found[:6]))
    np.savez_compressed(
        OUT,
        corners=np.stack(corners).astype(np.float32),
        views=np.array(views),
        pattern=np.array([4, 7]),
        square_m=np.array(0.06),
        image_size=np.array([1088, 1920]),
    )
    print(OUT, OUT.stat().st_size, "bytes")


if __name__ == "__main__":
    main()
