"""2D body keypoints as detectors write them for Pose2Sim (OpenPose JSON), and their map onto the rig.

A keypoint file ``pose/<camera>_json/<anything>_<frame>.json`` holds ``{"people": [{"pose_keypoints_2d": [x0,
y0, c0, x1, y1, c1, ...]}, ...]}`` in pixels of the camera's original (distorted) image; c is the detector's
confidence (0 = not detected). The keypoint set is told by the number of keypoints: BlazePose 33 (MediaPipe
Pose), HALPE 26, OpenPose BODY_25, COCO 17.

``KEYPOINT_SITES`` places each keypoint on the rig: a link and an offset in the bundled rig's link frame
(DeepMimic frames: x forward, y along the bone towards the parent / up the spine, z to the right). Joint
centres sit at link origins; face and foot keypoints at offsets on the head and foot that scale with the body
(``torchtrack.rig.body``). A detector's hip keypoints are not the anatomical joint centres; the fit weighs them
like the others.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from torchtrack.core import InputError

# site -> (link, offset in the link frame of the bundled rig, metres)
KEYPOINT_SITES: dict[str, tuple[str, tuple[float, float, float]]] = {
    # face points above the neck joint (at shoulder height): ears ~0.18 m up and 0.15 m apart, eyes a little
    # higher and 6.4 cm apart, the nose tip lower and forward
    "nose": ("neck", (0.10, 0.165, 0.0)),
    "reye": ("neck", (0.085, 0.195, 0.032)), "leye": ("neck", (0.085, 0.195, -0.032)),
    "rear": ("neck", (0.0, 0.18, 0.075)), "lear": ("neck", (0.0, 0.18, -0.075)),
    "rshoulder": ("right_shoulder", (0.0, 0.0, 0.0)), "lshoulder": ("left_shoulder", (0.0, 0.0, 0.0)),
    "relbow": ("right_elbow", (0.0, 0.0, 0.0)), "lelbow": ("left_elbow", (0.0, 0.0, 0.0)),
    "rwrist": ("right_wrist", (0.0, 0.0, 0.0)), "lwrist": ("left_wrist", (0.0, 0.0, 0.0)),
    "rhip": ("right_hip", (0.0, 0.0, 0.0)), "lhip": ("left_hip", (0.0, 0.0, 0.0)),
    "rknee": ("right_knee", (0.0, 0.0, 0.0)), "lknee": ("left_knee", (0.0, 0.0, 0.0)),
    "rankle": ("right_ankle", (0.0, 0.0, 0.0)), "lankle": ("left_ankle", (0.0, 0.0, 0.0)),
    "rheel": ("right_ankle", (-0.035, -0.04, 0.0)), "lheel": ("left_ankle", (-0.035, -0.04, 0.0)),
    "rtoe": ("right_ankle", (0.13, -0.035, 0.0)), "ltoe": ("left_ankle", (0.13, -0.035, 0.0)),
}

# keypoint set -> (number of keypoints, {keypoint index: site})
KEYPOINT_SETS: dict[str, tuple[int, dict[int, str]]] = {
    "blazepose33": (33, {0: "nose", 2: "leye", 5: "reye", 7: "lear", 8: "rear", 11: "lshoulder", 12: "rshoulder",
                         13: "lelbow", 14: "relbow", 15: "lwrist", 16: "rwrist", 23: "lhip", 24: "rhip",
                         25: "lknee", 26: "rknee", 27: "lankle", 28: "rankle", 29: "lheel", 30: "rheel",
                         31: "ltoe", 32: "rtoe"}),
    "halpe26": (26, {0: "nose", 1: "leye", 2: "reye", 3: "lear", 4: "rear", 5: "lshoulder", 6: "rshoulder",
                     7: "lelbow", 8: "relbow", 9: "lwrist", 10: "rwrist", 11: "lhip", 12: "rhip", 13: "lknee",
                     14: "rknee", 15: "lankle", 16: "rankle", 20: "ltoe", 21: "rtoe", 24: "lheel", 25: "rheel"}),
    "body25": (25, {0: "nose", 2: "rshoulder", 3: "relbow", 4: "rwrist", 5: "lshoulder", 6: "lelbow",
                    7: "lwrist", 9: "rhip", 10: "rknee", 11: "rankle", 12: "lhip", 13: "lknee", 14: "lankle",
                    15: "reye", 16: "leye", 17: "rear", 18: "lear", 19: "ltoe", 21: "lheel", 22: "rtoe",
                    24: "rheel"}),
    "coco17": (17, {0: "nose", 1: "leye", 2: "reye", 3: "lear", 4: "rear", 5: "lshoulder", 6: "rshoulder",
                    7: "lelbow", 8: "relbow", 9: "lwrist", 10: "rwrist", 11: "lhip", 12: "rhip", 13: "lknee",
                    14: "rknee", 15: "lankle", 16: "rankle"}),
}
SETS_BY_COUNT = {n: name for name, (n, _) in KEYPOINT_SETS.items()}
SITE_NAMES: tuple[str, ...] = tuple(KEYPOINT_SITES)
_FRAME_NUMBER = re.compile(r"(\d+)(?=\D*\.json$)")


@dataclass
class Keypoints:
    """Keypoints of C cameras over F frames, mapped to the rig's sites.

    Attributes:
        uv: (F, C, N, 2) float64 pixels of the original images (N = len(sites)); NaN where missing.
        conf: (F, C, N) float64 confidence in [0, 1]; 0 where missing.
        sites: the N site names (``KEYPOINT_SITES`` keys), in the order of the last axis.
        frames: the F frame numbers.  keypoint_set: e.g. "blazepose33".  files: (F, C) source paths.
    """

    uv: np.ndarray
    conf: np.ndarray
    sites: tuple[str, ...]
    frames: list[int]
    keypoint_set: str
    files: list[list[str]]


def read_openpose_json(path: str | os.PathLike) -> np.ndarray | None:
    """The keypoints (K, 3) [x, y, confidence] of the most confident person in an OpenPose JSON file, or None
    when the file lists no person. InputError for a file that is not such JSON."""
    src = str(path)
    try:
        doc = json.loads(Path(path).read_text())
    except OSError as e:
        raise InputError(src, None, f"cannot read keypoint file: {e.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(src, None, f"not JSON ({e}); expected OpenPose JSON with people[].pose_keypoints_2d") \
            from None
    if not isinstance(doc, dict) or not isinstance(doc.get("people"), list):
        raise InputError(src, "people", "missing; expected OpenPose JSON {\"people\": [{\"pose_keypoints_2d\": "
                                        "[x, y, c, ...]}]}")
    best, best_score = None, -1.0
    for i, person in enumerate(doc["people"]):
        kp = person.get("pose_keypoints_2d") if isinstance(person, dict) else None
        if not isinstance(kp, list) or not kp or len(kp) % 3 != 0:
            raise InputError(src, f"people[{i}].pose_keypoints_2d",
                             "expected a list of x, y, confidence triples")
        try:
            arr = np.asarray(kp, dtype=np.float64).reshape(-1, 3)
        except (TypeError, ValueError):
            raise InputError(src, f"people[{i}].pose_keypoints_2d", "expected numbers") from None
        if not np.isfinite(arr).all():
            raise InputError(src, f"people[{i}].pose_keypoints_2d", "contains NaN or infinite values")
        score = float(arr[:, 2].clip(0, 1).sum())
        if score > best_score:
            best, best_score = arr, score
    return best


def keypoint_files(folder: Path) -> dict[int, Path]:
    """``{frame: path}`` of the JSON files in a ``<camera>_json`` folder (frame = the last number in the name)."""
    out = {}
    for p in sorted(folder.glob("*.json")):
        m = _FRAME_NUMBER.search(p.name)
        if m:
            out[int(m.group(1))] = p
    return out


def find_keypoint_folder(pose_dir: Path, camera: str, video_stem: str) -> Path | None:
    """The keypoint folder of a camera under ``pose/``: ``<video stem>_json``, ``<camera>_json``, ``<stem>``
    or ``<camera>``, first that exists."""
    for name in (f"{video_stem}_json", f"{camera}_json", video_stem, camera):
        if (pose_dir / name).is_dir():
            return pose_dir / name
    return None


def load_keypoints(folders: Sequence[Path], frames: Sequence[int], keypoint_set: str = "auto",
                   missing_ok: bool = False) -> Keypoints:
    """Read the keypoints of ``frames`` for every camera's folder (same order as the cameras).

    A frame whose file is missing, or lists no person, counts as undetected in that view. The set is told by
    the keypoint count (``keypoint_set="auto"``) and must be the same in every file. InputError when a folder
    has none of the frames (unless ``missing_ok``: then they are all undetected), a file is malformed, or the
    count matches no known set.
    """
    C, F = len(folders), len(frames)
    sites = SITE_NAMES
    uv = np.full((F, C, len(sites), 2), np.nan)
    conf = np.zeros((F, C, len(sites)))
    files = [["" for _ in range(C)] for _ in range(F)]
    found_set = None if keypoint_set == "auto" else keypoint_set
    if found_set is not None and found_set not in KEYPOINT_SETS:
        raise InputError("configs/recording.toml", "recording.keypoint_set",
                         f"unknown keypoint set {found_set!r}; expected 'auto' or one of {sorted(KEYPOINT_SETS)}")
    for c, folder in enumerate(folders):
        available = keypoint_files(folder)
        hits = [f for f in frames if f in available]
        if not hits and not missing_ok:
            raise InputError(str(folder), None, f"no keypoint file for frames {frames[0]}..{frames[-1]} (expected "
                                                f"OpenPose JSON files named like <camera>_{frames[0]:06d}.json)")
        for i, f in enumerate(frames):
            if f not in available:
                continue
            path = available[f]
            files[i][c] = str(path)
            kp = read_openpose_json(path)
            if kp is None:
                continue
            name = SETS_BY_COUNT.get(len(kp))
            if name is None:
                raise InputError(str(path), "people[].pose_keypoints_2d",
                                 f"{len(kp)} keypoints match no known set (BlazePose 33, HALPE 26, BODY_25 "
                                 f"25, COCO 17)")
            if found_set is None:
                found_set = name
            if name != found_set:
                raise InputError(str(path), "people[].pose_keypoints_2d",
                                 f"{len(kp)} keypoints ({name}) but the set is {found_set}")
            for k, site in KEYPOINT_SETS[name][1].items():
                x, y, cf = kp[k]
                if cf > 0:
                    j = sites.index(site)
                    uv[i, c, j] = (x, y)
                    conf[i, c, j] = min(float(cf), 1.0)
    if found_set is None and missing_ok:
        found_set = keypoint_set
    if found_set is None:
        raise InputError(str(folders[0].parent), None, f"no person detected in any keypoint file of frames "
                                                       f"{frames[0]}..{frames[-1]}")
    return Keypoints(uv=uv, conf=conf, sites=sites, frames=list(frames), keypoint_set=found_set, files=files)
