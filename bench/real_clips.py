"""``vbm track`` on the real third-party underwater clips, against an offline COLMAP reconstruction.

The clips in ``../shared/data/real_underwater_clips`` have no ground truth (shared/data README): AQUALOC's
deep-sea clip (968×608 HEVC, 20 frames/s, 80 frames) and the Girona Sparus AUV clip (384×288, ~5 frames/s, 22
frames, with the vehicle's dead-reckoned navigation). The reference is what a user would otherwise run offline:
pycolmap's incremental mapper on the same frames (SIFT, every pair within 20 frames matched, the clip's own
calibration held fixed). vbm's camera centres are aligned to COLMAP's by Sim(3) (Umeyama, as evo) on the frames
both posed; printed: frames posed, ATE RMS in mm of COLMAP's units and in % of its path, the orientation
error over 1 s of frames (alignment-free, median / max, degrees), time. Sparus is compared with its navigation too.
Neither reference is truth: they show whether vbm and an offline SfM agree on real footage.

    .venv/bin/python bench/real_clips.py                 # both clips, vbm with and without the refinement
    .venv/bin/python bench/real_clips.py --no-colmap     # vbm only (against the navigation where there is one)

COLMAP's results are cached in bench/out/real_clips/ (gitignored); ``--rerun-colmap`` makes them again.
"""
from __future__ import annotations

import argparse
import resource
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

CLIPS = REPO.parent / "shared" / "data" / "real_underwater_clips"
CASES = {"aqualoc": ("aqualoc_snippet.mp4", "aqualoc_camera.yaml"),
         "sparus": ("sparus_snippet.mp4", "sparus_camera.yaml")}


def cpu_s() -> float:
    """This process's CPU time plus its finished children's (the BA worker)."""
    own, ch = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + ch.ru_utime + ch.ru_stime


def run_vbm(video: Path, camera: Path, out: Path, refine: bool) -> dict:
    from vbm.io.trajectory import read_trajectory_table
    from vbm.slam import track_video
    if out.exists():
        shutil.rmtree(out)
    t0, c0 = time.perf_counter(), cpu_s()
    res = track_video(video, camera, None if refine else {"refinement": {"enabled": False}}, out)
    wall, cpu = time.perf_counter() - t0, cpu_s() - c0
    t = read_trajectory_table(out / "trajectory.csv")
    ok = t["x"].notna().to_numpy()
    return {"frames": t["frame"].to_numpy(int)[ok], "C": t[["x", "y", "z"]].to_numpy(float)[ok],
            "q": t[["qx", "qy", "qz", "qw"]].to_numpy(float)[ok], "time": t["timestamp"].to_numpy(float)[ok],
            "n": res.n_frames, "maps": int(t["segment"].nunique()), "wall_s": wall, "cpu_s": cpu}


def run_colmap(video: Path, camera: Path, out: Path, rerun: bool) -> dict:
    """COLMAP's camera centres and camera→world rotations per frame index (cached in ``out``)."""
    cache = out / "poses.txt"
    if cache.exists() and not rerun:
        a = np.loadtxt(cache, ndmin=2)
        cpu = float((out / "cpu_s.txt").read_text()) if (out / "cpu_s.txt").exists() else float("nan")
        return {"frames": a[:, 0].astype(int), "C": a[:, 1:4], "q": a[:, 4:8], "cpu_s": cpu}
    import cv2
    from scipy.spatial.transform import Rotation

    from vbm._pycolmap import pycolmap
    from vbm.io.camera_file import load_camera
    from vbm.io.video import FrameReader
    if out.exists():
        shutil.rmtree(out)
    img_dir = out / "images"
    img_dir.mkdir(parents=True)
    n = 0
    for fr in FrameReader(video):
        cv2.imwrite(str(img_dir / f"{fr.index:06d}.png"), fr.image)
        n += 1
    d = load_camera(camera).to_dict()
    if d["model"] != "opencv" or d.get("k3", 0.0):
        raise SystemExit(f"{camera}: this bench gives COLMAP OPENCV cameras (k1 k2 p1 p2) only")
    params = [d["fx"], d["fy"], d["cx"], d["cy"], d["k1"], d["k2"], d["p1"], d["p2"]]
    c0 = cpu_s()
    ro = pycolmap.ImageReaderOptions()
    ro.camera_model = "OPENCV"
    ro.camera_params = ",".join(repr(float(p)) for p in params)
    db = out / "database.db"
    pycolmap.extract_features(db, img_dir, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=ro)
    mo = pycolmap.SequentialPairingOptions()
    mo.overlap = 20
    pycolmap.match_sequential(db, pairing_options=mo)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = False
    opts.ba_refine_extra_params = False
    opts.ba_refine_principal_point = False
    opts.random_seed = 0
    (out / "sparse").mkdir()
    recs = pycolmap.incremental_mapping(db, img_dir, out / "sparse", opts)
    cpu = cpu_s() - c0
    rows = []
    if recs:
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
        for im in rec.images.values():
            if im.has_pose:
                cw = im.cam_from_world()
                R = cw.rotation.matrix()
                rows.append([int(Path(im.name).stem), *(-R.T @ cw.translation), *Rotation.from_matrix(R.T).as_quat()])
    rows.sort()
    a = np.array(rows, float).reshape(-1, 8)
    np.savetxt(cache, a)
    (out / "cpu_s.txt").write_text(f"{cpu:.1f}")
    shutil.rmtree(img_dir)
    return {"frames": a[:, 0].astype(int), "C": a[:, 1:4], "q": a[:, 4:8], "cpu_s": cpu, "n": n}


def navigation(clips: Path, times: np.ndarray) -> dict:
    """Sparus navigation (world→camera poses, ~3 Hz of fresh samples at 10 Hz) at the frames' times."""
    import yaml
    from scipy.spatial.transform import Rotation, Slerp

    from vbm.io.trajectory import read_pose_table
    nav = read_pose_table(clips / "sparus_snippet.csv")      # its world→camera rows, as camera→world poses
    t0 = float(yaml.safe_load((clips / "sparus_time_offset.yaml").read_text())["video"])
    v = np.hstack([nav.positions, nav.quaternions])
    fresh = np.r_[True, np.any(np.diff(v, axis=0) != 0, axis=1)]
    ts = nav.timestamps[fresh] - t0
    C = nav.positions[fresh]
    at = np.clip(times, ts[0], ts[-1])
    return {"C": np.stack([np.interp(at, ts, C[:, k]) for k in range(3)], 1),
            "q": Slerp(ts, Rotation.from_quat(nav.quaternions[fresh]))(at).as_quat()}


def compare(est_C: np.ndarray, est_q: np.ndarray, ref_C: np.ndarray, ref_q: np.ndarray, delta: int) -> dict:
    """Sim(3)-aligned ATE (ref units, % of ref path) and the relative rotation error over ``delta`` frames.

    The rotation error is alignment-free (evo's RPE on rotations): these clips' paths are nearly straight,
    so a Sim(3) fitted to positions leaves the roll about the path barely determined.
    """
    from scipy.spatial.transform import Rotation

    from vbm.geometry.umeyama import umeyama_alignment
    R, t, s = umeyama_alignment(est_C, ref_C, with_scale=True)
    e = np.linalg.norm((s * (R @ est_C.T)).T + t - ref_C, axis=1)
    ate = float(np.sqrt(np.mean(e ** 2)))
    path = float(np.sum(np.linalg.norm(np.diff(ref_C, axis=0), axis=1)))
    qe, qr = Rotation.from_quat(est_q), Rotation.from_quat(ref_q)
    k = max(1, min(delta, len(est_q) - 1))
    d = ((qr[:-k].inv() * qr[k:]).inv() * (qe[:-k].inv() * qe[k:])).magnitude()
    return {"ate": ate, "ate_pct": 100 * ate / path, "path": path, "rot_med": float(np.degrees(np.median(d))),
            "rot_max": float(np.degrees(np.max(d))), "scale": s, "delta": k}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clips", type=Path, default=CLIPS)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "real_clips")
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--rerun-colmap", action="store_true")
    a = ap.parse_args()
    if not a.clips.is_dir():
        raise SystemExit(f"bench/real_clips.py: {a.clips} not found (the shared third-party data)")
    rows = []
    for name in a.cases:
        video, camera = a.clips / CASES[name][0], a.clips / CASES[name][1]
        ref = None if a.no_colmap else run_colmap(video, camera, a.out / name / "colmap", a.rerun_colmap)
        if ref is not None:
            rows.append((name, "COLMAP (offline)", f"{len(ref['frames'])}", "1", "—", "—",
                         f"{ref['cpu_s']:.0f}" if np.isfinite(ref["cpu_s"]) else "cached"))
        for refine in (True, False):
            r = run_vbm(video, camera, a.out / name / ("vbm" if refine else "vbm_norefine"), refine)
            label = "vbm track" + ("" if refine else " --no-refine")
            posed = f"{len(r['frames'])}/{r['n']}"
            delta = max(1, int(round(1.0 / np.median(np.diff(r["time"])))))   # 1 s of frames
            cells = []
            if ref is not None:
                common, ie, ir = np.intersect1d(r["frames"], ref["frames"], return_indices=True)
                c = compare(r["C"][ie], r["q"][ie], ref["C"][ir], ref["q"][ir], delta)
                cells.append(f"vs COLMAP on {len(common)}: {c['ate_pct']:.2f} % ({c['rot_med']:.2f}° / "
                             f"{c['rot_max']:.2f}°)")
            if name == "sparus":
                nav = navigation(a.clips, r["time"])
                c = compare(r["C"], r["q"], nav["C"], nav["q"], delta)
                cells.append(f"vs navigation: {1000 * c['ate']:.1f} mm = {c['ate_pct']:.1f} % of "
                             f"{c['path']:.2f} m ({c['rot_med']:.2f}° / {c['rot_max']:.2f}°)")
            rows.append((name, label, posed, str(r["maps"]), "; ".join(cells) or "—",
                         f"{r['n'] / r['wall_s']:.1f}", f"{r['cpu_s']:.1f}"))
    print("| clip | method | posed | maps | ATE after Sim(3), % of the reference's path (1-s rotation error median / max) "
          "| frames/s end to end | CPU s |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
