"""YAML parsing for every vbm reader: ``yaml.safe_load`` plus the checks a user file needs.

Beyond refusing Python tags (``safe_load`` does that), a user file is refused with one clear
line when it

- repeats a key in one mapping (``fx:`` twice: PyYAML keeps the last one silently);
- nests deeper than ``MAX_DEPTH`` (PyYAML's composer recurses, so thousands of ``[`` raise
  RecursionError);
- expands, with its aliases followed, to more than ``MAX_EXPANDED_NODES`` nodes (an "alias
  bomb": 1 KB of ``&a [*b, *b, ...]`` that becomes gigabytes when dumped to JSON) or uses
  an alias inside its own anchor (a recursive structure).

These are safety limits, not tunables: the largest config vbm ships has a few hundred nodes.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from vbm.errors import InputError

# A config, camera or layout file has at most a few thousand nodes (a 500-marker layout is
# ~4000); 200 000 leaves two orders of magnitude and is composed in well under a second.
MAX_EXPANDED_NODES = 200_000
# Real files nest at most ~5 levels; PyYAML recurses ~2 Python frames per level.
MAX_DEPTH = 64


class _Refused(Exception):
    """Raised inside the loader; turned into an InputError naming the file."""

    def __init__(self, message: str, mark: Any = None):
        super().__init__(message)
        self.mark = mark


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that bounds nesting depth and refuses duplicate keys."""

    def __init__(self, stream: Any):
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise _Refused(f"nested deeper than {MAX_DEPTH} levels", self.peek_event().start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, Any] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge" or not isinstance(key_node, yaml.ScalarNode):
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    hash(key)
                except TypeError:
                    continue
                if key in seen:
                    raise _Refused(f"duplicate key '{key}' (also on line {seen[key].line + 1}); "
                                   f"each key may appear once", key_node.start_mark)
                seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


def _expanded_size(root: yaml.Node) -> int:
    """Number of nodes once every alias is replaced by a copy of its anchor (iterative, memoised)."""
    size: dict[int, int] = {}
    on_path: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        if done:
            on_path.discard(key)
            children = _children(node)
            total = 1 + sum(size[id(c)] for c in children)
            size[key] = total
            if total > MAX_EXPANDED_NODES:
                raise _Refused(f"expands to more than {MAX_EXPANDED_NODES} values once its aliases "
                               f"(*name) are followed", node.start_mark)
            continue
        if key in size:
            continue
        if key in on_path:
            raise _Refused("an alias (*name) is used inside its own anchor (a recursive structure)",
                           node.start_mark)
        on_path.add(key)
        stack.append((node, True))
        for child in _children(node):
            if id(child) in on_path:
                raise _Refused("an alias (*name) is used inside its own anchor (a recursive structure)",
                               child.start_mark)
            if id(child) not in size:
                stack.append((child, False))
    return size[id(root)]


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def parse_yaml(text: str, path: str | Path | None = None) -> Any:
    """Parse one YAML document from ``text`` (None when empty) with the checks above.

    Raises InputError naming ``path`` and, where known, the line.
    """
    try:
        loader = _StrictLoader(text)   # the reader refuses control characters here already
    except yaml.YAMLError as err:
        raise InputError(f"invalid YAML ({str(err).splitlines()[0]})", path=path) from None
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _expanded_size(node)
        return loader.construct_document(node)
    except _Refused as err:
        where = f"line {err.mark.line + 1}: " if err.mark is not None else ""
        raise InputError(f"{where}{err}", path=path) from None
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = err.problem or err.context or "invalid YAML"
        raise InputError(f"{where}invalid YAML ({problem})", path=path) from None
    except yaml.YAMLError as err:
        raise InputError(f"invalid YAML ({str(err).splitlines()[0] if str(err) else 'parse error'})",
                         path=path) from None
    except RecursionError:
        raise InputError(f"nested too deeply (more than {MAX_DEPTH} levels)", path=path) from None
    except (ValueError, OverflowError, TypeError) as err:
        # e.g. a timestamp or !!int that safe_load cannot convert, or an unhashable mapping key
        raise InputError(f"invalid YAML value ({err})", path=path) from None
    finally:
        loader.dispose()
