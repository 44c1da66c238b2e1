"""The stills mode's mapper: pycolmap's incremental mapper over the verified pairs (PnP of each next
image against the model's tracks, triangulation, local and global BA, retriangulation) with the
tracking camera's intrinsics fixed, and what is read back from its reconstructions."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def map_database(db_path: str | Path, workdir: str | Path, cfg: dict[str, Any]) -> list[Any]:
    """pycolmap's incremental mapper over the database ``match_and_verify`` wrote, the camera's
    intrinsics held fixed: its reconstructions, the most stills first."""
    mo = mapper_options(cfg)
    sparse = Path(workdir) / "sparse"
    sparse.mkdir(exist_ok=True)
    from vbm._pycolmap import pycolmap
    recs = pycolmap.incremental_mapping(str(db_path), str(workdir), str(sparse), mo)
    return sorted(recs.values(), key=lambda r: -r.num_reg_images())


def mapper_options(cfg: dict[str, Any]) -> Any:
    """pycolmap's IncrementalPipelineOptions of the stills mode (``stills:`` keys)."""
    from vbm._pycolmap import pycolmap
    mo = pycolmap.IncrementalPipelineOptions()
    mo.ba_refine_focal_length = False        # the camera is calibrated: COLMAP only poses and triangulates
    mo.ba_refine_principal_point = False
    mo.ba_refine_extra_params = False
    mo.extract_colors = False                # colours from the stills' keypoints (no image files here)
    mo.random_seed = 0
    mo.num_threads = int(cfg["threads"])
    mo.min_model_size = int(cfg["min_model_size"])
    mo.mapper.abs_pose_min_num_inliers = int(cfg["abs_pose_min_inliers"])
    mo.mapper.init_min_num_inliers = int(cfg["init_min_inliers"])
    return mo


def registered_poses(rec: Any, by_name: dict[str, int]) -> dict[int, np.ndarray]:
    """{still: camera-to-world [4,4]} of a pycolmap reconstruction's registered images."""
    return {by_name[im.name]: camera_to_world(im) for im in rec.images.values() if im.has_pose and im.name in by_name}


def camera_to_world(im: Any) -> np.ndarray:
    """Camera-to-world [4,4] of a registered pycolmap image."""
    cw = im.cam_from_world()
    T = np.eye(4)
    T[:3, :3] = cw.rotation.matrix().T
    T[:3, 3] = -T[:3, :3] @ np.asarray(cw.translation)
    return T


def median_depth(rec: Any, im: Any) -> float:
    """Median depth (along the optical axis) of the 3D points a registered image of ``rec`` observes; NaN
    when it observes none."""
    X = np.array([rec.points3D[int(q.point3D_id)].xyz for q in im.points2D if q.has_point3D()]).reshape(-1, 3)
    if not len(X):
        return float("nan")
    cw = im.cam_from_world()
    return float(np.median((cw.rotation.matrix() @ X.T)[2] + cw.translation[2]))

