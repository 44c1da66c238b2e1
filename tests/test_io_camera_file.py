"""Camera files: vbm YAML, OpenCV FileStorage (real OpenCV output), COLMAP cameras.txt, rig.yaml."""
from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest

from vbm.camera import CAMERA_MODELS, FisheyeCamera, OpenCVCamera, PinholeCamera, RationalCamera, StereoRig
from vbm.errors import ConfigError, InputError
from vbm.io.camera_file import (COLMAP_MODELS, camera_file_hash, camera_to_colmap, load_camera,
                                load_camera_with_calibration, load_colmap_cameras, load_rig,
                                load_rig_with_calibration, save_camera, save_colmap_cameras,
                                save_opencv_yaml, save_rig, sniff_camera_format)


def cameras():
    """One camera of each model, with non-trivial coefficients."""
    out = {
        "pinhole": PinholeCamera(640, 480, 500.5, 501.25, 319.7, 240.3),
        "opencv": OpenCVCamera(640, 480, 535.9, 536.1, 342.28, 235.57, -0.266, -0.0386, 0.00178, -0.00028, 0.238),
        "rational": RationalCamera(1280, 720, 900.0, 905.0, 640.2, 360.1,
                                   0.1, -0.05, 0.001, -0.002, 0.01, 0.05, -0.02, 0.004),
        "fisheye": FisheyeCamera(1920, 1080, 800.0, 801.0, 960.5, 540.5, 0.05, -0.01, 0.002, -0.0003),
    }
    if "flatport" in CAMERA_MODELS:
        from vbm.camera import FlatPortCamera, FlatPortHousing
        out["flatport"] = FlatPortCamera(out["opencv"], FlatPortHousing(
            normal=(0.0, 0.05, 0.99875), distance=0.012, thickness=0.005, n_air=1.0, n_glass=1.49, n_water=1.34))
    return out


# ---------------------------------------------------------------- OpenCV FileStorage, real file

def test_opencv_left_intrinsics_read_and_write_back_equal(shared_data, tmp_path):
    src = shared_data / "opencv_stereo_chessboard" / "left_intrinsics.yml"
    cam, calib = load_camera_with_calibration(src)
    fs0 = cv2.FileStorage(str(src), cv2.FILE_STORAGE_READ)
    K0 = fs0.getNode("camera_matrix").mat()
    D0 = fs0.getNode("distortion_coefficients").mat()
    assert isinstance(cam, OpenCVCamera)
    np.testing.assert_array_equal(cam.K, K0)
    np.testing.assert_array_equal(cam.dist_coeffs, D0.ravel())
    assert cam.image_size == (640, 480)
    assert calib["rms_px"] == fs0.getNode("avg_reprojection_error").real() and calib["images_used"] == 13

    out = save_opencv_yaml(tmp_path / "left_out.yml", cam, calib)
    assert out.read_text().splitlines()[0] == "%YAML:1.0"
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    np.testing.assert_array_equal(fs.getNode("camera_matrix").mat(), K0)
    np.testing.assert_array_equal(fs.getNode("distortion_coefficients").mat(), D0)
    assert fs.getNode("image_width").real() == 640 and fs.getNode("image_height").real() == 480
    assert fs.getNode("avg_reprojection_error").real() == calib["rms_px"]
    again = load_camera(out)
    assert again.to_dict() == cam.to_dict()


def test_opencv_row_vector_distortion(shared_data):
    cam = load_camera(shared_data / "opencv_charuco" / "tutorial_camera_charuco.yml")  # 1×5 D
    assert isinstance(cam, OpenCVCamera) and cam.k3 == pytest.approx(2.9542589406810080)


@pytest.mark.parametrize("name", ["pinhole", "opencv", "rational", "fisheye"])
def test_opencv_yaml_and_xml_roundtrip_every_central_model(tmp_path, name):
    cam = cameras()[name]
    for fname in ("c.yml", "c.xml"):
        save_opencv_yaml(tmp_path / fname, cam)
        assert sniff_camera_format((tmp_path / fname).read_text()) == "opencv"
        assert load_camera(tmp_path / fname).to_dict() == cam.to_dict()


def write_fs(path, **nodes):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in nodes.items():
        fs.write(k, v)
    fs.release()
    return path


def test_opencv_errors_name_file_and_field(tmp_path):
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    p = write_fs(tmp_path / "a.yml", image_width=640, image_height=480, distortion_coefficients=np.zeros((5, 1)))
    with pytest.raises(ConfigError, match=r"a\.yml: field 'camera_matrix': missing"):
        load_camera(p)
    p = write_fs(tmp_path / "b.yml", image_height=480, camera_matrix=K)
    with pytest.raises(ConfigError, match=r"b\.yml: field 'image_width': missing"):
        load_camera(p)
    p = write_fs(tmp_path / "c.yml", image_width=640, image_height=480, camera_matrix=K,
                 distortion_coefficients=np.zeros((3, 1)))
    with pytest.raises(ConfigError, match=r"c\.yml: field 'distortion_coefficients': expected 4, 5, 8"):
        load_camera(p)
    p = write_fs(tmp_path / "d.yml", image_width=640, image_height=480, camera_matrix=np.eye(2))
    with pytest.raises(ConfigError, match=r"d\.yml: field 'camera_matrix': expected a 3×3"):
        load_camera(p)
    p = write_fs(tmp_path / "e.yml", image_width=640, image_height=480, camera_matrix=-K)
    with pytest.raises(ConfigError, match="field 'camera_matrix'"):
        load_camera(p)
    p = write_fs(tmp_path / "f.yml", image_width=-3, image_height=480, camera_matrix=K)
    with pytest.raises(ConfigError, match="field 'image_width': expected a positive integer"):
        load_camera(p)
    (tmp_path / "g.yml").write_text("%YAML:1.0\n---\ncamera_matrix: [1,\n")
    with pytest.raises(InputError, match=r"g\.yml: not a readable OpenCV FileStorage"):
        load_camera(tmp_path / "g.yml")


def test_opencv_fisheye_marker_and_flatport_refused(tmp_path):
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    p = write_fs(tmp_path / "fe.yml", image_width=640, image_height=480, camera_matrix=K,
                 distortion_coefficients=np.array([[0.1], [0.01], [0.001], [0.0001]]), distortion_model="fisheye")
    assert isinstance(load_camera(p), FisheyeCamera)
    if "flatport" in cameras():
        with pytest.raises(ConfigError, match="not central"):
            save_opencv_yaml(tmp_path / "fp.yml", cameras()["flatport"])
        assert not (tmp_path / "fp.yml").exists()


# ---------------------------------------------------------------- vbm camera.yaml

@pytest.mark.parametrize("name", list(cameras()))
def test_vbm_yaml_roundtrip_every_model(tmp_path, name):
    cam = cameras()[name]
    calib = {"rms_px": np.float64(0.31), "images_used": np.int64(25), "board": {"squares": (9, 6)}}
    path = save_camera(tmp_path / "camera.yaml", cam, calibration=calib)
    assert sniff_camera_format(path.read_text()) == "vbm"
    back, calib2 = load_camera_with_calibration(path)
    assert type(back) is type(cam)
    d_back, d_cam = back.to_dict(), cam.to_dict()
    if name == "flatport":
        # FlatPortHousing re-normalises the normal on load, which may move its last bit
        np.testing.assert_allclose(d_back["housing"].pop("normal"), d_cam["housing"].pop("normal"),
                                   rtol=0, atol=1e-15)
    assert d_back == d_cam  # every other float bit-exact
    assert calib2 == {"rms_px": 0.31, "images_used": 25, "board": {"squares": [9, 6]}}
    px = np.array([[10.0, 20.0], [cam.width / 2, cam.height / 2], [cam.width - 30.0, cam.height - 5.0]])
    o1, d1 = cam.unproject(px)
    o2, d2 = back.unproject(px)
    np.testing.assert_array_equal(d1, d2)


def test_vbm_yaml_errors_name_file_and_field(tmp_path):
    p = tmp_path / "cam.yaml"
    p.write_text("model: opencv\nwidth: 640\nheight: 480\nfx: abc\nfy: 500\ncx: 320\ncy: 240\n")
    with pytest.raises(ConfigError, match=r"cam\.yaml: field 'fx': expected a number, got 'abc'"):
        load_camera(p)
    p.write_text("width: 640\nheight: 480\n")
    with pytest.raises(ConfigError, match=r"cam\.yaml: field 'model': missing"):
        load_camera(p)
    p.write_text("model: zoom\n")
    with pytest.raises(ConfigError, match=r"field 'model': expected one of"):
        load_camera(p)
    p.write_text("model: pinhole\nwidth: 640\nheight: 480\nfx: 500\nfy: 500\ncx: 320\n")
    with pytest.raises(ConfigError, match=r"cam\.yaml: field 'cy': missing"):
        load_camera(p)
    p.write_text("model: pinhole\nwidth: [640\n")
    with pytest.raises(InputError, match=r"cam\.yaml: line \d+(, column \d+)?: invalid YAML"):
        load_camera(p)
    with pytest.raises(InputError, match=r"nothere\.yaml: file not found"):
        load_camera(tmp_path / "nothere.yaml")


ROS_INFO = """image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [535.9, 0.0, 342.3, 0.0, 536.1, 235.6, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.266, -0.0386, 0.00178, -0.00028, 0.238]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
"""


def test_ros_camera_info_yaml(tmp_path):
    p = tmp_path / "ost.yaml"
    p.write_text(ROS_INFO)
    cam = load_camera(p)
    assert isinstance(cam, OpenCVCamera)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (535.9, 536.1, 342.3, 235.6)
    np.testing.assert_array_equal(cam.dist_coeffs, [-0.266, -0.0386, 0.00178, -0.00028, 0.238])
    p.write_text(ROS_INFO.replace("plumb_bob", "equidistant").replace(", 0.238]", "]"))
    assert isinstance(load_camera(p), FisheyeCamera)
    p.write_text(ROS_INFO.replace("plumb_bob", "fancy"))
    with pytest.raises(ConfigError, match=r"ost\.yaml: field 'distortion_model'"):
        load_camera(p)
    p.write_text(ROS_INFO.replace("image_width: 640", "image_width: wide"))
    with pytest.raises(ConfigError, match=r"ost\.yaml: field 'image_width'"):
        load_camera(p)


# ---------------------------------------------------------------- COLMAP cameras.txt

COLMAP_LINES = {
    "SIMPLE_PINHOLE": ("500 320.5 240.5", PinholeCamera),
    "PINHOLE": ("500 510 320.5 240.5", PinholeCamera),
    "SIMPLE_RADIAL": ("500 320.5 240.5 -0.1", OpenCVCamera),
    "RADIAL": ("500 320.5 240.5 -0.1 0.02", OpenCVCamera),
    "OPENCV": ("500 510 320.5 240.5 -0.1 0.02 0.001 -0.002", OpenCVCamera),
    "FULL_OPENCV": ("500 510 320.5 240.5 -0.1 0.02 0.001 -0.002 0.003 0.04 -0.01 0.002", RationalCamera),
    "OPENCV_FISHEYE": ("500 510 320.5 240.5 0.1 0.01 0.001 0.0001", FisheyeCamera),
}


def test_colmap_models_parse_and_project_like_pycolmap(tmp_path, rng):
    from vbm._pycolmap import pycolmap

    assert set(COLMAP_LINES) == set(COLMAP_MODELS)
    text = "# Camera list\n" + "".join(f"{i + 1} {m} 640 480 {p}\n" for i, (m, (p, _)) in enumerate(COLMAP_LINES.items()))
    (tmp_path / "cameras.txt").write_text(text)
    cams = load_colmap_cameras(tmp_path / "cameras.txt")
    # pycolmap reads the same file: our model is COLMAP's model, our pixels are COLMAP's - 0.5
    (tmp_path / "images.txt").write_text("")
    (tmp_path / "points3D.txt").write_text("")
    rec = pycolmap.Reconstruction(str(tmp_path))
    P = np.column_stack([rng.uniform(-0.4, 0.4, (50, 2)), rng.uniform(1.0, 3.0, 50)])
    for i, (model, (_, cls)) in enumerate(COLMAP_LINES.items(), start=1):
        cam = cams[i]
        assert type(cam) is cls, model
        assert cam.cx == 320.0 and cam.cy == 240.0  # COLMAP's 320.5 is vbm's 320.0
        ours, valid = cam.project(P)
        assert valid.all()
        theirs = rec.cameras[i].img_from_cam(P)
        np.testing.assert_allclose(ours + 0.5, theirs, atol=1e-9, err_msg=model)


@pytest.mark.parametrize("name", ["pinhole", "opencv", "rational", "fisheye"])
def test_colmap_roundtrip_every_central_model(tmp_path, name):
    cam = cameras()[name]
    save_colmap_cameras(tmp_path / "cameras.txt", {3: cam})
    assert sniff_camera_format((tmp_path / "cameras.txt").read_text()) == "colmap"
    back = load_camera(tmp_path / "cameras.txt")
    assert type(back) is type(cam)
    np.testing.assert_allclose(list(back.to_dict().values())[1:], list(cam.to_dict().values())[1:],
                               rtol=0, atol=1e-12)
    model, w, h, params = camera_to_colmap(cam)
    assert (w, h) == cam.image_size and len(params) == len(COLMAP_MODELS[model])


def test_colmap_errors(tmp_path):
    p = tmp_path / "cameras.txt"
    p.write_text("1 SIMPLE_RADIAL_FISHEYE 640 480 500 320 240 0.1\n")
    with pytest.raises(ConfigError, match=r"cameras\.txt: field 'model': line 1: COLMAP model 'SIMPLE_RADIAL_FISHEYE'"):
        load_camera(p)
    p.write_text("1 PINHOLE 640 480 500 500 320\n")
    with pytest.raises(ConfigError, match="line 1: COLMAP PINHOLE takes 4 parameters"):
        load_camera(p)
    p.write_text("1 PINHOLE 640 480 500 500 320 240\n2 PINHOLE 640 480 500 500 320 240\n")
    with pytest.raises(InputError, match="holds 2 cameras"):
        load_camera(p)
    assert sorted(load_colmap_cameras(p)) == [1, 2]
    if "flatport" in cameras():
        with pytest.raises(ConfigError, match="not central"):
            save_colmap_cameras(tmp_path / "x.txt", {1: cameras()["flatport"]})


# ---------------------------------------------------------------- rig.yaml, hash

def test_rig_roundtrip_and_errors(tmp_path):
    from vbm.geometry.lie import so3_exp

    left, right = cameras()["opencv"], cameras()["pinhole"]
    R = so3_exp(np.array([0.01, -0.02, 0.005]))
    rig = StereoRig(left, right, R, [-0.12, 0.001, 0.002])
    path = save_rig(tmp_path / "rig.yaml", rig, {"rms_px": 0.4, "pairs_used": 12})
    back, calib = load_rig_with_calibration(path)
    np.testing.assert_array_equal(back.R, rig.R)
    np.testing.assert_array_equal(back.t, rig.t)
    assert back.left.to_dict() == left.to_dict() and back.right.to_dict() == right.to_dict()
    assert calib == {"rms_px": 0.4, "pairs_used": 12}
    with pytest.raises(ConfigError, match="stereo rig file"):
        load_camera(path)
    text = path.read_text()
    (tmp_path / "bad.yaml").write_text(text.replace("right:", "rite:"))
    with pytest.raises(ConfigError, match=r"bad\.yaml: field 'r"):
        load_rig(tmp_path / "bad.yaml")
    d = {"left": left.to_dict(), "right": {**right.to_dict(), "fx": "x"}, "R": np.eye(3).tolist(), "t": [0.1, 0, 0]}
    import yaml
    (tmp_path / "bad2.yaml").write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError, match=r"bad2\.yaml: field 'right\.fx'"):
        load_rig(tmp_path / "bad2.yaml")
    d["right"]["fx"] = 500.0
    d["R"] = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]
    (tmp_path / "bad3.yaml").write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError, match=r"bad3\.yaml: field 'R'"):
        load_rig(tmp_path / "bad3.yaml")
    with pytest.raises(ConfigError, match="single-camera file"):
        load_rig(save_camera(tmp_path / "cam.yaml", left))


def test_camera_file_hash(tmp_path):
    p = save_camera(tmp_path / "camera.yaml", cameras()["opencv"])
    h = camera_file_hash(p)
    assert h == hashlib.sha256(p.read_bytes()).hexdigest() and len(h) == 64
    save_camera(p, cameras()["pinhole"])
    assert camera_file_hash(p) != h
    with pytest.raises(InputError):
        camera_file_hash(tmp_path / "none.yaml")
