"""Every file reader under random bytes and random mutations of a valid file (issue 18).

Each case must give a valid result or one ``VbmError`` (the CLI's one ``vbm: error:`` line),
never another exception (a traceback), a hang (bounded by hypothesis' per-case deadline) or a
change to the input file. The default run tries a few tens of cases per reader; set
``VBM_FUZZ_EXAMPLES=500`` for a long run. The per-case deadline (60 s, for a loaded machine and
the first call's imports) turns a hang into a failure.
"""
from __future__ import annotations

import os
import tempfile
from datetime import timedelta
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vbm.errors import VbmError

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "sample_data"

EXAMPLES = int(os.environ.get("VBM_FUZZ_EXAMPLES", "10"))
# the default run draws the same cases every time (CI must not fail at random); a long run
# (VBM_FUZZ_EXAMPLES set) explores new ones
DERANDOMIZE = "VBM_FUZZ_EXAMPLES" not in os.environ


def _seed_files() -> dict[str, tuple[str, bytes]]:
    """(file name, valid content) for every reader, made from sample_data and vbm's own writers."""
    from vbm.camera import camera_from_dict
    from vbm.io.camera_file import save_camera
    from vbm.io.ply import write_point_cloud
    from vbm.io.trajectory import read_trajectory, write_tum

    cam = camera_from_dict({"model": "opencv", "width": 640, "height": 480, "fx": 520.0, "fy": 521.0,
                            "cx": 319.5, "cy": 239.5, "k1": -0.1, "k2": 0.02, "p1": 0.001, "p2": 0.0, "k3": 0.0})
    gt_lines = (SAMPLE / "ground_truth.csv").read_text().splitlines()[:30]
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        save_camera(t / "cv.yml", cam, fmt="opencv")
        save_camera(t / "cameras.txt", cam, fmt="colmap")
        (t / "gt.csv").write_text("\n".join(gt_lines) + "\n")
        write_tum(t / "gt.tum", read_trajectory(t / "gt.csv"))
        write_point_cloud(t / "map.ply", np.random.default_rng(0).uniform(-1, 1, (20, 3)))
        seeds = {name: (name, (t / name).read_bytes()) for name in ("cv.yml", "cameras.txt", "gt.csv", "gt.tum",
                                                                   "map.ply")}
    tum = seeds["gt.tum"][1].decode().splitlines()
    seeds["gt_euroc.csv"] = ("gt_euroc.csv", ("#timestamp,p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],"
                                             "q_RS_x [],q_RS_y [],q_RS_z []\n" + "".join(
        f"{int(float(w[0]) * 1e9)},{w[1]},{w[2]},{w[3]},{w[7]},{w[4]},{w[5]},{w[6]}\n"
        for w in (ln.split() for ln in tum if ln and not ln.startswith("#")))).encode())
    seeds["gt_kitti.txt"] = ("gt_kitti.txt", "".join(
        " ".join(["1", "0", "0", str(0.01 * i), "0", "1", "0", "0", "0", "0", "1", "0"]) + "\n"
        for i in range(10)).encode())
    seeds["camera.yaml"] = ("camera.yaml", (SAMPLE / "camera_true.yaml").read_bytes())
    seeds["layout.yaml"] = ("layout.yaml", (SAMPLE / "markers_layout.yaml").read_bytes())
    seeds["scenario.yaml"] = ("scenario.yaml", b"extends: basin\nfps: 15\nduration_s: 2\n")
    seeds["campaign.yaml"] = ("campaign.yaml", (
        f"defaults: {{camera: {SAMPLE / 'camera_true.yaml'}}}\n"
        f"dives:\n  - {{name: d1, video: {SAMPLE / 'video.mp4'}, overrides: {{tracking: {{min_inliers: 30}}}}}}\n"
        f"  - {{name: d2, video: {SAMPLE / 'video.mp4'}, stride: 2}}\n").encode())
    seeds["mesh.ply"] = ("mesh.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                         b"property float y\nproperty float z\nelement face 1\nproperty list uchar int "
                         b"vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    return seeds


SEEDS = _seed_files()


def _surface(p: Path):
    from vbm.evaluate.map_accuracy import ReferenceSurface
    return ReferenceSurface(p).distance(np.zeros((2, 3)))


def _readers() -> dict[str, tuple[str, Callable[[Path], object]]]:
    from vbm.batch.campaign import load_campaign
    from vbm.io.camera_file import load_camera
    from vbm.io.ply import read_point_cloud
    from vbm.io.trajectory import read_trajectory
    from vbm.markers.layout import load_layout
    from vbm.simulate.dataset import load_scenario

    return {
        "camera yaml": ("camera.yaml", load_camera),
        "camera FileStorage": ("cv.yml", load_camera),
        "camera COLMAP": ("cameras.txt", load_camera),
        "trajectory vbm csv": ("gt.csv", read_trajectory),
        "trajectory TUM": ("gt.tum", lambda p: read_trajectory(p, "tum")),
        "trajectory EuRoC": ("gt_euroc.csv", lambda p: read_trajectory(p, "euroc")),
        "trajectory KITTI": ("gt_kitti.txt", lambda p: read_trajectory(p, "kitti", fps=10.0)),
        "layout": ("layout.yaml", load_layout),
        "scenario": ("scenario.yaml", load_scenario),
        "campaign": ("campaign.yaml", load_campaign),
        "PLY point cloud": ("map.ply", read_point_cloud),
        "PLY reference surface": ("mesh.ply", _surface),
    }


READERS = _readers()


@st.composite
def mutated(draw: st.DrawFn, seed: bytes) -> bytes:
    """A valid file with a few random edits: byte flips, cuts, insertions, duplicated or dropped lines."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "truncate", "insert", "dup_line", "drop_line", "digit"]))
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        if op == "flip":
            data[i] = draw(st.integers(0, 255))
        elif op == "truncate":
            del data[i:]
        elif op == "insert":
            data[i:i] = draw(st.sampled_from([b"\x00", b"nan", b"-", b"1e999", b": ", b"[", b"{", b"\n", b"&a ",
                                              b"*a", b"!!python/object:os.system ", b"\xff\xfe", b"  "]))
        else:
            lines = bytes(data).split(b"\n")
            k = draw(st.integers(0, len(lines) - 1))
            if op == "dup_line":
                lines.insert(k, lines[k])
            elif op == "drop_line":
                del lines[k]
            else:  # change a number's digits
                lines[k] = lines[k].replace(b"0", draw(st.sampled_from([b"9", b"-0", b"0.0.0", b""])))
            data = bytearray(b"\n".join(lines))
    return bytes(data)


def _check(reader: Callable[[Path], object], name: str, content: bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / name
        p.write_bytes(content)
        try:
            reader(p)
        except VbmError as err:
            assert "\n" not in str(err), f"a multi-line message: {err!r}"
            assert str(err).strip(), "an empty message"
            assert "np.float" not in str(err) and "np.int" not in str(err), f"a numpy repr in: {err}"
        assert p.read_bytes() == content, "the reader changed its input file"


@pytest.mark.parametrize("kind", list(READERS))
@settings(max_examples=EXAMPLES, derandomize=DERANDOMIZE, deadline=timedelta(seconds=60), suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_reader_survives_mutations_of_a_valid_file(kind, data):
    name, reader = READERS[kind]
    _check(reader, name, data.draw(mutated(SEEDS[name][1])))


@pytest.mark.parametrize("kind", list(READERS))
@settings(max_examples=max(5, EXAMPLES // 2), derandomize=DERANDOMIZE, deadline=timedelta(seconds=60), suppress_health_check=[HealthCheck.too_slow])
@given(content=st.binary(max_size=400))
def test_reader_survives_random_bytes(kind, content):
    name, reader = READERS[kind]
    _check(reader, name, content)


@pytest.mark.parametrize("kind", list(READERS))
def test_the_unmutated_seed_is_read(kind):
    """The seeds are valid files: the mutations start from something each reader accepts."""
    name, reader = READERS[kind]
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / name
        p.write_bytes(SEEDS[name][1])
        reader(p)


# inputs a long fuzz run found to crash the process or raise a non-vbm error (kept as fixed cases)
CRASHERS = {
    "FileStorage whose top level is a sequence (OpenCV assertion in getNode)":
        ("camera FileStorage", SEEDS["cv.yml"][1].replace(b"%YAML:1.0\n", b"%YAML:1.0\n-\x00-\n", 1)),
    "FileStorage matrix whose data is not numbers":
        ("camera FileStorage", SEEDS["cv.yml"][1].replace(b"data: [ 520.", b"data: [ {a: 1}, 520.", 1)),
    "PLY with a property named twice":
        ("PLY point cloud", SEEDS["map.ply"][1].replace(b"property double x\n", b"property double x\n" * 2, 1)),
    "PLY mesh whose face list runs past the file (Open3D segfault)":
        ("PLY reference surface", SEEDS["mesh.ply"][1].replace(b"3 0 1 2", b"200 0 1 2")),
    "binary PLY mesh with a face count far beyond its data":
        ("PLY reference surface", b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
         b"property float y\nproperty float z\nelement face 1000000\nproperty list uchar int vertex_indices\n"
         b"end_header\n" + np.zeros(9, np.float32).tobytes() + b"\x03" + np.array([0, 1, 2], np.int32).tobytes()),
}


@pytest.mark.parametrize("case", list(CRASHERS))
def test_reader_refuses_inputs_that_once_crashed_it(case):
    kind, content = CRASHERS[case]
    name, reader = READERS[kind]
    _check(reader, name, content)
