"""``vbm rescale-camera``: a camera file for another image size with the same field of view."""
from __future__ import annotations

import click

from cli.common import info


@click.command("rescale-camera", epilog="Example: vbm rescale-camera gopro_4k.yaml --size 1920x1080 -o gopro_1080.yaml")
@click.argument("camera", type=click.Path(dir_okay=False))
@click.option("--size", required=True, metavar="WxH", help="Image size of the new camera file, e.g. 1920x1080.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Camera file to write (vbm YAML).")
def command(camera: str, size: str, output: str) -> None:
    """Write CAMERA scaled to --size: focal lengths and principal point scale, the distortion and a
    flat port's housing stay. The aspect ratio must stay (a crop or another sensor mode needs its
    own calibration). `vbm track` does the same on its own when a video's size differs."""
    from vbm.config import load_config
    from vbm.errors import ConfigError
    from vbm.io.camera_file import load_camera, save_camera

    try:
        w, h = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise ConfigError(f"expected WIDTHxHEIGHT in pixels, got {size!r}", field="size") from None
    if w <= 0 or h <= 0:
        raise ConfigError(f"expected a positive size, got {size!r}", field="size")
    cam = load_camera(camera)
    scaled, note = cam.fitted_to(w, h, float(load_config("track")["frontend"]["aspect_tolerance"]))
    save_camera(output, scaled, calibration={"source": f"vbm rescale-camera of {camera} ({cam.width}x{cam.height})"})
    info(note or f"{camera} is already {w}×{h}; copied")
    info(f"wrote {output}")
