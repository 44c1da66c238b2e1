"""vbm.config: safe YAML loading with located errors, deep merge, config lookup by name."""
from __future__ import annotations

from pathlib import Path

import pytest

import vbm
from vbm.config import configs_dir, load_config, load_yaml, merge
from vbm.errors import ConfigError, InputError


def test_load_yaml_reads_mapping_and_empty_file(tmp_path):
    p = tmp_path / "a.yaml"
    p.write_text("a: 1\nb:\n  c: [1, 2]\n")
    assert load_yaml(p) == {"a": 1, "b": {"c": [1, 2]}}
    (tmp_path / "empty.yaml").write_text("# only a comment\n")
    assert load_yaml(tmp_path / "empty.yaml") == {}


def test_load_yaml_parses_an_unchanged_file_once_and_hands_out_copies(tmp_path, monkeypatch):
    """``vbm track`` loads configs/track.yaml 2-3 times in its set-up (~50 ms of parsing each):
    the same text is parsed once; every caller gets its own copy; an edited file is parsed again."""
    import vbm.config as config
    calls = []
    parse = config.parse_yaml

    def counting(text, path=None):
        calls.append(path)
        return parse(text, path)
    monkeypatch.setattr(config, "parse_yaml", counting)
    p = tmp_path / "c.yaml"
    p.write_text("a:\n  b: 1\n  c: [1, 2]\n")
    first = load_yaml(p)
    first["a"]["c"].append(3)
    second = load_yaml(p)
    assert second == {"a": {"b": 1, "c": [1, 2]}} and len(calls) == 1
    assert load_config(p) == second and len(calls) == 1
    p.write_text("a:\n  b: 2\n")
    assert load_yaml(p) == {"a": {"b": 2}} and len(calls) == 2
    assert load_yaml(tmp_path / "c.yaml") == {"a": {"b": 2}} and len(calls) == 2


def test_load_yaml_missing_file_names_it(tmp_path):
    with pytest.raises(InputError, match="nope.yaml: file not found"):
        load_yaml(tmp_path / "nope.yaml")


def test_load_yaml_syntax_error_names_file_and_line(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("a: 1\nb: [1, 2\nc: 3\n")
    with pytest.raises(InputError) as e:
        load_yaml(p)
    msg = str(e.value)
    assert msg.startswith(str(p)) and "line 3" in msg


def test_load_yaml_refuses_python_tags(tmp_path):
    # safe_load only: a python/object tag must not construct anything
    p = tmp_path / "evil.yaml"
    p.write_text("a: !!python/object/apply:os.system ['echo hacked']\n")
    with pytest.raises(InputError, match="evil.yaml"):
        load_yaml(p)


def test_load_yaml_top_level_must_be_mapping(tmp_path):
    p = tmp_path / "list.yaml"
    p.write_text("- 1\n- 2\n")
    with pytest.raises(InputError, match="mapping"):
        load_yaml(p)


def test_merge_is_deep_and_does_not_mutate():
    base = {"a": 1, "b": {"c": 2, "d": {"e": 3}}, "l": [1, 2]}
    over = {"b": {"d": {"f": 4}, "c": 5}, "l": [9], "new": {"x": 1}}
    out = merge(base, over)
    assert out == {"a": 1, "b": {"c": 5, "d": {"e": 3, "f": 4}}, "l": [9], "new": {"x": 1}}
    assert base == {"a": 1, "b": {"c": 2, "d": {"e": 3}}, "l": [1, 2]}
    out["b"]["d"]["e"] = 100
    over["new"]["x"] = 7
    assert base["b"]["d"]["e"] == 3 and out["new"]["x"] == 1
    # a scalar replaces a mapping and vice versa
    assert merge({"a": {"b": 1}}, {"a": 2}) == {"a": 2}
    assert merge({"a": 2}, {"a": {"b": 1}}) == {"a": {"b": 1}}
    assert merge(base, None) == base


def test_configs_dir_is_next_to_package():
    assert configs_dir() == Path(vbm.__file__).resolve().parent.parent / "configs"
    assert configs_dir().is_dir()


def test_load_config_by_path_with_overrides(tmp_path):
    p = tmp_path / "track.yaml"
    p.write_text("features:\n  n: 1000\n  kind: orb\nseed: 0\n")
    cfg = load_config(p, {"features": {"n": 2000}})
    assert cfg == {"features": {"n": 2000, "kind": "orb"}, "seed": 0}


def test_load_config_by_bare_name():
    names = sorted(q.stem for q in configs_dir().glob("*.yaml"))
    if not names:
        pytest.skip("no configs/*.yaml yet")
    assert load_config(names[0]) == load_yaml(configs_dir() / f"{names[0]}.yaml")


def test_bare_name_is_not_shadowed_by_a_local_folder(tmp_path, monkeypatch):
    names = sorted(q.stem for q in configs_dir().glob("*.yaml"))
    if not names:
        pytest.skip("no configs/*.yaml yet")
    monkeypatch.chdir(tmp_path)
    (tmp_path / names[0]).mkdir()  # e.g. a run folder called "track" in the working directory
    assert load_config(names[0]) == load_yaml(configs_dir() / f"{names[0]}.yaml")


def test_load_config_unknown_name_lists_known():
    with pytest.raises(ConfigError, match="no config named 'surely_not_a_config'"):
        load_config("surely_not_a_config")
