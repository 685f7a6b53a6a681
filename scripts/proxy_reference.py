#!/usr/bin/env python3
"""A proxy 3D reference of the demo recording's joints (4 cameras, 100 frames), to measure a run's error on it.

The recording has no marker ground truth. This diagnostic detects BlazePose-33 keypoints on every frame of every
view with MediaPipe Pose and triangulates them: it is *not* part of torchtrack and never reaches the tracker.
MediaPipe needs numpy < 2, so it runs in a virtualenv of its own (mediapipe 0.10.21 is the last release whose
wheel still carries the legacy ``solutions.pose`` model; no network access to a model hub is needed)::

    python3 -m venv ref_venv
    ref_venv/bin/pip install --no-deps mediapipe==0.10.21
    ref_venv/bin/pip install "numpy<2" opencv-python-headless==4.11.0.86 scipy "protobuf<5" absl-py attrs \
        flatbuffers matplotlib sentencepiece sounddevice
    ref_venv/bin/python scripts/proxy_reference.py --recording examples/pose2sim_demo --out ref
    .venv/bin/python scripts/recording_error.py RUN/iter0 ref/ref3d.npz

Steps:
 1. MediaPipe Pose (model_complexity=1, the highest in the wheel; static_image_mode=False, smooth_landmarks=True)
    on every frame of each video -> OpenPose JSON in OUT/pose_all/camNN_json/camNN_0000KK.json.
 2. Per frame and joint: undistort (cv2.undistortPoints) -> weighted linear DLT over the views with confidence
    >= 0.5 -> robust nonlinear refinement of the reprojection error through the distortion (cv2.projectPoints),
    with a left/right-swap repair per body part and view and outlier views (> 25 px) rejected.
 3. Writes OUT/ref3d.npz (``markers`` (100, 12, 3) m, ``marker_names``, ``reliable``/``markers_reliable``, all 33
    ``joints``) and prints the reports (reprojection per view, flagged joints, bone lengths, ankle heights).
"""
import argparse
import json
import os
import sys
import tomllib

import cv2
import numpy as np
from scipy.optimize import least_squares

DEMO = 'examples/pose2sim_demo'   # --recording
OUTDIR = 'ref'                    # --out
NCAM, NFR, NJ = 4, 100, 33
CONF_MIN = 0.5
FLAG_PX = 15.0
ROBUST_SCALE_PX = 3.0  # soft-L1 f_scale: residuals beyond ~3 px grow only linearly

NAMES = ['nose', 'left_eye_inner', 'left_eye', 'left_eye_outer', 'right_eye_inner', 'right_eye',
         'right_eye_outer', 'left_ear', 'right_ear', 'mouth_left', 'mouth_right', 'left_shoulder',
         'right_shoulder', 'left_elbow', 'right_elbow', 'left_wrist', 'right_wrist', 'left_pinky',
         'right_pinky', 'left_index', 'right_index', 'left_thumb', 'right_thumb', 'left_hip', 'right_hip',
         'left_knee', 'right_knee', 'left_ankle', 'right_ankle', 'left_heel', 'right_heel',
         'left_foot_index', 'right_foot_index']
MARKER_NAMES = ['lshoulder', 'rshoulder', 'lelbow', 'relbow', 'lwrist', 'rwrist',
                'lhip', 'rhip', 'lknee', 'rknee', 'lankle', 'rankle']
MARKER_IDX = [11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28]


def json_path(root, c, f):
    return f'{root}/cam{c:02d}_json/cam{c:02d}_{f:06d}.json'


def load_json(path):
    d = json.load(open(path))
    if not d['people']:
        return np.full((NJ, 3), np.nan)
    return np.array(d['people'][0]['pose_keypoints_2d'], float).reshape(NJ, 3)


# ---------------------------------------------------------------- 1. detection
def detect(force=False):
    import mediapipe as mp
    print(f'mediapipe {mp.__version__}', flush=True)
    root = f'{OUTDIR}/pose_all'
    for c in range(1, NCAM + 1):
        os.makedirs(f'{root}/cam{c:02d}_json', exist_ok=True)
        if not force and all(os.path.exists(json_path(root, c, f)) for f in range(NFR)):
            continue
        cap = cv2.VideoCapture(f'{DEMO}/videos/cam{c:02d}.mp4')
        pose = mp.solutions.pose.Pose(static_image_mode=False, model_complexity=1,
                                      smooth_landmarks=True, enable_segmentation=False,
                                      min_detection_confidence=0.5, min_tracking_confidence=0.5)
        f = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            h, w = img.shape[:2]
            r = pose.process(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
            people = []
            if r.pose_landmarks is not None:
                kp = []
                for l in r.pose_landmarks.landmark:
                    kp += [round(l.x * w, 2), round(l.y * h, 2), round(l.visibility, 2)]
                people.append({'person_id': [-1], 'pose_keypoints_2d': kp, 'face_keypoints_2d': [],
                               'hand_left_keypoints_2d': [], 'hand_right_keypoints_2d': [],
                               'pose_keypoints_3d': [], 'face_keypoints_3d': [],
                               'hand_left_keypoints_3d': [], 'hand_right_keypoints_3d': []})
            json.dump({'version': 1.3, 'people': people}, open(json_path(root, c, f), 'w'))
            f += 1
        pose.close()
        print(f'cam{c:02d}: {f} frames detected', flush=True)
        assert f == NFR, f


# ---------------------------------------------------------------- 2. triangulation
def load_calib():
    cal = tomllib.load(open(f'{DEMO}/calibration/Calib.toml', 'rb'))
    cams = [v for k, v in cal.items() if k != 'metadata']  # file order = cam01..cam04
    out = []
    for v in cams:
        K = np.array(v['matrix'], float)
        dist = np.array(v['distortions'], float)
        rvec = np.array(v['rotation'], float)
        t = np.array(v['translation'], float)
        R = cv2.Rodrigues(rvec)[0]
        out.append(dict(name=v['name'], K=K, dist=dist, rvec=rvec, t=t, R=R,
                        P=np.hstack([R, t[:, None]])))  # normalised-coordinate projection
    return out


def project(cam, X):
    p, _ = cv2.projectPoints(np.asarray(X, float).reshape(-1, 1, 3), cam['rvec'], cam['t'],
                             cam['K'], cam['dist'])
    return p.reshape(-1, 2)


def dlt(Ps, xn, w):
    A = []
    for P, (u, v), wi in zip(Ps, xn, w):
        A.append(wi * (u * P[2] - P[0]))
        A.append(wi * (v * P[2] - P[1]))
    A = np.array(A)
    _, _, Vt = np.linalg.svd(A)
    X = Vt[-1]
    return X[:3] / X[3]


def refine(cams, X0, uv, w):
    def res(X):
        r = []
        for cam, p, wi in zip(cams, uv, w):
            r.append(np.sqrt(wi) * (project(cam, X)[0] - p))
        return np.concatenate(r)
    sol = least_squares(res, X0, loss='soft_l1', f_scale=ROBUST_SCALE_PX, max_nfev=50, method='trf')
    return sol.x


# left/right pairs of BlazePose-33, grouped: MediaPipe sometimes labels a whole view (or one limb group)
# mirror-swapped; we pick, per frame and group, the per-view swap pattern that makes the views agree.
LR_GROUPS = {
    'face': [(1, 4), (2, 5), (3, 6), (7, 8), (9, 10)],
    'arms': [(11, 12), (13, 14), (15, 16), (17, 18), (19, 20), (21, 22)],
    'legs': [(23, 24), (25, 26), (27, 28), (29, 30), (31, 32)],
}
OUTLIER_PX = 25.0   # views farther than this from the consensus point are not used for it (RANSAC inlier threshold)


def undistort_all(cams, kp):
    xn = np.full(kp.shape[:3] + (2,), np.nan)
    for c, cam in enumerate(cams):
        pts = kp[c, :, :, :2].reshape(-1, 1, 2)
        good = np.isfinite(pts[:, 0, 0])
        und = np.full((pts.shape[0], 2), np.nan)
        und[good] = cv2.undistortPoints(pts[good], cam['K'], cam['dist']).reshape(-1, 2)
        xn[c] = und.reshape(kp.shape[1], kp.shape[2], 2)
    return xn


def fix_lr_swaps(cams, kp):
    """Returns kp with left/right labels swapped where that makes the views agree, and the swap
    table swaps[f, group, cam] (bool)."""
    import itertools
    kp = kp.copy()
    xn = undistort_all(cams, kp)
    groups = list(LR_GROUPS.values())
    swaps = np.zeros((kp.shape[1], len(groups), NCAM), bool)
    combos = [np.array(b, bool) for b in itertools.product([0, 1], repeat=NCAM)]
    prev = [np.zeros(NCAM, bool) for _ in groups]
    for f in range(kp.shape[1]):
        for g, pairs in enumerate(groups):
            scores = []
            for sw in combos:
                errs = []
                for a, b in pairs:
                    for j, jo in ((a, b), (b, a)):
                        src = np.where(sw, jo, j)  # per view: which detected joint plays joint j
                        conf = kp[np.arange(NCAM), f, src, 2]
                        sel = np.where(np.isfinite(conf) & (conf >= CONF_MIN))[0]
                        if len(sel) < 3:
                            continue
                        X = dlt([cams[c]['P'] for c in sel], xn[sel, f, src[sel]], conf[sel])
                        for c in sel:
                            errs.append(np.linalg.norm(project(cams[c], X)[0] - kp[c, f, src[c], :2]))
                scores.append(np.median(errs) if errs else np.inf)
            scores = np.array(scores)
            best = scores.min()
            cand = [i for i in range(len(combos)) if scores[i] <= best * 1.0001]
            # ties (a pattern and its complement score the same): fewest swapped views, then closest to last frame
            cand.sort(key=lambda i: (combos[i].sum(), (combos[i] != prev[g]).sum()))
            sw = combos[cand[0]]
            prev[g] = sw
            swaps[f, g] = sw
            for c in np.where(sw)[0]:
                for a, b in pairs:
                    kp[c, f, [a, b]] = kp[c, f, [b, a]]
    return kp, swaps


def robust_point(cams, xn, kp, sel):
    """xn (NCAM,2) normalised, kp (NCAM,3) pixels+conf, sel: candidate views (conf >= CONF_MIN).
    RANSAC over the views: every pair (and the full set) gives a DLT hypothesis; the one with the most
    inlier views (reprojection <= OUTLIER_PX), then the smallest summed inlier error, wins; then robust
    refinement on its inliers, inliers re-evaluated once. Returns (used views, X)."""
    import itertools

    def errs(X, views):
        return np.array([np.linalg.norm(project(cams[c], X)[0] - kp[c, :2]) for c in views])

    hyps = [np.array(p) for p in itertools.combinations(sel, 2)] + ([sel] if len(sel) > 2 else [])
    best = None
    for h in hyps:
        X = dlt([cams[c]['P'] for c in h], xn[h], kp[h, 2])
        e = errs(X, sel)
        inl = sel[e <= OUTLIER_PX]
        key = (len(inl), -np.sum(np.minimum(e, OUTLIER_PX)))
        if best is None or key > best[0]:
            best = (key, inl if len(inl) >= 2 else h)
    inl = best[1]
    for _ in range(2):
        X0 = dlt([cams[c]['P'] for c in inl], xn[inl], kp[inl, 2])
        X = refine([cams[c] for c in inl], X0, kp[inl, :2], kp[inl, 2])
        e = errs(X, sel)
        new = sel[e <= OUTLIER_PX]
        if len(new) < 2 or np.array_equal(new, inl):
            break
        inl = new
    return inl, X


COLLIDE_M = 0.06  # a left and right limb joint closer than this in 3D: one view set collapsed both onto one limb
LIMB_PAIRS = [(13, 14), (15, 16), (17, 18), (19, 20), (21, 22), (25, 26), (27, 28), (29, 30), (31, 32)]


def reliability(joints, reproj, used, kp):
    """reliable (NFR,NJ) bool and reason codes: 0 ok, 1 not triangulated, 2 split consensus (only two
    views agree and a confident view disagrees), 3 left/right collision (< COLLIDE_M from the opposite
    joint and supported by fewer views than it)."""
    conf = kp[..., 2].transpose(1, 2, 0)
    confident = np.isfinite(conf) & (conf >= CONF_MIN)
    nused = used.sum(2)
    why = np.zeros((NFR, NJ), int)
    why[(nused == 2) & ((confident & ~used).sum(2) > 0)] = 2
    for a, b in LIMB_PAIRS:
        d = np.linalg.norm(joints[:, a] - joints[:, b], axis=1)
        hit = d < COLLIDE_M
        why[hit & (nused[:, a] <= nused[:, b]), a] = np.where(why[hit & (nused[:, a] <= nused[:, b]), a] == 0, 3,
                                                              why[hit & (nused[:, a] <= nused[:, b]), a])
        why[hit & (nused[:, b] <= nused[:, a]), b] = np.where(why[hit & (nused[:, b] <= nused[:, a]), b] == 0, 3,
                                                              why[hit & (nused[:, b] <= nused[:, a]), b])
    why[np.isnan(joints[..., 0])] = 1
    return why == 0, why


def triangulate(cams, kp):
    """kp: (NCAM, NFR, NJ, 3) pixels+conf -> joints (NFR,NJ,3), reproj (NFR,NJ,NCAM), used (NFR,NJ,NCAM)"""
    xn = undistort_all(cams, kp)
    joints = np.full((NFR, NJ, 3), np.nan)
    reproj = np.full((NFR, NJ, NCAM), np.nan)
    used = np.zeros((NFR, NJ, NCAM), bool)
    for f in range(NFR):
        for j in range(NJ):
            conf = kp[:, f, j, 2]
            sel = np.where(np.isfinite(conf) & (conf >= CONF_MIN))[0]
            if len(sel) < 2:
                continue
            sel, X = robust_point(cams, xn[:, f, j], kp[:, f, j], sel)
            joints[f, j] = X
            used[f, j, sel] = True
            for c in range(NCAM):
                if np.isfinite(kp[c, f, j, 0]):
                    reproj[f, j, c] = np.linalg.norm(project(cams[c], X)[0] - kp[c, f, j, :2])
    return joints, reproj, used


# ---------------------------------------------------------------- 3. reports
def main():
    global DEMO, OUTDIR
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--recording', default=DEMO, help='the demo recording folder')
    ap.add_argument('--out', default=OUTDIR, help='output folder (pose_all/, ref3d.npz)')
    ap.add_argument('--redetect', action='store_true', help='run MediaPipe again even if pose_all/ exists')
    args = ap.parse_args()
    DEMO, OUTDIR = args.recording, args.out
    os.makedirs(OUTDIR, exist_ok=True)
    detect(force=args.redetect)

    kp = np.array([[load_json(json_path(f'{OUTDIR}/pose_all', c, f)) for f in range(NFR)]
                   for c in range(1, NCAM + 1)])  # (4,100,33,3)

    print('\n== detections vs given frames 0-9 (pixel distance, all 33 keypoints) ==')
    for c in range(1, NCAM + 1):
        g = np.array([load_json(json_path(f'{DEMO}/pose', c, f)) for f in range(10)])
        d = np.linalg.norm(kp[c - 1, :10, :, :2] - g[:, :, :2], axis=2)
        dm = d[:, MARKER_IDX]
        per_frame = ' '.join(f'{x:.1f}' for x in d.mean(1))
        print(f'cam{c:02d}: mean {np.nanmean(d):.2f} px, median {np.nanmedian(d):.2f}, max {np.nanmax(d):.1f}; '
              f'12 markers mean {np.nanmean(dm):.2f}; |dconf| mean {np.nanmean(abs(kp[c-1,:10,:,2]-g[:,:,2])):.3f}; '
              f'per-frame mean: {per_frame}')

    cams = load_calib()
    kp_raw = kp
    kp, swaps = fix_lr_swaps(cams, kp_raw)
    print('\n== left/right label swaps applied (frames per group and camera) ==')
    for g, name in enumerate(LR_GROUPS):
        print(f'{name:5s} ' + '  '.join(f'cam{c + 1:02d}: {swaps[:, g, c].sum():3d} '
                                        f'[{",".join(str(f) for f in np.where(swaps[:, g, c])[0])}]'
                                        for c in range(NCAM)))
    joints, reproj, used = triangulate(cams, kp)
    reliable, why = reliability(joints, reproj, used, kp)
    rp_used = np.where(used, reproj, np.nan)

    # extra: a zero-lag low-pass (Butterworth 4th order, 6 Hz at 60 fps, as Pose2Sim filters by default)
    from scipy.signal import butter, filtfilt
    bb, aa = butter(4, 6.0 / (60.0 / 2))
    joints_filt = np.full_like(joints, np.nan)
    for j in range(NJ):
        ok = np.isfinite(joints[:, j, 0])
        if ok.sum() > 15:
            t = np.arange(NFR)
            filled = np.stack([np.interp(t, t[ok], joints[ok, j, k]) for k in range(3)], 1)
            joints_filt[:, j] = filtfilt(bb, aa, filled, axis=0)
            joints_filt[~ok, j] = np.nan

    np.savez(f'{OUTDIR}/ref3d.npz', joints=joints, joints_filt=joints_filt, reliable=reliable,
             unreliable_reason=why, markers_reliable=reliable[:, MARKER_IDX],
             markers_filt=joints_filt[:, MARKER_IDX], reproj_px=reproj, used=used,
             names=np.array(NAMES), markers=joints[:, MARKER_IDX], marker_names=np.array(MARKER_NAMES),
             marker_idx=np.array(MARKER_IDX), kp2d=kp.transpose(1, 2, 0, 3),
             kp2d_raw=kp_raw.transpose(1, 2, 0, 3), lr_swaps=swaps, lr_groups=np.array(list(LR_GROUPS)))

    print('\n== reprojection error (px), mean over frames, used views only  [n used frames] ==')
    print(f'{"joint":18s}' + ''.join(f'{"cam%02d" % (c + 1):>14s}' for c in range(NCAM)) + f'{"all":>8s}{"max":>8s}')
    for j in range(NJ):
        row = f'{j:2d} {NAMES[j]:15s}'
        for c in range(NCAM):
            n = used[:, j, c].sum()
            row += f'{np.nanmean(rp_used[:, j, c]) if n else np.nan:9.2f} [{n:3d}]'
        row += f'{np.nanmean(rp_used[:, j]):8.2f}{np.nanmax(rp_used[:, j]):8.1f}'
        print(row)
    print(f'{"ALL":18s}' + ''.join(f'{np.nanmean(rp_used[:, :, c]):9.2f}      ' for c in range(NCAM)))
    print(f'{"12 MARKERS":18s}' + ''.join(f'{np.nanmean(rp_used[:, MARKER_IDX, c]):9.2f}      ' for c in range(NCAM)))
    lowc = ~(kp[..., 2] >= CONF_MIN).transpose(1, 2, 0)  # (NFR,NJ,NCAM)
    print(f'not triangulated (joint-frames): {np.isnan(joints[..., 0]).sum()} of {NFR * NJ}; '
          f'views not used: {(~used).sum()} of {used.size} '
          f'({lowc.sum()} conf<{CONF_MIN}, {(~used & ~lowc).sum()} RANSAC outliers >{OUTLIER_PX} px); '
          f'for the 12 markers: {lowc[:, MARKER_IDX].sum()} low-conf, {(~used & ~lowc)[:, MARKER_IDX].sum()} outliers '
          f'of {NFR * 12 * NCAM}')
    nv = used.sum(2)
    print('views used per joint-frame (12 markers): ' +
          ', '.join(f'{k} views: {(nv[:, MARKER_IDX] == k).sum()}' for k in range(NCAM + 1)))
    print(f'\n== flagged: reprojection > {FLAG_PX} px in some used view ==')
    bad = np.nanmax(np.where(used, reproj, -1), axis=2) > FLAG_PX
    def ranges(fr):
        out, i = [], 0
        while i < len(fr):
            k = i
            while k + 1 < len(fr) and fr[k + 1] == fr[k] + 1:
                k += 1
            out.append(f'{fr[i]}' if k == i else f'{fr[i]}-{fr[k]}')
            i = k + 1
        return ','.join(out)
    for j in range(NJ):
        fr = np.where(bad[:, j])[0]
        if len(fr):
            wc = np.bincount(np.nanargmax(np.where(used[fr, j], reproj[fr, j], -1), axis=1), minlength=NCAM)
            print(f'{j:2d} {NAMES[j]:17s} {len(fr):3d} frames, worst view count cam01..04 {wc.tolist()}, '
                  f'max {np.nanmax(rp_used[fr, j]):.0f} px: {ranges(fr)}')
    fb = bad.sum(1)
    print('flagged joints per frame (frames with any):',
          ' '.join(f'{f}:{fb[f]}' for f in range(NFR) if fb[f]))
    print(f'flagged for the 12 markers: {bad[:, MARKER_IDX].sum()} joint-frames of {NFR * 12}')

    print('\n== reliability (reason: 1 not triangulated, 2 split consensus, 3 L/R collision) ==')
    for j in MARKER_IDX:
        fr = np.where(~reliable[:, j])[0]
        print(f'{NAMES[j]:15s} unreliable {len(fr):3d} frames: ' +
              ' '.join(f'{f}:{why[f, j]}' for f in fr))
    print(f'12 markers: {(~reliable[:, MARKER_IDX]).sum()} unreliable joint-frames of {NFR * 12}; '
          f'frames with all 12 reliable: {reliable[:, MARKER_IDX].all(1).sum()}')
    rpr = np.where(used & reliable[..., None], reproj, np.nan)
    print('reprojection (px) of the 12 markers over reliable joint-frames, per camera: ' +
          '  '.join(f'cam{c + 1:02d} mean {np.nanmean(rpr[:, MARKER_IDX, c]):.2f} median {np.nanmedian(rpr[:, MARKER_IDX, c]):.2f}'
                    for c in range(NCAM)))

    print('\n== bone lengths (m) over frames ==')
    bones = [('L thigh', 23, 25), ('R thigh', 24, 26), ('L shank', 25, 27), ('R shank', 26, 28),
             ('L upper arm', 11, 13), ('R upper arm', 12, 14), ('L forearm', 13, 15), ('R forearm', 14, 16),
             ('shoulder width', 11, 12), ('hip width', 23, 24)]
    for name, a, b in bones:
        L = np.linalg.norm(joints[:, a] - joints[:, b], axis=1)
        Lf = np.linalg.norm(joints_filt[:, a] - joints_filt[:, b], axis=1)
        print(f'{name:15s} mean {np.nanmean(L):.4f}  std {np.nanstd(L) * 1000:5.1f} mm  '
              f'min {np.nanmin(L):.4f}  max {np.nanmax(L):.4f}  n={np.isfinite(L).sum()}   '
              f'| filtered: mean {np.nanmean(Lf):.4f} std {np.nanstd(Lf) * 1000:5.1f} mm')
        ok = reliable[:, a] & reliable[:, b]
        print(f'{"":15s} reliable frames only (n={ok.sum()}): mean {np.mean(L[ok]):.4f} std {np.std(L[ok]) * 1000:5.1f} mm  '
              f'min {np.min(L[ok]):.4f}  max {np.max(L[ok]):.4f}')
    print('\n== per-frame 3D jitter of the 12 markers: RMS distance raw - 6 Hz filtered (mm) ==')
    dj = np.linalg.norm(joints - joints_filt, axis=2)
    print('  '.join(f'{MARKER_NAMES[i]} {np.sqrt(np.nanmean(dj[:, j] ** 2)) * 1000:.1f}'
                    for i, j in enumerate(MARKER_IDX)))

    print('\n== ankle / foot heights z (m) ==')
    for name, j in [('left_ankle', 27), ('right_ankle', 28), ('left_heel', 29), ('right_heel', 30),
                    ('left_foot_index', 31), ('right_foot_index', 32)]:
        z = joints[:, j, 2]
        print(f'{name:16s} min {np.nanmin(z):.4f} (frame {np.nanargmin(z)})  median {np.nanmedian(z):.4f}  '
              f'max {np.nanmax(z):.4f} (frame {np.nanargmax(z)})')
    zl, zr = joints[:, 27, 2], joints[:, 28, 2]
    print('lowest ankle per frame (every 5th):',
          ' '.join(f'{f}:{np.nanmin([zl[f], zr[f]]):.3f}' for f in range(0, NFR, 5)))
    print('L ankle z every 5th:', ' '.join(f'{zl[f]:.3f}' for f in range(0, NFR, 5)))
    print('R ankle z every 5th:', ' '.join(f'{zr[f]:.3f}' for f in range(0, NFR, 5)))


if __name__ == '__main__':
    main()
