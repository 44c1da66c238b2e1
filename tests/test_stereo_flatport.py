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
