"""pycolmap's bundled zlib must not corrupt the heap of later PNG/zlib writers (see vbm/_pycolmap.py).

Run in a subprocess: the failure mode is an abort (heap corruption), which would kill pytest itself.
"""
from __future__ import annotations

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import sys, zlib as _z  # noqa
    import vbm, vbm._pycolmap  # the order vbm guarantees: zlib, PIL, cv2, then pycolmap
    from vbm._pycolmap import pycolmap
    import numpy as np, cv2, zlib
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = sys.argv[1]
    img = (np.arange(256 * 256 * 3) % 251).astype(np.uint8).reshape(256, 256, 3)
    assert cv2.imwrite(out + "/cv2.png", img)
    back = cv2.imread(out + "/cv2.png")
    assert back is not None and (back == img).all(), "cv2 PNG did not read back"
    from vbm.io.colmap_images import encode_png   # ISA-L's deflate (None without isal: nothing to check)
    data = encode_png(img)
    assert data is None or (cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) == img).all()
    fig, ax = plt.subplots()
    ax.plot([0, 1, 2], [2, 0, 1])
    fig.savefig(out + "/mpl.png")
    plt.close(fig)
    m = cv2.imread(out + "/mpl.png")
    assert m is not None and m.shape[2] == 3
    data = np.random.default_rng(0).integers(0, 16, 10 * 1024 * 1024, dtype=np.uint8).tobytes()
    packed = zlib.compress(data, 6)
    assert zlib.decompress(packed) == data
    # pycolmap itself still works after all that
    cam = pycolmap.Camera(model="PINHOLE", width=10, height=10, params=[5.0, 5.0, 5.0, 5.0])
    assert cam.width == 10
    print("ok")
""")


def test_png_and_zlib_after_pycolmap(tmp_path):
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stderr[-2000:]}"
    assert proc.stdout.strip().endswith("ok")
    assert (tmp_path / "cv2.png").stat().st_size > 0 and (tmp_path / "mpl.png").stat().st_size > 0


def test_nothing_imports_pycolmap_directly():
    """Only vbm/_pycolmap.py may import pycolmap (it fixes the import order)."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    pattern = re.compile(r"^\s*(import\s+pycolmap|from\s+pycolmap\b)", re.MULTILINE)
    offenders = [str(p.relative_to(root)) for d in ("vbm", "cli", "bench") if (root / d).is_dir()
                 for p in (root / d).rglob("*.py")
                 if p != root / "vbm" / "_pycolmap.py" and pattern.search(p.read_text(encoding="utf-8"))]
    assert offenders == [], f"import pycolmap only via `from vbm._pycolmap import pycolmap`: {offenders}"
