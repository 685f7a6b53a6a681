"""``torchtrack init``: the first pose and the subject's body from the first frames' 2D keypoints.

A user has neither the first pose nor a scan of the subject. From the keypoints of frames 0..N−1 in all views
(``pose/<camera>_json/``, OpenPose JSON, pixels of the original frames) this fits, as one robust least-squares
problem (``tracking.bodyfit``), the poses of those frames and the body's segment lengths; it writes
``REC/init_pose.json`` (frame 0's pose, the floor height estimated from the fit) and ``REC/body.json`` (the
subject's body, loadable with ``Rig.load``), both atomically, and returns the figures it prints: the
reprojection error per view (through the lens distortion) and the segment lengths.
"""

from __future__ import annotations

from pathlib import Path

import torch

from torchtrack.core import InputError, atomic_write_json, known_keys


def refine_thickness(source, rig, pose: torch.Tensor, cfg: dict, track_cfg: dict, log=print):
    """The rig with limb thickness fitted to frame 0's working images at ``pose`` (``bodyfit.fit_thickness``)."""
    from torchtrack.data.recording import Recording, appearance_groups, choose_scale
    from torchtrack.rig.body import Body
    from torchtrack.tracking.bodyfit import fit_thickness
    from torchtrack.tracking.tracker import config_from_dict

    rc = cfg.get("recording", {})
    _, region_cfg, colour_cfg = config_from_dict(track_cfg)
    scale = choose_scale(rig, pose, source.cameras, rc, log=lambda *a: None)
    rec = Recording(source, scale, pose.float(), list(rig.param_names), prefetch=0)
    images = rec.frames(0)[None]
    thickness, _ = fit_thickness(rig, rec.cameras, images, pose, region_cfg, colour_cfg,
                                 regroup=lambda r: appearance_groups(r, rc.get("appearance_groups", "rig")),
                                 log=log)
    return rig.with_body(Body(rig.body.lengths, thickness, rig.body.info))


def initialise(root: str | Path, cfg: dict, log=print, track_cfg: dict | None = None) -> dict:
    """Fit and write ``init_pose.json`` and ``body.json`` of a recording (module docstring).

    Args:
        root: the recording folder.  cfg: configs/recording.toml as a dict (sections ``recording``, ``init``).
        track_cfg: configs/track.toml as a dict (default: the file, with ``cfg``'s ``[track]`` on top), whose
            region and colour settings score the limb thickness on frame 0's images.
    Returns: a summary dict (reprojection per view, segment lengths, floor height, keypoint set, frames).
    """
    from torchtrack.camera import CameraSet
    from torchtrack.core import load_config, merge_config
    from torchtrack.data.keypoints import KEYPOINT_SITES, load_keypoints
    from torchtrack.data.recording import open_source, undistort_keypoints
    from torchtrack.rig import Rig
    from torchtrack.rig.body import save_body, segment_lengths_m
    from torchtrack.retrieval.threads import intra_op_threads
    from torchtrack.tracking.bodyfit import fit_body
    from torchtrack.tracking.modalities.keypoints import site_binding

    root = Path(root)
    if track_cfg is None:
        track_cfg = merge_config(load_config(None, "track.toml"), cfg.get("track", {}),
                                 "configs/recording.toml [track]")
    rc = cfg.get("recording", {})
    fit_cfg = _fit_config(cfg.get("init", {}))
    n_init = _whole(rc.get("init_frames", 10), "recording.init_frames", 1)
    need = _whole(rc.get("min_views", 2), "recording.min_views", 2)    # triangulation needs two views
    thickness = rc.get("fit_thickness", True)
    if not isinstance(thickness, bool):
        raise InputError(CONFIG, "recording.fit_thickness", f"expected true or false, got {thickness!r}")
    source = open_source(root, rc.get("up_axis", "z"), rc.get("fps") or None, log=log)
    try:
        missing = [c.name for c, d in zip(source.cameras, source.keypoint_dirs) if d is None]
        if missing:
            raise InputError(str(root / "pose"), None,
                             f"no keypoints for camera(s) {missing}: provide pose/<camera>_json/ with OpenPose JSON "
                             f"files of the first frames (any 2D detector that writes OpenPose JSON, e.g. the one "
                             f"Pose2Sim runs)")
        n = min(n_init, source.n_frames)
        kp = load_keypoints(source.keypoint_dirs, list(range(n)), rc.get("keypoint_set", "auto"))
        # keypoints into the undistorted pixels of the full-resolution pinhole cameras
        uv = torch.from_numpy(kp.uv)
        und = undistort_keypoints(source.cameras, uv)
        conf = torch.from_numpy(kp.conf)
        min_conf = fit_cfg.min_conf
        seen = [(conf[0, c] >= min_conf).sum().item() for c in range(conf.shape[1])]
        views = sum(1 for c in range(conf.shape[1])
                    if all(conf[0, c, kp.sites.index(s)] >= min_conf for s in ("lhip", "rhip"))
                    or all(conf[0, c, kp.sites.index(s)] >= min_conf for s in ("lshoulder", "rshoulder")))
        if views < need:
            raise InputError(kp.files[0][0] or str(root / "pose"), "people[].pose_keypoints_2d",
                             f"keypoints cannot be fitted: the hips or shoulders of frame 0 are seen in {views} "
                             f"view(s) (keypoints per view: {seen}); at least {need} are needed")
        pins = CameraSet([c.pinhole(1.0, c.width, c.height) for c in source.cameras])
        rig = Rig.load(dtype=torch.float64)
        log(f"fitting the first pose and the body to {kp.keypoint_set} keypoints of frames 0..{n - 1} in "
            f"{len(source.cameras)} views")
        try:
            # single-threaded like ``track --threads 1``: torch's thread pool makes these many small operations
            # several times slower on a small shared CPU
            with intra_op_threads(1):
                fit = fit_body(rig, pins, kp.sites, KEYPOINT_SITES, und, conf, fit_cfg)
        except ValueError as e:
            raise InputError(str(root / "pose"), None, f"keypoints cannot be fitted: {e}") from None
        # reprojection through the lens distortion, in pixels of the original frames
        link_idx, local = site_binding(fit.rig, kp.sites, KEYPOINT_SITES)
        X = fit.rig.bound_points(fit.poses, link_idx, local)                      # (F, N, 3)
        per_view = {}
        for c, cam in enumerate(source.cameras):
            d = (cam.project(X) - uv[:, c]).norm(dim=-1)
            use = conf[:, c] >= min_conf
            per_view[cam.name] = {"mean_px": float(d[use].mean()), "median_px": float(d[use].median()),
                                  "keypoints": int(use.sum())}
        for name, v in per_view.items():
            log(f"  {name}: keypoint reprojection mean {v['mean_px']:.1f} px, median {v['median_px']:.1f} px "
                f"({v['keypoints']} keypoints)")
        if thickness:
            with intra_op_threads(1):
                fit.rig = refine_thickness(source, fit.rig, fit.poses[0], cfg, track_cfg, log)
            fit.body = fit.rig.body
        lengths = segment_lengths_m(fit.rig)
        log("  segment lengths (m): " + ", ".join(f"{k} {v:.3f}" for k, v in lengths.items()))
        soles = torch.cat([fit.rig.bound_points(fit.poses, *fit.rig.sole_points(s)) for s in ("left", "right")], 1)
        floor = float(soles[..., 2].min())
        log(f"  floor height {floor:.3f} m (lowest sole point of the fit, along the up axis)")
        summary = {"keypoint_set": kp.keypoint_set, "frames": [0, n], "reprojection": per_view,
                   "segment_lengths_m": lengths, "floor_height": floor, "cameras": [c.name for c in source.cameras],
                   "matching": source.matching, "lm_cost": fit.cost}
        fit.body.info = {"fitted_by": "torchtrack init", **summary}
        save_body(root / "body.json", fit.body, fit.rig)
        atomic_write_json(root / "init_pose.json", {
            "param_names": list(rig.param_names), "pose": fit.poses[0].tolist(), "floor_height": floor,
            "up_axis": rc.get("up_axis", "z"), "source": "torchtrack init (keypoint fit of the body and the first "
                                                          "frames' poses)"})
        log(f"wrote {root / 'init_pose.json'} and {root / 'body.json'}")
        return summary
    finally:
        source.close()


CONFIG = "configs/recording.toml"


def _whole(v, field: str, least: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < least:
        raise InputError(CONFIG, field, f"expected a whole number >= {least}, got {v!r}")
    return v


def _fit_config(ic: dict):
    """``BodyFitConfig`` of the ``[init]`` section; InputError naming the key for an unknown key or a bad value
    (a zero σ would divide by zero, a missing stage would silently skip the body fit)."""
    import dataclasses
    import math

    from torchtrack.tracking.bodyfit import BodyFitConfig
    from torchtrack.tracking.robust import LOSSES

    if not isinstance(ic, dict):
        raise InputError(CONFIG, "init", f"expected a table, got {ic!r}")
    values = known_keys(ic, {f.name for f in dataclasses.fields(BodyFitConfig)}, CONFIG, "init")
    ranges = {"min_conf": (0.0, 1.0, "a number in [0, 1]"), "spine_sigma": (0.0, math.inf, "a number >= 0 (0 = off)")}
    for f in dataclasses.fields(BodyFitConfig):
        if f.name not in values or not isinstance(f.default, float):
            continue
        v = values[f.name]
        lo, hi, want = ranges.get(f.name, (None, math.inf, "a positive number"))
        ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and (
            v > 0 if lo is None else lo <= v <= hi)
        if not ok:
            raise InputError(CONFIG, f"init.{f.name}", f"expected {want}, got {v!r}")
        values[f.name] = float(v)
    if "loss" in values and values["loss"] not in LOSSES:
        raise InputError(CONFIG, "init.loss", f"expected one of {list(LOSSES)}, got {values['loss']!r}")
    if "fit_body" in values and not isinstance(values["fit_body"], bool):
        raise InputError(CONFIG, "init.fit_body", f"expected true or false, got {values['fit_body']!r}")
    if "iterations" in values:
        it = values["iterations"]
        if not isinstance(it, (list, tuple)) or len(it) != 3 or not all(
                isinstance(k, int) and not isinstance(k, bool) and k >= 0 for k in it):
            raise InputError(CONFIG, "init.iterations", f"expected 3 whole numbers >= 0 (root, poses, poses and "
                                                        f"body), got {it!r}")
        values["iterations"] = tuple(it)
    return BodyFitConfig(**values)
