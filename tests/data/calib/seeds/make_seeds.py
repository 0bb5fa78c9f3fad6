"""Write the small calibration files the fuzz tests mutate (one synthetic 3-camera rig in
every readable format). Run from the repository root:

    PYTHONPATH=src python tests/data/calib/seeds/make_seeds.py
"""

import json
from pathlib import Path

import cv2
import numpy as np

from closecap.calib import write_calibration
from closecap.cameras import Camera

HERE = Path(__file__).resolve().parent


def rig() -> list[Camera]:
    cams = []
    for i, dist in enumerate([(-0.2, 0.1, 1e-3, -2e-3, 0.01), (), (0.1, 0.0, 0.0, 0.0)]):
        a = 2 * np.pi * i / 3 + 0.3
        c = np.array([3 * np.cos(a), 3 * np.sin(a), 1.5])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        K = [[1400.0 + 10 * i, 0.0, 960.5], [0.0, 1401.0 + 10 * i, 540.5], [0.0, 0.0, 1.0]]
        cams.append(Camera(f"cam0{i + 1}", K, dist, R, -R @ c, 1920, 1080))
    return cams


def main() -> None:
    cams = rig()
    write_calibration(cams, HERE / "Calib.toml")
    # EasyMocap as OpenCV's own writer lays it out (the readers must take both layouts)
    folder = HERE / "easymocap"
    folder.mkdir(exist_ok=True)
    intri = cv2.FileStorage(str(folder / "intri.yml"), cv2.FILE_STORAGE_WRITE)
    extri = cv2.FileStorage(str(folder / "extri.yml"), cv2.FILE_STORAGE_WRITE)
    for fs in (intri, extri):
        fs.startWriteStruct("names", cv2.FileNode_SEQ)
        for c in cams:
            fs.write("", c.name)
        fs.endWriteStruct()
    for c in cams:
        dist = np.zeros(5)
        dist[: c.dist.size] = c.dist
        intri.write(f"K_{c.name}", np.array(c.K))
        intri.write(f"dist_{c.name}", dist.reshape(1, 5))
        intri.write(f"H_{c.name}", c.height)
        intri.write(f"W_{c.name}", c.width)
        extri.write(f"R_{c.name}", cv2.Rodrigues(np.array(c.R))[0])
        extri.write(f"Rot_{c.name}", np.array(c.R))
        extri.write(f"T_{c.name}", np.array(c.t).reshape(3, 1))
    intri.release()
    extri.release()
    # ... and as EasyMocap's own writer does: %YAML:1.0, CRLF, 2-space indent, quoted names
    crlf = HERE / "easymocap_crlf"
    write_calibration(cams, crlf, "easymocap")
    for name in ("intri.yml", "extri.yml"):
        text = (crlf / name).read_text().replace("\n   ", "\n  ")
        (crlf / name).write_bytes(text.replace("\n", "\r\n").encode())

    def full(d, n):
        return list(np.resize(np.asarray(d, float), n)) if len(d) else [0.0] * n

    panoptic = {
        "calibDataSource": "synthetic",
        "cameras": [
            {
                "name": f"00_0{i}",
                "type": "hd",
                "resolution": [c.width, c.height],
                "panel": 0,
                "node": i,
                "K": c.K.tolist(),
                "distCoef": full(c.dist, 5),
                "R": c.R.tolist(),
                "t": (100 * c.t).reshape(3, 1).tolist(),
            }
            for i, c in enumerate(cams)
        ],
    }
    panoptic["cameras"][2]["type"] = "vga"
    panoptic["cameras"][2]["K"] = json.dumps(cams[2].K.tolist())  # VGA matrices as strings
    (HERE / "panoptic.json").write_text(json.dumps(panoptic, indent=1))
    voxelpose = {
        str(i): {
            "R": c.R.tolist(),
            "T": (1000 * c.center).reshape(3, 1).tolist(),
            "fx": c.K[0, 0],
            "fy": c.K[1, 1],
            "cx": c.K[0, 2],
            "cy": c.K[1, 2],
            "k": [[-0.2], [0.1], [0.0]],
            "p": [[0.001], [-0.002]],
        }
        for i, c in enumerate(cams)
    }
    (HERE / "voxelpose.json").write_text(json.dumps(voxelpose, indent=1))
    fourda = {
        c.name: {
            "K": c.K.reshape(-1).tolist(),
            "RT": np.hstack([c.R, c.t[:, None]]).reshape(-1).tolist(),
            "imgSize": [c.width, c.height],
            "distCoeff": full(c.dist, 5),
        }
        for c in cams
    }
    (HERE / "fourda.json").write_text(json.dumps(fourda, indent=1))


if __name__ == "__main__":
    main()
