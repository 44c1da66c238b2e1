"""YAML configs: safe loading with clear errors, deep merging, and the repo's ``configs/`` folder.

Every tunable number lives in a YAML file under ``configs/`` (with a comment); a user's file
or ``--set``-style overrides are deep-merged over those defaults.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Collection, Mapping

import vbm
from vbm.errors import ConfigError, InputError
from vbm.io.yaml_text import parse_yaml


def configs_dir() -> Path:
    """The repository's ``configs/`` folder, next to the ``vbm`` package."""
    return Path(vbm.__file__).resolve().parent.parent / "configs"


# parsed files by text: configs/track.yaml (~600 lines) takes ~50 ms of CPU to parse (pure-Python
# YAML) and ``vbm track`` loads it 2-3 times in its set-up (the CLI, track_video, its run); a file
# whose text is unchanged is parsed once per process and handed out as a deep copy
_PARSED: dict[tuple[str, str], Any] = {}
_PARSED_MAX = 32


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Parse a YAML file with ``vbm.io.yaml_text.parse_yaml``; an empty file gives ``{}``.

    Raises InputError when the file is missing, unreadable, not YAML (naming the line), or
    its top level is not a mapping. The file is read every time; its parse is reused while its
    text is the same (the caller gets its own copy).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("file not found", path=path) from None
    except IsADirectoryError:
        raise InputError("expected a YAML file, found a folder", path=path) from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read the file: {err}", path=path) from None
    key = (str(path), text)
    if key in _PARSED:
        return copy.deepcopy(_PARSED[key])
    data = parse_yaml(text, path)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError(f"expected a YAML mapping (key: value lines) at the top level, "
                         f"found a {type(data).__name__}", path=path)
    if len(_PARSED) >= _PARSED_MAX:
        _PARSED.clear()
    _PARSED[key] = data
    return copy.deepcopy(data)


def merge(base: Mapping[str, Any], override: Mapping[str, Any] | None) -> dict[str, Any]:
    """Deep merge: mappings merge key by key, anything else in ``override`` replaces ``base``.

    Neither input is modified; the result shares no mutable values with them.
    """
    out = copy.deepcopy(dict(base))
    for key, value in (override or {}).items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _resolve(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix.lower() in (".yaml", ".yml") or p.is_file() or len(p.parts) > 1:
        return p
    # A bare name such as "track" means configs/track.yaml.
    candidate = configs_dir() / f"{p.name}.yaml"
    if not candidate.exists():
        known = sorted(q.stem for q in configs_dir().glob("*.yaml")) if configs_dir().is_dir() else []
        raise ConfigError(f"no config named '{p.name}' (looked for {candidate}); "
                          f"known: {', '.join(known) or 'none'}", path=str(name_or_path))
    return candidate


def load_config(name_or_path: str | Path, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Load a config by bare name (``track`` -> ``configs/track.yaml``) or path, deep-merging ``overrides``."""
    return merge(load_yaml(_resolve(name_or_path)), overrides)


def _kind(value: Any) -> str | None:
    """The type a setting must keep when overridden (None: anything goes)."""
    if isinstance(value, bool):
        return "true or false"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, Mapping):
        return "a mapping"
    return None


def _matches(kind: str, value: Any) -> bool:
    if value is None:           # null keeps a default's meaning of "not set" / "automatic"
        return True
    return {"true or false": lambda v: isinstance(v, bool),
            "a number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
            "a string": lambda v: isinstance(v, str),
            "a list": lambda v: isinstance(v, list),
            "a mapping": lambda v: isinstance(v, Mapping)}[kind](value)


# The lowest value of a config's numbers (dotted key, or "*" for every number): configs/track.yaml's
# numbers all count or measure something (sizes, pixel thresholds, iterations, times, weights), so
# none may be negative - a negative one reaches OpenCV's or Ceres' own checks, which abort the run
# with their traceback - except where a sign means something (``fast_klt_levels: -1``: off).
SETTING_FLOORS: dict[str, dict[str, float]] = {
    "track": {"*": 0.0, "refinement.fast_klt_levels": -1.0},
    "map": {"*": 0.0},
    # calibrate / markers: counts, sizes, tolerances and weights only (none has a default below 0)
    "calibrate": {"*": 0.0},
    "markers": {"*": 0.0},
    # rt3dp: the search window's lower edges are offsets (negative by design)
    "rt3dp": {"*": 0.0, "search_model.x_min_px": float("-inf"), "search_model.y_min_px": float("-inf")},
}

# Numbers that must also not be 0 (dotted key, or "*.LEAF" for that key in every section): a Huber
# scale of 0 makes every residual cost nothing, so the BA silently leaves the map as it was
# (sample_data with mapping.huber_px 0: exit 0, ATE 1.38 vs 0.19 mm); a 0 px KLT window or
# reference width fails inside OpenCV or divides by zero.
SETTING_POSITIVE: dict[str, tuple[str, ...]] = {
    "track": ("*.huber_px", "klt.window", "refinement.klt_window", "frontend.pixel_reference_width",
              "frontend.auto_width"),
    # configs/map.yaml: sizes, counts and factors that a 0 turns into a division by zero, an empty
    # window or an empty grid (``depth.scale: 0`` failed as a ZeroDivisionError, ``window_px`` in OpenCV)
    "map": ("depth.scale", "depth.neighbours", "depth.baseline_ratio", "depth.plane_step_px", "depth.max_planes",
            "depth.window_px", "depth.min_views", "depth.max_keyframes", "depth.max_spacing_ratio",
            "fusion.voxel_gsd", "fusion.truncation_voxels", "fusion.max_surface_voxels", "gsd.auto_factor",
            "gsd.min_m", "gsd.max_m", "raster.max_pixels", "raster.scale_bar_fraction", "coverage.max_cells",
            "coverage.min_views", "rugosity.cell_m", "rugosity.resolution_gsd", "alignment.t_max_diff",
            "gcp.max_frames", "gcp.min_views", "gcp.min_fiducials", "gcp.outlier_factor"),
}


def check_settings(defaults: Mapping[str, Any], overrides: Mapping[str, Any] | None,
                   source: str | Path | None = None, prefix: str = "",
                   floors: Mapping[str, float] | None = None, positive: Collection[str] = ()) -> None:
    """Refuse an override key that the defaults do not have, a value of another type, a number
    below its floor (``floors``: see ``SETTING_FLOORS``) or a number <= 0 where it must be
    positive (``positive``: see ``SETTING_POSITIVE``).

    A misspelt key (``trackng:``) would otherwise be accepted and silently ignored, and a string
    where a number belongs would fail deep inside the run. Keys are named dotted
    (``tracking.min_inliers``); ``source`` is the file the overrides came from.
    """
    if overrides is None:
        return
    if not isinstance(overrides, Mapping):
        raise ConfigError(f"expected a mapping of settings, got {_value_text(overrides)}", path=source,
                          field=prefix.rstrip(".") or None)
    for key, value in overrides.items():
        name = f"{prefix}{key}"
        if key not in defaults:
            known = ", ".join(sorted(str(k) for k in defaults))
            where = f"section '{prefix.rstrip('.')}'" if prefix else "the top level"
            raise ConfigError(f"unknown setting; {where} has: {known}", path=source, field=name)
        base = defaults[key]
        kind = _kind(base)
        if kind is None:
            continue
        if not _matches(kind, value):
            raise ConfigError(f"expected {kind} (default {_value_text(base)}), got {_value_text(value)}",
                              path=source, field=name)
        if kind == "a number" and value is not None and floors:
            low = floors.get(name, floors.get("*"))
            if low is not None and value < low:
                raise ConfigError(f"expected a number >= {low:g} (default {_value_text(base)}), got "
                                  f"{_value_text(value)}", path=source, field=name)
        if kind == "a number" and value is not None and value <= 0 and (
                name in positive or f"*.{key}" in positive):
            raise ConfigError(f"expected a number > 0 (default {_value_text(base)}), got {_value_text(value)}",
                              path=source, field=name)
        if kind == "a mapping" and value is not None:
            check_settings(base, value, source, prefix=f"{name}.", floors=floors, positive=positive)


def _value_text(value: Any) -> str:
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, list):
        return "a list"
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def load_user_config(name: str, path: str | Path | None) -> dict[str, Any]:
    """A user's ``--config`` file for configs/NAME.yaml (``{}`` without one), checked by ``check_settings``.

    Returns only the user's settings (the caller merges them over the defaults).
    """
    if path is None:
        return {}
    data = load_yaml(path)
    check_settings(load_config(name), data, source=path, floors=SETTING_FLOORS.get(name),
                   positive=SETTING_POSITIVE.get(name, ()))
    return data
