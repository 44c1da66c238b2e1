"""Bundle adjustment through pycolmap (Ceres): local BA on a covisibility window and global BA.

The map is copied into a throw-away ``pycolmap.Reconstruction`` with one PINHOLE camera in
*undistorted* pixel units (observations are normalised coordinates times f plus c, so the
robust loss scale is in pixels), optimised with a Huber loss, and copied back. Ceres runs
single-threaded so that the result is bit-for-bit reproducible.

A BA is three steps so that it can run beside tracking: ``build_problem`` (reads the map into
plain arrays), ``solve_problem`` (pure: arrays in, arrays out — may run in another process,
since pycolmap's solver holds the GIL), ``apply_solution`` (writes back, rejects outliers).
``BAWorker`` runs ``solve_problem`` in a child process; the tracker always collects the result
at the next keyframe, so the output does not depend on timing.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np

from vbm.slam.map import Map


@dataclass
class BAResult:
    """What one BA did: sizes, cost change and the observations it rejected."""

    n_keyframes: int
    n_fixed: int
    n_points: int
    n_observations: int
    initial_cost: float
    final_cost: float
    n_outliers: int
    n_points_culled: int


@dataclass
class BAProblem:
    """A BA as plain arrays: keyframe poses, points and observations (sent to the worker as .npy arrays)."""

    kfs: np.ndarray          # [K] keyframe ids
    fixed: np.ndarray        # [K] bool: pose held constant
    T_cw: np.ndarray         # [K,4,4]
    pids: np.ndarray         # [P] point ids
    xyz: np.ndarray          # [P,3]
    obs_kf: np.ndarray       # [O] index into kfs
    obs_pt: np.ndarray       # [O] index into pids
    obs_uv: np.ndarray       # [O,2] undistorted pixels
    camera: tuple[float, float, float, float, int, int]   # fx fy cx cy width height
    huber_px: float
    max_iterations: int
    # Ceres stops when an iteration changes the cost by less than this fraction (0: only
    # max_iterations stops it, the local BAs' setting)
    function_tolerance: float = 0.0
    # up to this many images the Schur complement is factored dense (COLMAP's default: 50)
    dense_max_images: int = 50


@dataclass
class BASolution:
    T_cw: np.ndarray
    xyz: np.ndarray
    initial_cost: float
    final_cost: float
    iterations: int = -1     # Ceres' iterations (steps taken; -1 unknown)


def build_problem(m: Map, variable_kfs: list[int], fx: float, fy: float, cx: float, cy: float,
                  width: int, height: int, huber_px: float = 2.0, max_iterations: int = 20,
                  fixed_kfs: list[int] | None = None, min_fixed: int = 1, refraction=None) -> BAProblem | None:
    """Collect the BA of ``variable_kfs``: their points, and as constants the other observers.

    ``refraction`` (a ``vbm.slam.refraction.ExactRefraction``, metric maps behind a flat port)
    corrects each observation at the current estimate so that the BA's residuals are the exact
    flat-port ones (re-linearised at every BA).

    Keyframes outside the set that see those points enter as constant poses (ORB-SLAM's local
    BA, Mur-Artal et al. 2015 §VI-D). If fewer than ``min_fixed`` are constant, the oldest
    variable ones are held fixed to pin the gauge (7 DoF for monocular).
    """
    var = sorted(k for k in set(variable_kfs) if k in m.keyframes)
    if not var:
        return None
    pts = m.local_points(var)
    if len(pts) < 10:
        return None
    observers = {k for p in pts.tolist() for k in m.point_kfs[p]} & set(m.keyframes)
    fixed = sorted((observers - set(var)) | (set(fixed_kfs or []) & set(m.keyframes)))
    var = [k for k in var if k not in fixed]
    if len(fixed) < min_fixed:
        need = min_fixed - len(fixed)
        fixed = sorted(fixed + var[:need])
        var = var[need:]
    if not var:
        return None
    kfs = np.array(sorted(set(var) | set(fixed)), np.int64)
    in_set = np.full(m.n_points, -1, np.int64)
    in_set[pts] = np.arange(len(pts))
    f = np.array([fx, fy])
    c = np.array([cx, cy])
    ok_, opt_, uv_ = [], [], []
    for i, k in enumerate(kfs.tolist()):
        kf = m.keyframes[k]
        j = in_set[kf.pids] if len(kf.pids) else np.zeros(0, np.int64)
        sel = j >= 0
        ok_.append(np.full(int(sel.sum()), i))
        opt_.append(j[sel])
        xn = kf.xn[sel] if refraction is None else refraction.correct_keyframe(kf.T_cw, m.xyz[kf.pids[sel]],
                                                                                kf.xn[sel])
        uv_.append(xn * f + c)
    obs_kf, obs_pt, obs_uv = np.concatenate(ok_), np.concatenate(opt_), np.concatenate(uv_)
    # points need two observations to be constrained
    cnt = np.bincount(obs_pt, minlength=len(pts))
    keep_pt = cnt >= 2
    if keep_pt.sum() < 10:
        return None
    remap = np.cumsum(keep_pt) - 1
    so = keep_pt[obs_pt]
    return BAProblem(kfs, np.isin(kfs, fixed), np.array([m.keyframes[k].T_cw for k in kfs.tolist()]),
                     pts[keep_pt], m.xyz[pts[keep_pt]].copy(), obs_kf[so], remap[obs_pt[so]], obs_uv[so],
                     (fx, fy, cx, cy, width, height), float(huber_px), int(max_iterations))


def solve_problem(pb: BAProblem) -> BASolution:
    """Run pycolmap's bundle adjuster on the problem (no access to the map)."""
    from vbm._pycolmap import pycolmap

    fx, fy, cx, cy, w, h = pb.camera
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=int(w), height=int(h),
                                                    params=[fx, fy, cx, cy], camera_id=1))
    order = np.lexsort((pb.obs_pt, pb.obs_kf))
    okf, opt, ouv = pb.obs_kf[order], pb.obs_pt[order], pb.obs_uv[order]
    starts = np.searchsorted(okf, np.arange(len(pb.kfs)))
    ends = np.searchsorted(okf, np.arange(len(pb.kfs)), side="right")
    p2d = np.arange(len(okf)) - starts[okf]
    for i in range(len(pb.kfs)):
        T = pb.T_cw[i]
        img = pycolmap.Image(name=str(i), keypoints=ouv[starts[i]:ends[i]], camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3]))
    o2 = np.lexsort((okf, opt))
    pt_s, kf_s, p2_s = opt[o2], okf[o2], p2d[o2]
    bounds = np.searchsorted(pt_s, np.arange(len(pb.pids) + 1))
    cid = np.zeros(len(pb.pids), np.int64)
    for j in range(len(pb.pids)):
        tr = pycolmap.Track()
        for a, b in zip(kf_s[bounds[j]:bounds[j + 1]].tolist(), p2_s[bounds[j]:bounds[j + 1]].tolist()):
            tr.add_element(a + 1, b)
        cid[j] = rec.add_point3D(pb.xyz[j], tr)
    cfg = pycolmap.BundleAdjustmentConfig()
    for i in range(len(pb.kfs)):
        cfg.add_image(i + 1)
        if pb.fixed[i]:
            cfg.set_constant_rig_from_world_pose(i + 1)
    cfg.set_constant_cam_intrinsics(1)
    opt_ = pycolmap.BundleAdjustmentOptions()
    opt_.print_summary = False
    opt_.refine_focal_length = False
    opt_.refine_principal_point = False
    opt_.refine_extra_params = False
    opt_.ceres.loss_function_type = pycolmap.LossFunctionType.HUBER
    opt_.ceres.loss_function_scale = pb.huber_px
    so = opt_.ceres.solver_options
    so.num_threads = 1
    so.max_num_iterations = pb.max_iterations
    so.function_tolerance = float(pb.function_tolerance)
    opt_.ceres.max_num_images_direct_dense_cpu_solver = int(pb.dense_max_images)
    opt_.ceres.max_num_images_direct_sparse_cpu_solver = max(int(pb.dense_max_images) + 1,
                                                            opt_.ceres.max_num_images_direct_sparse_cpu_solver)
    summary = pycolmap.create_default_bundle_adjuster(opt_, cfg, rec).solve()
    cs = getattr(summary, "ceres_summary", None)
    T_out = pb.T_cw.copy()
    for i in range(len(pb.kfs)):
        if pb.fixed[i]:
            continue
        cw = rec.image(i + 1).cam_from_world()
        T_out[i, :3, :3] = cw.rotation.matrix()
        T_out[i, :3, 3] = cw.translation
    xyz = np.array([rec.point3D(int(q)).xyz for q in cid.tolist()]).reshape(-1, 3)
    steps = int(getattr(cs, "num_successful_steps", 0)) + int(getattr(cs, "num_unsuccessful_steps", 0))
    return BASolution(T_out, xyz, float(getattr(cs, "initial_cost", np.nan)), float(getattr(cs, "final_cost", np.nan)),
                      steps - 1)     # (Ceres counts the start as a successful step)


def apply_solution(m: Map, pb: BAProblem, sol: BASolution, outlier_px: float, refraction=None) -> BAResult:
    """Write a solution back (keyframes/points that vanished meanwhile are skipped), then reject
    observations whose residual (exact with ``refraction``) exceeds ``outlier_px`` and cull
    points left with < 2 views."""
    for i, k in enumerate(pb.kfs.tolist()):
        if not pb.fixed[i] and k in m.keyframes:
            m.keyframes[k].T_cw = sol.T_cw[i].copy()
    live = m.alive[pb.pids]
    m.xyz[pb.pids[live]] = sol.xyz[live]
    fx, fy, cx, cy = pb.camera[:4]
    f = np.array([fx, fy])
    in_set = np.zeros(m.n_points, bool)
    in_set[pb.pids] = True
    n_out = 0
    for k in pb.kfs.tolist():
        kf = m.keyframes.get(k)
        if kf is None or not len(kf.pids):
            continue
        sel = in_set[kf.pids]
        pk, xk = kf.pids[sel], kf.xn[sel]
        if refraction is not None:
            xk = refraction.correct_keyframe(kf.T_cw, m.xyz[pk], xk)
        P = m.xyz[pk] @ kf.T_cw[:3, :3].T + kf.T_cw[:3, 3]
        z = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.linalg.norm((P[:, :2] / z[:, None] - xk) * f, axis=1)
        # chi² test at σ = 1 px: residual above outlier_px (or behind the camera) is rejected
        bad = ~(err < outlier_px) | ~(z > 0)
        if bad.any():
            m.remove_observation(kf, pk[bad])
            n_out += int(bad.sum())
    nob = np.fromiter((len(m.point_kfs[p]) for p in pb.pids.tolist()), np.int64, len(pb.pids))
    dead = pb.pids[(nob < 2) & m.alive[pb.pids]]
    m.kill_points(dead)
    return BAResult(int((~pb.fixed).sum()), int(pb.fixed.sum()), len(pb.pids), len(pb.obs_kf),
                    sol.initial_cost, sol.final_cost, n_out, len(dead))


def bundle_adjust(m: Map, variable_kfs: list[int], fx: float, fy: float, cx: float, cy: float,
                  width: int, height: int, huber_px: float = 2.0, max_iterations: int = 20,
                  outlier_px: float = 2.45, fixed_kfs: list[int] | None = None,
                  min_fixed: int = 1, refraction=None) -> BAResult | None:
    """Build, solve and apply a BA in this process (see ``build_problem`` for the set-up)."""
    pb = build_problem(m, variable_kfs, fx, fy, cx, cy, width, height, huber_px, max_iterations,
                       fixed_kfs, min_fixed, refraction)
    if pb is None:
        return None
    return apply_solution(m, pb, solve_problem(pb), outlier_px, refraction)


# The worker's wire format: numpy arrays in .npy format (allow_pickle=False) one after another
# on the pipe, led by a message code; nothing executable ever crosses it.
_END, _PROBLEM, _SOLUTION, _ERROR = 0, 1, 2, 3
_PROBLEM_FIELDS = ("kfs", "fixed", "T_cw", "pids", "xyz", "obs_kf", "obs_pt", "obs_uv")


def _write_arrays(f, code: int, arrays: list[np.ndarray]) -> None:
    """One message: its byte length (8 bytes, little-endian), then the .npy arrays (a pipe cannot
    seek, so the arrays are framed in memory first)."""
    import io

    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array([code, len(arrays)], np.int64), allow_pickle=False)
    for a in arrays:
        np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
    data = buf.getvalue()
    f.write(len(data).to_bytes(8, "little"))
    f.write(data)
    f.flush()


def _read_arrays(f) -> tuple[int, list[np.ndarray]]:
    """(code, arrays) of the next message; EOFError when the other side has gone."""
    import io

    size = f.read(8)
    if len(size) < 8:
        raise EOFError("the pipe closed")
    data = f.read(int.from_bytes(size, "little"))
    buf = io.BytesIO(data)
    try:
        head = np.lib.format.read_array(buf, allow_pickle=False)
        return int(head[0]), [np.lib.format.read_array(buf, allow_pickle=False) for _ in range(int(head[1]))]
    except ValueError as err:   # a message cut short: the other side died while writing
        raise EOFError(str(err)) from None


def _send_problem(f, pb: BAProblem) -> None:
    _write_arrays(f, _PROBLEM, [getattr(pb, k) for k in _PROBLEM_FIELDS]
                  + [np.array(pb.camera, np.float64), np.array([pb.huber_px, pb.max_iterations, pb.function_tolerance, pb.dense_max_images],
                                       np.float64)])


def _problem_from(arrays: list[np.ndarray]) -> BAProblem:
    fields = dict(zip(_PROBLEM_FIELDS, arrays))
    cam, (huber, iters, ftol, dense) = arrays[len(_PROBLEM_FIELDS)], arrays[len(_PROBLEM_FIELDS) + 1]
    camera = (float(cam[0]), float(cam[1]), float(cam[2]), float(cam[3]), int(cam[4]), int(cam[5]))
    return BAProblem(**fields, camera=camera, huber_px=float(huber), max_iterations=int(iters),
                     function_tolerance=float(ftol), dense_max_images=int(dense))


def _serve(fd_in: int, fd_out: int) -> None:  # pragma: no cover - runs in the child process
    """Child-process loop: read problems, write solutions, as arrays (an end message or EOF stops it)."""
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's to handle
    # pycolmap now, while the parent sets up and initialises, not when the first local BA waits for it
    import vbm._pycolmap  # noqa: F401
    with os.fdopen(fd_in, "rb") as fin, os.fdopen(fd_out, "wb") as fout:
        while True:
            try:
                code, arrays = _read_arrays(fin)
            except EOFError:
                break
            if code != _PROBLEM:
                break
            try:
                c0 = time.process_time()
                sol = solve_problem(_problem_from(arrays))
                costs = [sol.initial_cost, sol.final_cost, sol.iterations, time.process_time() - c0]
                _write_arrays(fout, _SOLUTION, [sol.T_cw, sol.xyz, np.array(costs, np.float64)])
            except Exception as err:  # report, keep serving
                msg = f"{type(err).__name__}: {err}".encode("utf-8", "replace")
                _write_arrays(fout, _ERROR, [np.frombuffer(msg, np.uint8)])


class BAWorker:
    """``solve_problem`` in a child process (local mapping beside tracking on another core).

    A plain ``python -c`` child on two pipes, not multiprocessing, so that user scripts need no
    ``if __name__ == "__main__"`` guard.
    """

    def __init__(self) -> None:
        r1, w1 = os.pipe()   # parent -> child
        r2, w2 = os.pipe()   # child -> parent
        # SIGINT ignored from the first statement: a Ctrl-C during the child's imports is the parent's too
        code = (f"import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                f"from vbm.slam.optimizer import _serve; _serve({r1}, {w2})")
        self._proc = subprocess.Popen([sys.executable, "-c", code], pass_fds=(r1, w2),
                                      stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        os.close(r1)
        os.close(w2)
        self._out = os.fdopen(w1, "wb")
        self._in = os.fdopen(r2, "rb")
        self.pending: BAProblem | None = None
        self._used = False   # a problem was sent: the child is past its imports (see close)
        self.cpu_s = 0.0     # the child's CPU time in its solves (its process, not this one's)

    def submit(self, pb: BAProblem) -> None:
        if self.pending is not None:
            raise RuntimeError("collect the previous BA first")
        _send_problem(self._out, pb)
        self.pending = pb
        self._used = True

    def collect(self) -> tuple[BAProblem, BASolution] | None:
        """Block until the pending BA is solved; None if nothing was pending."""
        if self.pending is None:
            return None
        pb, self.pending = self.pending, None
        try:
            code, arrays = _read_arrays(self._in)
        except EOFError:
            raise RuntimeError("the bundle-adjustment worker process died") from None
        if code == _ERROR:
            raise RuntimeError(arrays[0].tobytes().decode("utf-8", "replace"))
        T_cw, xyz, costs = arrays   # initial and final cost, Ceres' iterations, the solve's CPU s
        self.cpu_s += float(costs[3])
        return pb, BASolution(T_cw, xyz, float(costs[0]), float(costs[1]), int(costs[2]))

    def solve(self, pb: BAProblem) -> BASolution:
        """``solve_problem(pb)`` in the child, waiting for it (nothing may be pending).

        The same solver on the same arrays, so the same solution to the bit; what it adds is
        that this process's GIL is free meanwhile (pycolmap's solver holds it for the whole
        solve): its other threads (the keyframe images written beside the offline refinement's
        global BA) run on the core the single-threaded BA leaves idle."""
        self.submit(pb)
        got = self.collect()
        assert got is not None
        return got[1]

    def close(self, wait: bool = True) -> None:
        """End the child: an end message, or, if it never got a problem (a run that ended in its set-up,
        bad input), at once: it may still be importing, which would hold the error's exit ~1 s.

        ``wait=False``: the message only; the child's own exit (its interpreter's shutdown, ~50-70
        ms) runs on the other core while the caller writes the run folder, and a later ``close()``
        reaps it (``track_video`` does at its end)."""
        if not self._used and self._proc.poll() is None:
            self._proc.kill()
        try:
            _write_arrays(self._out, _END, [])
            self._out.close()
        except (OSError, ValueError):
            pass
        if not wait:
            return
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._in.close()
