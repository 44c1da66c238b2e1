"""YAML configs: safe loading with clear errors, deep merging, and the repo's ``configs/`` folder.

Every tunable number lives in a YAML file under ``configs/`` (with a comment); a user's file
or ``--set``-style overrides are deep-merged over those defaults.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Mapping

import yaml

import vbm
from vbm.errors import ConfigError, InputError


def configs_dir() -> Path:
    """The repository's ``configs/`` folder, next to the ``vbm`` package."""
    return Path(vbm.__file__).resolve().parent.parent / "configs"


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Parse a YAML file with ``yaml.safe_load``; an empty file gives ``{}``.

    Raises InputError when the file is missing, unreadable, not YAML (naming the line), or
    its top level is not a mapping.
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
    try:
        data = yaml.safe_load(text)
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = err.problem or err.context or "invalid YAML"
        raise InputError(f"{where}invalid YAML ({problem})", path=path) from None
    except yaml.YAMLError as err:
        raise InputError(f"invalid YAML ({err})", path=path) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(f"expected a YAML mapping (key: value lines) at the top level, "
                         f"found a {type(data).__name__}", path=path)
    return data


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
