"""RT-3DP behind flat ports (issue 16): the fitness, the depth sweep and the plane rays go through
the exact flat-port refraction, not a central model refitted at the seabed distance."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from vbm.camera._refraction_kernels import project_any, unproject_any
from vbm.camera.flatport import FlatPortCamera, housing_preset
from vbm.camera.opencv import OpenCVCamera
from vbm.camera.rig import StereoRig
from vbm.config import configs_dir, load_yaml
from vbm.stereo import synthetic as syn
from vbm.stereo.rig_frame import RigGeometry


# RT-3DP runs its kernels on one thread (configs/rt3dp.yaml threads: 1); so do these tests
pytestmark = pytest.mark.usefixtures("one_numba_thread")


def flatport_rig(housing: str) -> tuple[StereoRig, np.ndarray]:
    """The paper's rig (seed 000 §4.1) with each camera behind ``housing``; the lens' focal length is
    the paper's divided by n_water, so the images under water have the paper's scale."""
    prig, T_HL, _ = syn.paper_rig()
    h = housing_preset(housing)
    f = syn.PAPER_FOCAL_PX / h.n_water
    cam = FlatPortCamera(OpenCVCamera(640, 480, f, f, 319.5, 239.5, 0.0, 0.0, 0.0, 0.0, 0.0), h)
    return StereoRig(cam, cam, prig.R, prig.t), T_HL


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-0.6, 0.6), y=st.floats(-0.45, 0.45), z=st.floats(0.25, 3.0),
       housing=st.sampled_from(["tube_housing_acrylic", "deep_glass_port", "tilted_box_acrylic"]))
def test_kernel_projection_is_the_cameras_exact_one(x, y, z, housing):
    """What the fitness kernels project through (RigGeometry's parameters) is the flat-port camera's
    exact projection at every distance, and the kernels' rays are its exact rays."""
    rig, _ = flatport_rig(housing)
    geo = RigGeometry.from_rig(rig)
    P = np.array([x * z, y * z, z])
    want, ok = rig.left.project(P[None])
    u, v, ok_k = project_any(geo.code_l, geo.p_l, geo.h_l, P[0], P[1], P[2])
    assert ok_k == bool(ok[0])
    if not ok_k:
        return
    assert np.hypot(u - want[0, 0], v - want[0, 1]) < 1e-9
    o, d = rig.left.unproject(want)
    ox, oy, oz, dx, dy, dz, ok_u = unproject_any(geo.code_l, geo.p_l, geo.h_l, u, v)
    assert ok_u
    np.testing.assert_allclose([ox, oy, oz, dx, dy, dz], np.r_[o[0], d[0]], atol=1e-12)


def test_rt3dp_descends_behind_a_thick_port_on_exact_rays():
    """A rig behind a deep-rated port (60 mm to a 20 mm glass window) sinks from 0.8 to 0.53 m above a
    flat seabed without sliding sideways, so the search model made at 0.8 m is followed to 2/3 of
    that distance: its points are projected at distances far from where a central model would
    have been fitted. Images are rendered through the exact refraction (ray cast per pixel)."""
    from vbm.stereo.tracker import RT3DPTracker, Settings

    rig, T_HL = flatport_rig("deep_glass_port")
    scene = syn.PlaneScene(syn.seabed_texture(np.random.default_rng(3), 1600, 1200), 0.0006, 0.8)
    tr = RT3DPTracker(rig, Settings.from_config(load_yaml(configs_dir() / "rt3dp.yaml")))
    rng = np.random.default_rng(1)
    n, dz = 18, 0.016
    errs = []
    for k in range(n):
        T = syn.rig_pose(0.0, 0.0, dz * k, 0.0)
        left, right = scene.render_pair(rig, T_HL, T, 1.0, rng, right_gain=1.1)
        T_est, _, _ = tr.step(k, left, right)
        assert T_est is not None
        errs.append(T_est[:3, 3] - T[:3, 3])
    errs = np.abs(np.array(errs)) * 1000
    assert tr.depths[0] == pytest.approx(0.8, abs=1e-4)
    # mean |z| error: 1.17 mm on a central model refitted at each new model's seabed distance
    # (before), 0.69 mm on the exact rays
    assert errs[:, 2].mean() < 0.9, errs[:, 2]
    assert errs[:, :2].mean() < 0.3, errs


def test_corrected_fitness_projection_is_exact_over_the_search_box():
    """fitness.flatport: corrected projects each model point through the camera's central model
    (fitted over the depth search range) plus its exact offset taken at one pose (the predicted
    one); for candidates within the GA's initial mutation σ of it (4 mm, 6 mm in z, 0.6°: the
    size of a frame's prediction error) the result stays on the exact refraction's pixel. Over
    the whole search box (±4 cm, ±6 cm, ±6°, where the fitness is low anyway) it is 0.48 px."""
    from vbm.stereo import fitness as fit
    from vbm.stereo.tracker import Settings

    s = Settings.from_config(load_yaml(configs_dir() / "rt3dp.yaml"))
    rig, _ = flatport_rig("deep_glass_port")
    geo = RigGeometry.from_rig(rig, (s.depth_min, s.depth_max))
    assert geo.central_l is not None and geo.central_r is not None
    # model points: a grid of left pixels on the seabed plane z_H = 0.7 m
    g = np.stack(np.meshgrid(np.linspace(80, 560, 9), np.linspace(60, 420, 7)), -1).reshape(-1, 2)
    o, d = rig.left.unproject(g)
    T_HL = geo.T_HL
    oH, dH = o @ T_HL[:3, :3].T + T_HL[:3, 3], d @ T_HL[:3, :3].T
    pts = oH + dH * ((0.7 - oH[:, 2]) / dH[:, 2])[:, None]
    centre = np.array([0.01, -0.005, 0.02, np.radians(1.0)])
    hw = s.ga.sigma_init
    genes = centre + np.array([[a, b, c, e] for a in (-1, 0, 1) for b in (-1, 1) for c in (-1, 0, 1)
                               for e in (-1, 1)]) * hw
    ML, cL, MR, cR = fit.gene_transforms(np.vstack([centre, genes]), geo.R_LH, geo.t_LH, geo.R_RL, geo.t_RL)
    worst = 0.0
    for cam, ap, M, c in ((rig.left, geo.central_l, ML, cL), (rig.right, geo.central_r, MR, cR)):
        off = fit.exact_offsets(cam, ap, pts @ M[0].T + c[0])
        assert np.abs(off).max() > 0.05          # the central model alone is not exact
        for j in range(1, len(M)):
            X = pts @ M[j].T + c[j]
            exact, ok = cam.project(X)
            central, ok_c = ap.camera.project(X - [0.0, 0.0, ap.axial_offset_m])
            assert ok.all() and ok_c.all()
            worst = max(worst, float(np.abs(central + off - exact).max()))
    assert worst < 0.05, worst     # 0.030 px
