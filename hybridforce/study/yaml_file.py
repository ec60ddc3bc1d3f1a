"""Reading a study YAML that may be hostile: bounded size, depth and alias expansion, no
duplicate keys.

:func:`read_study_yaml` reads a file in four passes, each bounded before the next starts:

1. the file's size against :data:`~hybridforce.limits.STUDY_FILE_BYTES` (from ``stat``,
   before a byte is read);
2. the YAML event stream (an iterative parser): nesting depth against
   :data:`~hybridforce.limits.YAML_DEPTH` (refused at the first level beyond it, before
   the parser's own limits can answer) and the number of nodes as written against
   :data:`~hybridforce.limits.YAML_NODES`;
3. the node graph: the number of nodes with every alias expanded (what the schema's
   validation would walk) against :data:`~hybridforce.limits.YAML_NODES`, so that a
   "billion laughs" file of a few hundred bytes is refused in milliseconds; a recursive
   alias is refused too;
4. duplicate keys in any mapping, an error naming both lines (YAML would keep the last one
   without a word).

Only then are Python values built, with the safe constructor (no tags, no code).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from hybridforce.errors import InputError
from hybridforce.limits import STUDY_FILE_BYTES, YAML_DEPTH, YAML_NODES

__all__ = ["read_study_yaml", "expanded_node_count", "duplicate_keys"]

#: The C parser when PyYAML was built with libyaml (about 20× faster), else the Python one.
_Loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_MERGE_TAG = "tag:yaml.org,2002:merge"


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [part for pair in node.value for part in pair]
    return []


def _syntax_error(path: Path, exc: yaml.YAMLError) -> InputError:
    mark = getattr(exc, "problem_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
    problem = getattr(exc, "problem", None) or str(exc).replace("\n", " ")
    return InputError(f"{path}: YAML syntax error{where}: {problem}")


def _check_events(text: str, path: Path) -> None:
    """Depth and written node count from the event stream (no recursion, no graph).

    The depth is refused at the first level beyond the bound, so that the message is ours
    whatever parser reads the file (libyaml stops by itself at 1,000 levels, the Python
    parser does not) and a hostile file is read no further than needed.
    """
    depth = nodes = 0
    max_depth = YAML_DEPTH.value()
    node_events = (yaml.ScalarEvent, yaml.AliasEvent, yaml.MappingStartEvent,
                   yaml.SequenceStartEvent)
    for event in yaml.parse(text, Loader=_Loader):
        if isinstance(event, node_events):
            nodes += 1
        if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            depth += 1
            if depth > max_depth:
                YAML_DEPTH.check(depth, f"{path} (line {event.start_mark.line + 1})")
        elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            depth -= 1
    YAML_NODES.check(nodes, str(path))


def expanded_node_count(root: yaml.Node) -> int:
    """Nodes of the tree that ``root`` stands for with every alias expanded.

    Each distinct node is visited once (an iterative depth-first walk, memoised), so the
    count of a "billion laughs" graph costs its few dozen nodes, not 10^9.

    Raises
    ------
    ValueError
        The graph has a cycle (a recursive alias such as ``&a [*a]``).
    """
    sizes: dict[int, int] = {}
    on_path: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, finished = stack.pop()
        key = id(node)
        if finished:
            on_path.discard(key)
            sizes[key] = 1 + sum(sizes[id(child)] for child in _children(node))
            continue
        if key in sizes:
            continue
        if key in on_path:
            line = node.start_mark.line + 1
            raise ValueError(f"the node at line {line} contains itself (a recursive alias)")
        on_path.add(key)
        stack.append((node, True))
        stack.extend((child, False) for child in _children(node) if id(child) not in sizes)
    return sizes[id(root)]


def duplicate_keys(root: yaml.Node) -> list[tuple[str, str, int, int]]:
    """Keys written twice in one mapping: ``(key path, key, first line, repeated line)``.

    Lines are 1-based; merge keys (``<<``) are not keys. Each node is inspected once.
    """
    found = []
    seen: set[int] = set()
    stack: list[tuple[yaml.Node, str]] = [(root, "")]
    while stack:
        node, where = stack.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        if isinstance(node, yaml.MappingNode):
            lines: dict[str, int] = {}
            for key, value in node.value:
                name = key.value if isinstance(key, yaml.ScalarNode) else None
                if name is not None and key.tag != _MERGE_TAG:
                    line = key.start_mark.line + 1
                    if name in lines:
                        found.append((where or "(top level)", name, lines[name], line))
                    else:
                        lines[name] = line
                child = f"{where}.{name}" if where else str(name)
                stack.append((value, child))
        elif isinstance(node, yaml.SequenceNode):
            stack.extend((item, f"{where}[{i}]") for i, item in enumerate(node.value))
    return sorted(found, key=lambda d: d[3])


def _read_text(path: Path) -> str:
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a study file")
    if not path.is_file():
        raise InputError(f"{path}: no such study file")
    STUDY_FILE_BYTES.check(path.stat().st_size, str(path))
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text (UTF-8) study YAML") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read the study file ({exc.strerror or exc})") \
            from None


def read_study_yaml(path: str | os.PathLike) -> tuple[Any, yaml.Node | None]:
    """The values of a study YAML and its node graph (for line numbers).

    Returns
    -------
    data : object
        What ``yaml.safe_load`` would give (None for an empty file).
    root : yaml.Node or None
        The composed document, whose nodes carry ``start_mark.line``.

    Raises
    ------
    InputError
        One line: missing file or a folder, too large, not UTF-8, a syntax error (with line
        and column), too deep, too many nodes as written or expanded, a recursive alias, or
        a key written twice in a mapping (with both lines).
    """
    path = Path(path)
    text = _read_text(path)
    try:
        _check_events(text, path)
        root = yaml.compose(text, Loader=_Loader)
    except yaml.YAMLError as exc:
        raise _syntax_error(path, exc) from None
    if root is None:
        return None, None
    try:
        count = expanded_node_count(root)
    except ValueError as exc:
        raise InputError(f"{path}: {exc}; a study file must be a tree") from None
    YAML_NODES.check(count, str(path))
    duplicates = duplicate_keys(root)
    if duplicates:
        raise InputError(f"{path}: " + "; ".join(
            f"key {name!r} of {where} is written twice, at line {first} and line {again}"
            for where, name, first, again in duplicates) + " (a key may appear once)")
    loader = _Loader("")
    try:
        return loader.construct_document(root), root
    except yaml.YAMLError as exc:
        raise _syntax_error(path, exc) from None
    finally:
        loader.dispose()
