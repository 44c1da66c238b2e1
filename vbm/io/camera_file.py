"""Camera and rig files: vbm's camera.yaml / rig.yaml, OpenCV FileStorage (YAML/XML/JSON) and COLMAP cameras.txt.

``load_camera`` sniffs the format from the content, not the name, so users keep the files
they already have (ROS camera_info YAML is read too). Pixel convention: vbm (like OpenCV) puts (0, 0) at the centre of the
top-left pixel; COLMAP puts it at the top-left image corner (pixel centre = 0.5), so COLMAP's
principal point is vbm's + 0.5 px — the COLMAP readers/writers here shift it.
"""
from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

import vbm
from vbm.camera import CAMERA_MODELS, camera_from_dict
from vbm.camera.base import CameraModel, CentralCamera
from vbm.camera.rig import StereoRig
from vbm.errors import ConfigError, InputError, VbmError
from vbm.io.atomic import atomic_write_text
from vbm.io.yaml_text import parse_yaml

COLMAP_PIXEL_OFFSET = 0.5  # COLMAP principal point = vbm/OpenCV principal point + 0.5 px

# COLMAP model -> parameter names (COLMAP's src/colmap/sensor/models.h order)
COLMAP_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "OPENCV_FISHEYE": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
}
_RIG_KEYS = ("left", "right", "R", "t")


# ---------------------------------------------------------------- helpers

def _plain(value: Any) -> Any:
    """Convert numpy scalars/arrays (and tuples) to plain Python so yaml.safe_dump accepts them."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, Path):
        return str(value)
    return value


class _Dumper(yaml.SafeDumper):
    """Block style for mappings, flow style for lists of numbers (``R: [[...], ...]``, ``normal: [x, y, z]``)."""


def _repr_list(dumper: yaml.SafeDumper, data: list) -> yaml.Node:
    flat = all(not isinstance(v, (dict, list)) or (isinstance(v, list) and
               all(not isinstance(w, (dict, list)) for w in v)) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flat)


_Dumper.add_representer(list, _repr_list)


def _dump(d: dict[str, Any]) -> str:
    return yaml.dump(d, Dumper=_Dumper, sort_keys=False, allow_unicode=True, width=100)


def _message(err: VbmError) -> str:
    """The bare message of a VbmError, without its ``path: field 'x':`` prefix."""
    msg = str(err)
    prefix = ": ".join(([err.path] if err.path else []) + ([f"field '{err.field}'"] if err.field else []))
    return msg[len(prefix) + 2:] if prefix and msg.startswith(prefix + ": ") else msg


def _with_path(err: ConfigError, path: Path) -> ConfigError:
    return ConfigError(_message(err), path=path, field=err.field)


def _read_text(path: str | Path) -> tuple[Path, str]:
    path = Path(path)
    if not path.exists():
        raise InputError("file not found", path=path)
    if path.is_dir():
        raise InputError("expected a camera file, found a folder", path=path)
    try:
        return path, path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read the file as text: {err}", path=path) from None


def camera_file_hash(path: str | Path) -> str:
    """SHA-256 hex digest of a file's bytes (recorded in run.json so a run names its camera)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path=path)
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sniff_camera_format(text: str) -> str:
    """``opencv`` (FileStorage YAML/XML/JSON), ``colmap`` (cameras.txt) or ``vbm`` (YAML, which
    also covers ROS camera_info files), from content."""
    head = text.lstrip()
    if head.startswith("%YAML:") or "!!opencv-matrix" in text or head.startswith("%YAML 1.2"):
        return "opencv"
    if head.startswith("<?xml") or head.startswith("<opencv_storage"):
        return "opencv"
    if head.startswith("{") and "camera_matrix" in text:
        return "opencv"
    for line in text.splitlines():
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) >= 4 and parts[0].isdigit() and re.fullmatch(r"[A-Z_]+", parts[1]):
            return "colmap"
        break
    return "vbm"


# ---------------------------------------------------------------- vbm camera.yaml

def _yaml_mapping(path: Path, text: str) -> dict[str, Any]:
    data = parse_yaml(text, path)
    if not isinstance(data, dict):
        raise InputError("expected a YAML mapping of camera fields (model, width, height, fx, ...)", path=path)
    return data


# ROS camera_info YAML (camera_calibration_parsers) distortion models -> vbm central models
_ROS_MODELS = {"plumb_bob": "opencv", "rational_polynomial": "rational", "equidistant": "fisheye",
               "fisheye": "fisheye", "kannala_brandt": "fisheye", "none": "pinhole", "": "pinhole"}


def _ros_matrix(path: Path, data: dict[str, Any], name: str, size: int | None) -> np.ndarray:
    node = data.get(name)
    values = node.get("data") if isinstance(node, dict) else node
    try:
        a = np.asarray(values, dtype=float).ravel()
    except (TypeError, ValueError):
        raise ConfigError("expected {rows, cols, data: [numbers]}", path=path, field=name) from None
    if (size is not None and a.size != size) or not np.all(np.isfinite(a)):
        raise ConfigError(f"expected {size} finite numbers, got {a.size}", path=path, field=name)
    return a


def _camera_from_ros_yaml(path: Path, data: dict[str, Any]) -> CameraModel:
    """A camera from a ROS camera_info YAML (image_width, camera_matrix{data}, distortion_model, ...)."""
    from vbm.camera import camera_from_opencv

    model = str(data.get("distortion_model") or "").lower()
    if model not in _ROS_MODELS:
        raise ConfigError(f"expected one of {sorted(k for k in _ROS_MODELS if k)}, got {model!r}",
                          path=path, field="distortion_model")
    K = _ros_matrix(path, data, "camera_matrix", 9).reshape(3, 3)
    dist = (_ros_matrix(path, data, "distortion_coefficients", None)
            if data.get("distortion_coefficients") is not None else np.zeros(0))
    sizes = {}
    for key in ("image_width", "image_height"):
        v = data.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ConfigError(f"expected a positive integer, got {v!r}", path=path, field=key)
        sizes[key] = v
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0 and K[0, 1] == 0):
        raise ConfigError("expected [fx, 0, cx, 0, fy, cy, 0, 0, 1] with fx, fy > 0", path=path, field="camera_matrix")
    try:
        return camera_from_opencv(K, dist, sizes["image_width"], sizes["image_height"],
                                  fisheye=_ROS_MODELS[model] == "fisheye")
    except ValueError as err:
        raise ConfigError(str(err), path=path, field="distortion_coefficients") from None
    except ConfigError as err:
        raise _with_path(err, path) from None


def _camera_from_vbm_yaml(path: Path, data: dict[str, Any]) -> CameraModel:
    if "model" not in data:
        if isinstance(data.get("camera_matrix"), dict):
            return _camera_from_ros_yaml(path, data)
        if all(k in data for k in _RIG_KEYS):
            raise ConfigError("this is a stereo rig file (left, right, R, t); pass it as --rig / load_rig",
                              path=path, field="model")
        raise ConfigError(f"missing; expected one of {sorted(CAMERA_MODELS)}", path=path, field="model")
    try:
        return camera_from_dict(data)
    except ConfigError as err:
        raise _with_path(err, path) from None


def load_camera_with_calibration(path: str | Path) -> tuple[CameraModel, dict[str, Any] | None]:
    """(camera, calibration block or None) from any supported camera file."""
    path, text = _read_text(path)
    fmt = sniff_camera_format(text)
    if fmt == "opencv":
        return _load_opencv(path, text)
    if fmt == "colmap":
        cams = _parse_colmap(path, text)
        if len(cams) != 1:
            raise InputError(f"holds {len(cams)} cameras (ids {sorted(cams)}); vbm needs one here — "
                             "use load_colmap_cameras or keep one line", path=path)
        return next(iter(cams.values())), None
    data = _yaml_mapping(path, text)
    calib = data.get("calibration")
    if calib is not None and not isinstance(calib, dict):
        raise ConfigError("expected a mapping (rms_px, images_used, ...)", path=path, field="calibration")
    return _camera_from_vbm_yaml(path, data), calib


def load_camera(path: str | Path) -> CameraModel:
    """A camera from vbm camera.yaml, OpenCV FileStorage or COLMAP cameras.txt (format sniffed from content)."""
    return load_camera_with_calibration(path)[0]


def camera_yaml_text(camera: CameraModel, calibration: Mapping[str, Any] | None = None) -> str:
    """The camera.yaml text of ``camera`` (full float precision; key order as the model gives it)."""
    d = _plain(camera.to_dict())
    if calibration:
        d["calibration"] = _plain(dict(calibration))
    header = (f"# vbm camera file ({d.get('model')}): pixels for fx fy cx cy (pixel (0,0) = centre of the\n"
              "# top-left pixel, as OpenCV), metres for housing distances. Written by vbm "
              f"{vbm.__version__}.\n")
    return header + _dump(d)


def save_camera(path: str | Path, camera: CameraModel, calibration: Mapping[str, Any] | None = None,
                fmt: str = "vbm") -> Path:
    """Write ``camera`` atomically as vbm camera.yaml (default), ``opencv`` FileStorage or ``colmap`` cameras.txt."""
    if fmt == "vbm":
        return atomic_write_text(path, camera_yaml_text(camera, calibration))
    if fmt == "opencv":
        return save_opencv_yaml(path, camera, calibration)
    if fmt == "colmap":
        return save_colmap_cameras(path, {1: camera})
    raise ValueError(f"unknown camera file format {fmt!r}; expected vbm, opencv or colmap")


# ---------------------------------------------------------------- OpenCV FileStorage

def _opencv_storage(path: Path, text: str):
    import cv2

    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError) as err:  # OpenCV 5 raises SystemError on some parse failures
        detail = str(err).strip().splitlines()[-1] if str(err).strip() else "parse error"
        raise InputError(f"not a readable OpenCV FileStorage file ({detail})", path=path) from None
    if not fs.isOpened():
        raise InputError("not a readable OpenCV FileStorage file", path=path)
    if not fs.root().isMap():  # getNode() on a sequence root is a C++ assertion, not a None node
        fs.release()
        raise InputError("not an OpenCV camera file: its top level is not a set of named entries", path=path)
    return fs


def _fs_matrix(fs, path: Path, name: str, shapes: tuple[tuple[int, ...], ...] | None = None) -> np.ndarray:
    """An ``!!opencv-matrix`` (or a plain sequence) read element by element.

    ``FileNode.mat()`` is not used: on a malformed matrix (e.g. ``data`` of another length
    or type than ``rows × cols`` of ``dt``) OpenCV 5 can abort the process from C++ instead
    of raising, so the fields are checked here before any value is read.
    """
    node = fs.getNode(name)
    if node.isNone():
        raise ConfigError("missing; expected an !!opencv-matrix", path=path, field=name)
    if node.isSeq():
        data = node
        rows, cols = node.size(), 1
    elif node.isMap():
        r, c, data = node.getNode("rows"), node.getNode("cols"), node.getNode("data")
        if not (r.isInt() and c.isInt() and data.isSeq()):
            raise ConfigError("expected an !!opencv-matrix (rows, cols, dt, data)", path=path, field=name)
        rows, cols = int(r.real()), int(c.real())
        if not (0 < rows <= 64 and 0 < cols <= 64) or data.size() != rows * cols:
            raise ConfigError("an !!opencv-matrix whose data has another number of values than rows × cols",
                              path=path, field=name)
    else:
        raise ConfigError("expected an !!opencv-matrix (rows, cols, dt, data)", path=path, field=name)
    values = []
    for i in range(data.size()):
        item = data.at(i)
        if not (item.isInt() or item.isReal()):
            raise ConfigError("expected numbers in the matrix data", path=path, field=name)
        values.append(item.real())
    m = np.asarray(values, dtype=float).reshape(rows, cols)
    if not np.all(np.isfinite(m)):
        raise ConfigError("expected finite numbers", path=path, field=name)
    return m


def _fs_int(fs, path: Path, name: str) -> int:
    node = fs.getNode(name)
    if node.isNone():
        raise ConfigError("missing; expected the image size in pixels", path=path, field=name)
    if not (node.isInt() or node.isReal()):
        raise ConfigError("expected a positive integer", path=path, field=name)
    v = node.real()
    if not (v > 0 and v == int(v)):
        raise ConfigError(f"expected a positive integer, got {v!r}", path=path, field=name)
    return int(v)


def _load_opencv(path: Path, text: str) -> tuple[CameraModel, dict[str, Any] | None]:
    from vbm.camera import camera_from_opencv

    fs = _opencv_storage(path, text)
    try:
        K = _fs_matrix(fs, path, "camera_matrix")
        if K.size != 9:
            raise ConfigError(f"expected a 3×3 matrix, got {K.size} values", path=path, field="camera_matrix")
        K = K.reshape(3, 3)
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0):
            raise ConfigError("expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0",
                              path=path, field="camera_matrix")
        if abs(K[0, 1]) > 1e-12 * K[0, 0]:
            raise ConfigError("skew (row 0, column 1) must be 0; vbm models have no skew",
                              path=path, field="camera_matrix")
        width = _fs_int(fs, path, "image_width")
        height = _fs_int(fs, path, "image_height")
        dnode = fs.getNode("distortion_coefficients")
        dist = np.zeros(0) if dnode.isNone() else _fs_matrix(fs, path, "distortion_coefficients").ravel()
        model_node = fs.getNode("distortion_model")
        model = model_node.string().lower() if (not model_node.isNone() and model_node.isString()) else ""
        fisheye = model in ("fisheye", "equidistant", "kannala_brandt", "kannala-brandt")
        if fisheye and len(dist) != 4:
            raise ConfigError(f"a fisheye model needs 4 coefficients, got {len(dist)}",
                              path=path, field="distortion_coefficients")
        if not fisheye and len(dist) not in (0, 4, 5, 8, 12, 14):
            raise ConfigError(f"expected 4, 5, 8, 12 or 14 coefficients (OpenCV's orders), got {len(dist)}",
                              path=path, field="distortion_coefficients")
        try:
            cam = camera_from_opencv(K, dist, width, height, fisheye=fisheye)
        except ValueError as err:
            raise ConfigError(str(err), path=path, field="distortion_coefficients") from None
        except ConfigError as err:
            raise _with_path(err, path) from None
        calib: dict[str, Any] = {}
        err_node = fs.getNode("avg_reprojection_error")
        if not err_node.isNone() and err_node.isReal():
            calib["rms_px"] = err_node.real()
        n_node = fs.getNode("nframes")
        if not n_node.isNone() and n_node.isInt():
            calib["images_used"] = int(n_node.real())
        t_node = fs.getNode("calibration_time")
        if not t_node.isNone() and t_node.isString():
            calib["date"] = t_node.string()
        return cam, (calib or None)
    finally:
        fs.release()


def opencv_yaml_text(camera: CameraModel, calibration: Mapping[str, Any] | None = None,
                     xml: bool = False) -> str:
    """OpenCV FileStorage text (``%YAML:1.0`` as OpenCV 3/4 write it, or XML) of a central camera."""
    import cv2

    if not isinstance(camera, CentralCamera):
        raise ConfigError(f"a '{camera.model_name}' camera is not central and has no OpenCV form; "
                          "save its central_approximation(...) instead", field="model")
    dist = getattr(camera, "dist_coeffs", None)
    fisheye = camera.model_name == "fisheye"
    if dist is None:
        dist = np.zeros(5)  # pinhole: OpenCV's usual zero 5-vector
    dist = np.asarray(dist, dtype=float).reshape(-1, 1)
    fs = cv2.FileStorage("camera.xml" if xml else "camera.yml",
                         cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    calib = dict(calibration or {})
    if "date" in calib:
        fs.write("calibration_time", str(calib["date"]))
    if "images_used" in calib:
        fs.write("nframes", int(calib["images_used"]))
    fs.write("image_width", int(camera.width))
    fs.write("image_height", int(camera.height))
    fs.write("camera_matrix", camera.K)
    fs.write("distortion_coefficients", dist)
    if fisheye:
        fs.write("distortion_model", "fisheye")
    if "rms_px" in calib:
        fs.write("avg_reprojection_error", float(calib["rms_px"]))
    text = fs.releaseAndGetString()
    if not xml:
        # OpenCV 5 heads its YAML "%YAML 1.2"; OpenCV 3/4 (and ROS tools built on them) read
        # only "%YAML:1.0", which every OpenCV version reads. The body is the same format.
        text = re.sub(r"\A%YAML[ :]1\.\d+", "%YAML:1.0", text)
    return text


def save_opencv_yaml(path: str | Path, camera: CameraModel,
                     calibration: Mapping[str, Any] | None = None) -> Path:
    """Write an OpenCV FileStorage camera file atomically (XML if ``path`` ends in .xml, else YAML)."""
    xml = str(path).lower().endswith(".xml")
    return atomic_write_text(path, opencv_yaml_text(camera, calibration, xml=xml))


# ---------------------------------------------------------------- COLMAP cameras.txt

def camera_from_colmap(model: str, width: int, height: int, params: np.ndarray) -> CentralCamera:
    """The vbm camera of a COLMAP camera (model name, size, params in COLMAP's pixel convention)."""
    from vbm.camera import FisheyeCamera, OpenCVCamera, PinholeCamera, RationalCamera

    if model not in COLMAP_MODELS:
        raise ConfigError(f"COLMAP model {model!r} has no vbm equivalent; expected one of "
                          f"{', '.join(COLMAP_MODELS)}", field="model")
    names = COLMAP_MODELS[model]
    p = np.asarray(params, dtype=float).ravel()
    if len(p) != len(names):
        raise ConfigError(f"COLMAP {model} takes {len(names)} parameters ({' '.join(names)}), got {len(p)}",
                          field="params")
    v = dict(zip(names, p.tolist()))
    if "f" in v:
        v["fx"] = v["fy"] = v.pop("f")
    o = COLMAP_PIXEL_OFFSET
    base = (int(width), int(height), v["fx"], v["fy"], v["cx"] - o, v["cy"] - o)
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        return PinholeCamera(*base)
    if model == "SIMPLE_RADIAL":
        return OpenCVCamera(*base, k1=v["k"])
    if model == "RADIAL":
        return OpenCVCamera(*base, k1=v["k1"], k2=v["k2"])
    if model == "OPENCV":
        return OpenCVCamera(*base, k1=v["k1"], k2=v["k2"], p1=v["p1"], p2=v["p2"])
    if model == "FULL_OPENCV":
        # COLMAP's FULL_OPENCV radial part is the same rational polynomial as OpenCV's
        if v["k4"] == v["k5"] == v["k6"] == 0.0:
            return OpenCVCamera(*base, **{k: v[k] for k in ("k1", "k2", "p1", "p2", "k3")})
        return RationalCamera(*base, **{k: v[k] for k in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")})
    return FisheyeCamera(*base, k1=v["k1"], k2=v["k2"], k3=v["k3"], k4=v["k4"])


def camera_to_colmap(camera: CameraModel) -> tuple[str, int, int, np.ndarray]:
    """(COLMAP model name, width, height, params) of a central vbm camera, in COLMAP's pixel convention.

    pinhole → PINHOLE, opencv → OPENCV (FULL_OPENCV when k3 ≠ 0), rational → FULL_OPENCV,
    fisheye → OPENCV_FISHEYE. Use it to build ``pycolmap.Camera`` objects too.
    """
    if not isinstance(camera, CentralCamera):
        raise ConfigError(f"a '{camera.model_name}' camera is not central and has no COLMAP form; "
                          "use its central_approximation(...)", field="model")
    o = COLMAP_PIXEL_OFFSET
    head = [camera.fx, camera.fy, camera.cx + o, camera.cy + o]
    name = camera.model_name
    if name == "pinhole":
        model, extra = "PINHOLE", []
    elif name == "fisheye":
        model, extra = "OPENCV_FISHEYE", [camera.k1, camera.k2, camera.k3, camera.k4]
    elif name == "opencv" and camera.k3 == 0.0:
        model, extra = "OPENCV", [camera.k1, camera.k2, camera.p1, camera.p2]
    elif name in ("opencv", "rational"):
        model = "FULL_OPENCV"
        extra = [camera.k1, camera.k2, camera.p1, camera.p2, camera.k3,
                 getattr(camera, "k4", 0.0), getattr(camera, "k5", 0.0), getattr(camera, "k6", 0.0)]
    else:
        raise ConfigError(f"camera model '{name}' has no COLMAP equivalent", field="model")
    return model, camera.width, camera.height, np.array(head + extra, dtype=float)


def _parse_colmap(path: Path, text: str) -> dict[int, CentralCamera]:
    cams: dict[int, CentralCamera] = {}
    for no, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) < 5:
            raise InputError(f"line {no}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...", path=path)
        try:
            cid, width, height = int(parts[0]), int(parts[2]), int(parts[3])
            params = np.array([float(x) for x in parts[4:]])
        except ValueError:
            raise InputError(f"line {no}: expected integers for CAMERA_ID WIDTH HEIGHT and numbers for "
                             "PARAMS", path=path) from None
        if width <= 0 or height <= 0:
            raise ConfigError(f"line {no}: expected a positive image size, got {width}×{height}",
                              path=path, field="WIDTH/HEIGHT")
        if cid in cams:
            raise InputError(f"line {no}: camera id {cid} appears twice", path=path)
        try:
            cams[cid] = camera_from_colmap(parts[1], width, height, params)
        except ConfigError as err:
            raise ConfigError(f"line {no}: {_message(err)}", path=path, field=err.field) from None
    if not cams:
        raise InputError("no camera lines (CAMERA_ID MODEL WIDTH HEIGHT PARAMS...)", path=path)
    return cams


def load_colmap_cameras(path: str | Path) -> dict[int, CentralCamera]:
    """All cameras of a COLMAP cameras.txt, by camera id (principal point shifted to vbm's convention)."""
    path, text = _read_text(path)
    return _parse_colmap(path, text)


def colmap_cameras_text(cameras: Mapping[int, CameraModel]) -> str:
    """cameras.txt text as COLMAP writes it (header comments, one line per camera, full precision)."""
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(cameras)}"]
    for cid in sorted(cameras):
        model, w, h, params = camera_to_colmap(cameras[cid])
        lines.append(" ".join([str(int(cid)), model, str(w), str(h)] + [repr(float(x)) for x in params]))
    return "\n".join(lines) + "\n"


def save_colmap_cameras(path: str | Path, cameras: Mapping[int, CameraModel]) -> Path:
    """Write a COLMAP cameras.txt atomically."""
    return atomic_write_text(path, colmap_cameras_text(cameras))


# ---------------------------------------------------------------- rig.yaml

def load_rig_with_calibration(path: str | Path) -> tuple[StereoRig, dict[str, Any] | None]:
    """(rig, calibration block or None) from a rig.yaml."""
    path, text = _read_text(path)
    data = _yaml_mapping(path, text)
    if "model" in data and "left" not in data:
        raise ConfigError("this is a single-camera file; a rig.yaml has left, right, R, t",
                          path=path, field="left")
    calib = data.get("calibration")
    if calib is not None and not isinstance(calib, dict):
        raise ConfigError("expected a mapping (rms_px, pairs_used, ...)", path=path, field="calibration")
    unknown = sorted(set(map(str, data)) - set(_RIG_KEYS) - {"calibration"})
    if unknown:
        raise ConfigError(f"unknown field; a rig.yaml has {', '.join(_RIG_KEYS)}, calibration",
                          path=path, field=unknown[0])
    try:
        rig = StereoRig.from_dict({k: v for k, v in data.items() if k != "calibration"})
    except ConfigError as err:
        raise _with_path(err, path) from None
    return rig, calib


def load_rig(path: str | Path) -> StereoRig:
    """A StereoRig from rig.yaml (``left``, ``right`` camera fields, ``R`` 3×3, ``t`` metres)."""
    return load_rig_with_calibration(path)[0]


def save_rig(path: str | Path, rig: StereoRig, calibration: Mapping[str, Any] | None = None) -> Path:
    """Write rig.yaml atomically (X_right = R X_left + t, metres)."""
    d = _plain(rig.to_dict())
    if calibration:
        d["calibration"] = _plain(dict(calibration))
    header = (f"# vbm stereo rig: X_right = R X_left + t (t in metres); baseline "
              f"{rig.baseline:.6g} m. Written by vbm {vbm.__version__}.\n")
    return atomic_write_text(path, header + _dump(d))


__all__ = ["load_camera", "load_camera_with_calibration", "save_camera", "save_opencv_yaml",
           "load_colmap_cameras", "save_colmap_cameras", "load_rig", "load_rig_with_calibration", "save_rig",
           "camera_file_hash", "camera_from_colmap", "camera_to_colmap", "sniff_camera_format",
           "COLMAP_MODELS", "COLMAP_PIXEL_OFFSET"]
