"""Strict, bounded reading of a scene file's YAML.

On top of ``yaml.SafeLoader`` (no Python objects, ever), a scene file must be
at most ``MAX_BYTES`` of UTF-8 text without NUL bytes, with no anchors or
aliases (which is what makes "billion laughs" alias bombs impossible: the
decoded data is never larger than the text), no merge keys, no duplicate keys
at any depth (a second ``camera:`` is an error, not a silent win), string keys
only, and at most ``MAX_DEPTH`` levels of nesting (PyYAML's composer recurses,
so a deep document would otherwise end in a RecursionError). Every failure is
a one-line :class:`SceneError` naming the file and the line or key path.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml
from yaml.composer import Composer
from yaml.constructor import SafeConstructor
from yaml.events import AliasEvent, MappingEndEvent, ScalarEvent, SequenceEndEvent
from yaml.nodes import MappingNode, SequenceNode
from yaml.parser import Parser
from yaml.reader import Reader
from yaml.resolver import Resolver
from yaml.scanner import Scanner

from .limits import SceneError, clip, excerpt, one_line

# Scene files describe geometry by primitives and mesh references, never inline vertex data:
# the largest real one is ~10 KB. 1 MiB also keeps the pure-Python parser well under a second.
MAX_BYTES = 1 << 20
MAX_DEPTH = 32  # a scene needs 5 (shapes[i].material.albedo[c])


class _Reject(Exception):
    """A structural problem found while composing: (line, key path, message)."""

    def __init__(self, line: int, path: str, msg: str):
        super().__init__(msg)
        self.line, self.path, self.msg = line, path, msg


def _key(path: list) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "<root>"


class _StrictComposer(Composer):
    """A composer that tracks the key path and refuses aliases, anchors, merge keys,
    non-string and duplicate keys and deep nesting (the checks need the YAML nodes,
    which the constructor no longer sees)."""

    def __init__(self):
        Composer.__init__(self)
        self._path: list = []

    def compose_node(self, parent, index):
        event = self.peek_event()
        line = event.start_mark.line + 1
        if isinstance(event, AliasEvent) or getattr(event, "anchor", None) is not None:
            raise _Reject(line, _key(self._path), "YAML anchors and aliases are not allowed in scene files")
        if len(self._path) > MAX_DEPTH:
            raise _Reject(line, _key(self._path), f"nested deeper than {MAX_DEPTH} levels")
        return Composer.compose_node(self, parent, index)

    def compose_sequence_node(self, anchor):
        start = self.get_event()
        tag = start.tag if start.tag not in (None, "!") else self.resolve(SequenceNode, None, start.implicit)
        node = SequenceNode(tag, [], start.start_mark, None, flow_style=start.flow_style)
        index = 0
        while not self.check_event(SequenceEndEvent):
            self._path.append(index)
            node.value.append(self.compose_node(node, index))
            self._path.pop()
            index += 1
        node.end_mark = self.get_event().end_mark
        return node

    def compose_mapping_node(self, anchor):
        start = self.get_event()
        tag = start.tag if start.tag not in (None, "!") else self.resolve(MappingNode, None, start.implicit)
        node = MappingNode(tag, [], start.start_mark, None, flow_style=start.flow_style)
        seen: dict[str, int] = {}
        while not self.check_event(MappingEndEvent):
            event = self.peek_event()
            line = event.start_mark.line + 1
            if not isinstance(event, ScalarEvent) or getattr(event, "anchor", None) is not None:
                raise _Reject(line, _key(self._path), "mapping keys must be plain strings")
            key = self.compose_node(node, None)
            if key.tag == "tag:yaml.org,2002:merge":
                raise _Reject(line, _key(self._path), "YAML merge keys (<<) are not allowed in scene files")
            if key.tag != "tag:yaml.org,2002:str":
                raise _Reject(line, _key(self._path), f"mapping keys must be strings, got {excerpt(key.value)}")
            self._path.append(key.value)
            if key.value in seen:
                raise _Reject(line, _key(self._path), f"duplicate key at line {line} (first at line {seen[key.value]})")
            seen[key.value] = line
            value = self.compose_node(node, key)
            self._path.pop()
            node.value.append((key, value))
        node.end_mark = self.get_event().end_mark
        return node


class _StrictLoader(_StrictComposer, Reader, Scanner, Parser, SafeConstructor, Resolver):
    """Pure-Python reader, scanner and parser (as yaml.SafeLoader)."""

    def __init__(self, stream):
        Reader.__init__(self, stream)
        Scanner.__init__(self)
        Parser.__init__(self)
        _StrictComposer.__init__(self)
        SafeConstructor.__init__(self)
        Resolver.__init__(self)


if getattr(yaml, "__with_libyaml__", False):
    class _FastStrictLoader(_StrictComposer, yaml.cyaml.CParser, SafeConstructor, Resolver):
        """libyaml's scanner and parser (about 5x faster), the same strict composer on top."""

        def __init__(self, stream):
            yaml.cyaml.CParser.__init__(self, stream)
            _StrictComposer.__init__(self)
            SafeConstructor.__init__(self)
            Resolver.__init__(self)

    _LOADER: type = _FastStrictLoader
else:  # pragma: no cover - PyYAML built without libyaml
    _LOADER = _StrictLoader


def _line_of(data: bytes, offset: int) -> int:
    return data.count(b"\n", 0, offset) + 1


def read_scene_yaml(path: str | os.PathLike, label: str | None = None) -> Any:
    """Decode the scene file at ``path`` into plain data (dicts, lists, str, int, float,
    bool, None). ``label`` (default: the path) is how messages name the file."""
    path = Path(path)
    label = one_line(label if label is not None else str(path))
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_BYTES + 1)
    except (OSError, ValueError) as e:  # ValueError: a NUL byte in the path itself
        raise SceneError(f"{label}: <file>: cannot read ({getattr(e, 'strerror', None) or e})") from None
    if len(raw) > MAX_BYTES:
        raise SceneError(f"{label}: <file>: larger than {MAX_BYTES} bytes (a scene file references "
                         f"meshes, it does not inline them)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SceneError(f"{label}: line {_line_of(raw, e.start)}: not UTF-8 text "
                         f"(byte 0x{raw[e.start]:02x} at offset {e.start})") from None
    nul = text.find("\0")
    if nul >= 0:
        raise SceneError(f"{label}: line {text.count(chr(10), 0, nul) + 1}: NUL byte in a text file")
    loader = None
    try:
        loader = _LOADER(text)
        return loader.get_single_data()
    except _Reject as e:
        msg = e.msg if "line" in e.msg else f"{e.msg} (line {e.line})"
        raise SceneError(f"{label}: {e.path}: {msg}") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        if mark is None and isinstance(e, yaml.reader.ReaderError):
            where = f"line {text.count(chr(10), 0, e.position) + 1}"
        else:
            where = f"line {mark.line + 1}" if mark is not None else "<file>"
        what = getattr(e, "problem", None) or getattr(e, "reason", None) or type(e).__name__
        raise SceneError(f"{label}: {where}: invalid YAML ({clip(str(what))})") from None
    except (ValueError, OverflowError, RecursionError) as e:  # e.g. an int of > 4300 digits
        raise SceneError(f"{label}: <file>: invalid YAML value ({clip(str(e))})") from None
    finally:
        if loader is not None:
            loader.dispose()
