"""The stills mode's models in metres where the user gave the scale (``--altitude``, ``--scale-markers``).

The mapper's models are monocular: each in its own arbitrary units. Tracking makes a map metric at
its initialisation (``SlamSystem._create_initial_map``): with ``--altitude`` the first keyframe's
median point depth is set to the altitude (behind a flat port, from the central model's centre:
altitude − ``axial_offset_m``); with ``--scale-markers`` the fiducials' sizes fix it, and after
tracking every keyframe that saw a fiducial sets it again (``SlamSystem.set_final_marker_scale``:
``vbm.slam.marker_scale.map_scale`` over the map's final poses). A model of the stills mode is
scaled the same way (``scale_models``): with an altitude, so that its first still in time (the
still it starts from, as tracking's first keyframe) has that median depth; with markers, by
``map_scale`` over every still of the model that saw a fiducial (detected on each still in
``features.still_features``). A model without fiducials seen in three of its stills stays in
arbitrary units, and run.json's ``scale`` says so (``scale_info``).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from vbm.slam.stills.features import StillsFeatures
from vbm.slam.stills.mapping import camera_to_world, median_depth
from vbm.slam.stills.matching import still_name


def scale_models(models: list[Any], stills: list[StillsFeatures], fe: Any, altitude_depth: float | None,
                 markers: bool) -> list[dict[str, Any]]:
    """Scale each pycolmap reconstruction of ``models`` (in place) to metres where it can be:
    ``altitude_depth`` (m, the altitude less the flat port's axial offset) is its first still's
    median point depth, or with ``markers`` its stills' fiducials (``StillsFeatures.fiducials``)
    give it (``map_scale``, normalised by ``fe.normalize``). Returns one record a model (``model``:
    its rank, largest first; ``metres_per_unit`` or ``without_markers``), for run.json."""
    from vbm._pycolmap import pycolmap
    from vbm.slam.marker_scale import map_scale

    if altitude_depth is None and not markers:
        return []
    by_name = {still_name(s.index): k for k, s in enumerate(stills)}
    out = []
    for m_i, rec in enumerate(models):
        ims = sorted((rec.image(i) for i in rec.reg_image_ids() if rec.image(i).name in by_name),
                     key=lambda im: im.name)
        if not ims:
            continue
        entry: dict[str, Any] = {"model": m_i, "stills": len(ims)}
        if altitude_depth is not None:
            d = median_depth(rec, ims[0])
            entry.update({"first_frame": stills[by_name[ims[0].name]].index,
                          "first_still_median_depth_units": round(d, 6)})
            if not (np.isfinite(d) and d > 0):
                out.append({**entry, "without_altitude": True})
                continue
            s = float(altitude_depth) / d
        else:
            views = []
            for im in ims:
                obs = stills[by_name[im.name]].fiducials
                if obs is not None and len(obs.groups):
                    views.append((np.linalg.inv(camera_to_world(im)), obs))
            found = map_scale(views, fe.normalize)
            entry["stills_with_fiducials"] = len(views)
            if found is None:
                out.append({**entry, "without_markers": True})
                continue
            s = float(found.metres_per_unit)
            entry.update({k: v for k, v in found.to_dict().items() if k != "metres_per_unit"})
        rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(), np.zeros(3)))
        out.append({**entry, "metres_per_unit": s})
    return out


def scale_info(cfg: dict[str, Any], records: list[dict[str, Any]]) -> dict[str, Any]:
    """run.json's ``scale`` when the stills mode's models are the result (``records``: ``scale_models``'s,
    per model kept): metric when the user gave a scale and every model got it."""
    sc = cfg["scale"]
    metric = bool(records) and all("metres_per_unit" in r for r in records)
    if sc["markers_layout"] is not None:
        return {"metric": metric, "source": "markers", "markers_layout": str(sc["markers_layout"]),
                "stills_models": records,
                "note": "stills mode: each SfM model scaled to metres by the sizes of the layout's fiducials (not "
                        "their poses) triangulated from every still of the model that saw them; a model listed "
                        "without_markers (no fiducial seen in 3 of its stills) is in arbitrary units"}
    if sc["altitude_m"] is not None:
        return {"metric": metric, "source": "altitude", "altitude_m": float(sc["altitude_m"]),
                "stills_models": records,
                "note": "stills mode: each SfM model scaled so that its first still's median point depth is the known "
                        "altitude of the lens (behind a flat port, from the central model's centre: plus "
                        "-axial_offset_m); monocular scale may still drift along the dive"}
    return {"metric": False, "source": None,
            "note": "stills mode: monocular SfM, arbitrary units (each model in its own)"}
