"""CAMPAIGN.yaml: the dives of a survey campaign and their per-dive settings.

Relative paths are resolved against the campaign file's folder, so a campaign folder can be
moved or shared (e.g. on a network filesystem that every worker mounts at the same path).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vbm.config import SETTING_FLOORS, SETTING_POSITIVE, check_settings, load_config, load_yaml, merge
from vbm.errors import ConfigError

_DIVE_KEYS = {"name", "video", "camera", "config", "ground_truth", "layout", "overrides",
              "start", "end", "stride"}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass(frozen=True)
class Dive:
    """One dive: its video, camera file, tracker config and optional ground truth."""

    name: str
    video: str
    camera: str
    config: str | None = None
    ground_truth: str | None = None  # a trajectory file (markers.csv, TUM, EuRoC, KITTI)
    layout: str | None = None        # a markers_layout.yaml: ground truth made by `vbm markers`
    overrides: dict[str, Any] = field(default_factory=dict)  # deep-merged over the tracker config
    start: float | None = None
    end: float | None = None
    stride: int = 1
    map: bool = False                # also run `vbm map` (dense cloud, mesh, ortho, DEM) into <dive>/map/


@dataclass(frozen=True)
class Campaign:
    """A named list of dives read from CAMPAIGN.yaml."""

    path: str
    dives: tuple[Dive, ...]


def _resolve(value: Any, base: Path, path: Path, fieldname: str) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise ConfigError(f"expected a path string, got {value!r}", path=path, field=fieldname)
    if "://" in value:  # an fsspec URL: left for the worker to open
        return value
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else (base / p).resolve())


def load_campaign(path: str | Path) -> Campaign:
    """Read and validate CAMPAIGN.yaml (``defaults:`` merged under every entry of ``dives:``)."""
    path = Path(path)
    data = load_yaml(path)
    base = path.resolve().parent
    unknown = set(data) - {"defaults", "dives"}
    if unknown:
        raise ConfigError(f"unknown top-level key(s) {sorted(unknown)}; expected 'defaults' and 'dives'",
                          path=path)
    defaults = data.get("defaults") or {}
    if not isinstance(defaults, dict):
        raise ConfigError("expected a mapping", path=path, field="defaults")
    entries = data.get("dives")
    if not isinstance(entries, list) or not entries:
        raise ConfigError("expected a non-empty list of dives", path=path, field="dives")
    dives: list[Dive] = []
    seen: set[str] = set()
    for i, entry in enumerate(entries):
        where = f"dives[{i}]"
        if not isinstance(entry, dict):
            raise ConfigError("expected a mapping like {name: ..., video: ...}", path=path, field=where)
        merged = {**defaults, **entry}
        bad = set(merged) - _DIVE_KEYS
        if bad:
            raise ConfigError(f"unknown key(s) {sorted(bad)}; expected some of {sorted(_DIVE_KEYS)}",
                              path=path, field=where)
        name = merged.get("name")
        if not isinstance(name, str) or not _NAME.match(name):
            raise ConfigError("expected a name of letters, digits, '.', '_' or '-' (it names the run folder)",
                              path=path, field=f"{where}.name")
        if name in seen:
            raise ConfigError(f"dive name '{name}' appears twice", path=path, field=f"{where}.name")
        seen.add(name)
        for key in ("video", "camera"):
            if not merged.get(key):
                raise ConfigError("is required (here or in defaults)", path=path, field=f"{where}.{key}")
        overrides = merged.get("overrides") or {}
        if not isinstance(overrides, dict):
            raise ConfigError("expected a mapping of tracker settings", path=path, field=f"{where}.overrides")
        config = _resolve(merged.get("config"), base, path, f"{where}.config")
        _check_overrides(config, overrides, path, where)
        stride = merged.get("stride", 1)
        if not isinstance(stride, int) or stride < 1:
            raise ConfigError("expected a whole number >= 1", path=path, field=f"{where}.stride")
        dives.append(Dive(
            name=name,
            video=_resolve(merged["video"], base, path, f"{where}.video"),
            camera=_resolve(merged["camera"], base, path, f"{where}.camera"),
            config=config,
            ground_truth=_resolve(merged.get("ground_truth"), base, path, f"{where}.ground_truth"),
            layout=_resolve(merged.get("layout"), base, path, f"{where}.layout"),
            overrides=overrides, start=merged.get("start"), end=merged.get("end"), stride=stride,
            map=_flag(merged.get("map", False), path, f"{where}.map"),
        ))
    return Campaign(path=str(path), dives=tuple(dives))


def _flag(value: Any, path: Path, field: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"expected true or false, got {value!r}", path=path, field=field)
    return value


def _check_overrides(config: str | None, overrides: dict[str, Any], path: Path, where: str) -> None:
    """Refuse unknown or mistyped tracker settings now, not when the dive runs (perhaps hours later)."""
    defaults = load_config("track")
    if config is not None and "://" not in config and Path(config).is_file():
        user = load_yaml(config)
        check_settings(defaults, user, source=config, floors=SETTING_FLOORS["track"],
                       positive=SETTING_POSITIVE["track"])
        defaults = merge(defaults, user)
    try:
        check_settings(defaults, overrides, source=path, prefix="", floors=SETTING_FLOORS["track"],
                       positive=SETTING_POSITIVE["track"])
    except ConfigError as err:
        raise ConfigError(f"{where}.overrides: {err.args[0].split(': ', 1)[1]}", path=path) from None
