"""Joining the stills mode's models where verified matches link them (``merge_all``, off by default:
``stills.merge``): a Sim(3) from their 3D-3D matches, then COLMAP's track merging and global BA,
kept where the joint model still agrees with both parts."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vbm.slam.stills.checks import overlap_misfit
from vbm.slam.stills.mapping import camera_to_world, mapper_options, median_depth


def _point_of(rec: Any, image_id: int) -> np.ndarray:
    """[K] the 3D point id of each keypoint of a registered image of ``rec`` (-1: none)."""
    out = []
    for p in rec.image(image_id).points2D:
        out.append(int(p.point3D_id) if p.has_point3D() else -1)
    return np.array(out, np.int64)


def model_correspondences(a: Any, b: Any, image_ids: list[int],
                          pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """3D-3D correspondences between two reconstructions of the same database: [n,2] (point of
    ``a``, point of ``b``), from the stills both registered (one keypoint triangulated in each) and
    from every verified pair with one still in ``a`` and the other in ``b`` (an inlier match whose
    keypoints are triangulated in their models). ``image_ids[k]``: still k's image id."""
    reg_a, reg_b = set(a.reg_image_ids()), set(b.reg_image_ids())
    pa = {k: _point_of(a, iid) for k, iid in enumerate(image_ids) if iid in reg_a}
    pb = {k: _point_of(b, iid) for k, iid in enumerate(image_ids) if iid in reg_b}
    pairs = []
    for k in set(pa) & set(pb):
        ok = (pa[k] >= 0) & (pb[k] >= 0)
        pairs.append(np.c_[pa[k][ok], pb[k][ok]])
    for (i, j), (ki, kj) in pair_inliers.items():
        for (u, ku), (v, kv) in (((i, ki), (j, kj)), ((j, kj), (i, ki))):
            if u in pa and v in pb:
                x, y = pa[u][ku], pb[v][kv]
                ok = (x >= 0) & (y >= 0)
                pairs.append(np.c_[x[ok], y[ok]])
    if not pairs:
        return np.zeros((0, 2), np.int64)
    return np.unique(np.concatenate(pairs), axis=0)


def merge_models(a: Any, b: Any, db_path: str | Path, image_ids: list[int],
                 pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], mo: Any,
                 cfg: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """Join model ``b`` into ``a`` where verified matches link them: (the joint model or None, a
    record for run.json).

    The Sim(3) a <- b is estimated robustly (LO-RANSAC, ``pycolmap.estimate_sim3d_robust``) from the
    3D-3D correspondences ``model_correspondences`` gives, with an inlier threshold of
    ``merge_max_error`` of ``a``'s median camera-to-point depth; it needs ``merge_min_inliers`` of
    them. ``b``'s stills that ``a`` lacks are then registered in a copy of ``a`` at their mapped
    poses and COLMAP's mapper joins the two as its own models are grown: each such still's
    correspondences triangulated or continued into ``a``'s tracks (``triangulate_image``), tracks
    completed and merged where they reproject within the triangulation's 4 px, and the iterative
    global BA (with its point filtering) over every still (``iterative_global_refinement``).
    """
    from vbm._pycolmap import pycolmap
    rec: dict[str, Any] = {"models": [a.num_reg_images(), b.num_reg_images()]}
    corr = model_correspondences(a, b, image_ids, pair_inliers)
    rec["correspondences"] = int(len(corr))
    min_inl = int(cfg["merge_min_inliers"])
    if len(corr) < min_inl:
        return None, rec
    Xa = np.array([a.points3D[int(p)].xyz for p in corr[:, 0]])
    Xb = np.array([b.points3D[int(p)].xyz for p in corr[:, 1]])
    depths = []
    for iid in a.reg_image_ids():
        d = median_depth(a, a.image(iid))
        if np.isfinite(d):
            depths.append(d)
    ro = pycolmap.RANSACOptions()
    ro.max_error = float(cfg["merge_max_error"]) * float(np.median(depths))
    ro.random_seed = 0
    ro.min_inlier_ratio = 0.05
    sim = pycolmap.estimate_sim3d_robust(Xb, Xa, ro)
    if sim is None:
        return None, rec
    tb = sim["tgt_from_src"] if isinstance(sim, dict) else sim
    res = np.linalg.norm((tb.matrix()[:, :3] @ Xb.T).T + tb.matrix()[:, 3] - Xa, axis=1)
    n_in = int(np.sum(res < ro.max_error))
    rec["sim3_inliers"] = n_in
    if n_in < min_inl:
        return None, rec
    b2 = pycolmap.Reconstruction(b)
    b2.transform(tb)
    db = pycolmap.Database.open(str(db_path))
    cache_opts = pycolmap.DatabaseCacheOptions()
    cache_opts.min_num_matches = int(mo.min_num_matches)
    cache = pycolmap.DatabaseCache.create(db, cache_opts)
    db.close()
    m = pycolmap.Reconstruction(a)
    m.load(cache)                              # the stills the mapper tore down (unregistered in a) back
    reg_a = set(a.reg_image_ids())
    added = []
    for iid in b2.reg_image_ids():
        if iid in reg_a:
            continue
        fid = b2.image(iid).frame_id
        m.frame(fid).rig_from_world = b2.frame(fid).rig_from_world
        m.register_frame(fid)
        added.append(iid)
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(m)
    tri = mo.get_triangulation()
    for iid in added:
        mapper.triangulate_image(tri, iid)
    mapper.complete_and_merge_tracks(tri)
    mapper.iterative_global_refinement(int(mo.ba_global_max_refinements), float(mo.ba_global_max_refinement_change),
                                       mo.get_mapper(), mo.get_global_bundle_adjustment(), tri, False)
    mapper.end_reconstruction(False)
    rec["added_stills"] = len(added)
    return m, rec


def merge_all(models: list[Any], db_path: str | Path, image_ids: list[int],
              pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
              cfg: dict[str, Any]) -> tuple[list[Any], list[dict[str, Any]]]:
    """Join the models (largest first) wherever ``merge_models`` can, the largest first, until no
    pair joins: (the models, largest first; a record per join tried). A join is kept only if the
    joint model still agrees with both of its parts (``overlap_misfit`` of the joint model's poses
    against each part's on that part's stills within ``max_overlap_misfit`` median steps): a Sim(3)
    from wrong 3D-3D matches, or a BA that had to bend one part to fit the other, is undone."""
    models = list(models)
    tried: list[dict[str, Any]] = []
    if not bool(cfg["merge"]) or len(models) < 2:
        return models, tried
    mo = mapper_options(cfg)
    max_mis = float(cfg["max_overlap_misfit"])
    by_id = {iid: k for k, iid in enumerate(image_ids)}
    failed: set[tuple[int, int]] = set()

    def poses(r: Any) -> dict[int, np.ndarray]:
        return {by_id[i]: camera_to_world(r.image(i)) for i in r.reg_image_ids() if i in by_id}
    while True:
        joined = False
        for x in range(len(models)):
            for y in range(x + 1, len(models)):
                key = (id(models[x]), id(models[y]))
                if key in failed:
                    continue
                m, rec = merge_models(models[x], models[y], db_path, image_ids, pair_inliers, mo, cfg)
                if m is not None:
                    pm = poses(m)
                    mis = []
                    for part in (models[x], models[y]):
                        pp = poses(part)
                        shared = sorted(set(pp) & set(pm))
                        try:
                            mis.append(overlap_misfit(np.array([pm[k] for k in shared]),
                                                      np.array([pp[k] for k in shared])))
                        except Exception:
                            mis.append(float("inf"))
                    rec["misfit_steps"] = [round(v, 3) for v in mis]
                    rec["joined"] = bool(max(mis) <= max_mis)
                    if not rec["joined"]:
                        m = None
                else:
                    rec["joined"] = False
                tried.append(rec)
                if m is None:
                    failed.add(key)
                    continue
                models = [mm for k, mm in enumerate(models) if k not in (x, y)] + [m]
                models.sort(key=lambda r: -r.num_reg_images())
                joined = True
                break
            if joined:
                break
        if not joined:
            return models, tried

