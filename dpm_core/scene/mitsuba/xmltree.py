"""Hardened reading of Mitsuba 3 scene XML into a resolved element tree.

Safety: ``defusedxml`` with DTDs forbidden (so no entity expansion, internal or external,
and no billion-laughs), files over :data:`MAX_XML_BYTES` refused, at most
:data:`MAX_DEPTH` nested elements, :data:`MAX_NODES` elements after ``<include>`` and
``<ref>`` expansion, ``<include>`` at most :data:`MAX_INCLUDE_DEPTH` deep and never outside
the top-level scene file's folder.

Resolution, in document order: ``<default name value>`` defines ``$name`` unless the caller's
``params`` already does; every attribute value has ``$name`` replaced; ``<include
filename>`` splices the children of the included file's ``<scene>``; ``<ref id>`` is
replaced by the element that declared that ``id`` (anywhere in the scene).

Element paths (for messages) are ``scene/shape[3]/bsdf/texture``: children of the root are
always indexed (0-based, counting siblings with the same tag, as the YAML key paths count
``shapes[3]``); deeper elements only when a sibling shares the tag. A property element is
named by its ``name`` attribute: ``scene/shape[0]/radius``.
"""

from __future__ import annotations

import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from xml.etree.ElementTree import ParseError

import defusedxml
import defusedxml.ElementTree as DET

from ..io import SceneError

MAX_XML_BYTES = 16 << 20
MAX_DEPTH = 64
MAX_NODES = 200_000
MAX_INCLUDE_DEPTH = 8
MAX_ATTR_CHARS = 4096

# Elements that hold a value rather than an object.
PROPERTY_TAGS = {"float", "integer", "boolean", "string", "rgb", "spectrum", "point", "vector",
                 "transform"}
_VAR = re.compile(r"\$([A-Za-z_][A-Za-z0-9_]*)")


@dataclass(eq=False)
class Node:
    """One resolved XML element; ``file`` is the file it was written in (for messages)."""

    tag: str
    attrs: dict[str, str]
    file: str
    path: str
    children: list["Node"] = field(default_factory=list)

    def get(self, key: str, default: str | None = None) -> str | None:
        return self.attrs.get(key, default)

    def props(self) -> dict[str, "Node"]:
        """Named children (properties and named nested objects), by ``name``."""
        out: dict[str, Node] = {}
        for c in self.children:
            name = c.attrs.get("name")
            if name is not None:
                if name in out:
                    fail(c, f"duplicate property {name!r}")
                out[name] = c
        return out


def fail(node: Node, msg: str) -> typing.NoReturn:
    raise SceneError(f"{node.file}: {node.path}: {msg}")


class _Reader:
    def __init__(self, top: Path, params: dict[str, str]):
        self.top_dir = top.resolve().parent
        self.params = dict(params)
        self.count = 0

    def read_file(self, path: Path, shown: str, depth: int, chain: tuple[Path, ...]):
        try:
            size = path.stat().st_size
        except OSError as e:
            raise SceneError(f"{shown}: cannot read: {e.strerror}") from None
        if size > MAX_XML_BYTES:
            raise SceneError(f"{shown}: scene XML larger than {MAX_XML_BYTES} bytes ({size} bytes)")
        data = path.read_bytes()
        try:
            root = DET.fromstring(data, forbid_dtd=True, forbid_entities=True, forbid_external=True)
        except defusedxml.DefusedXmlException as e:
            raise SceneError(f"{shown}: <root>: DTD and entity declarations are not allowed "
                             f"({type(e).__name__})") from None
        except ParseError as e:
            line = e.position[0] if getattr(e, "position", None) else "?"
            raise SceneError(f"{shown}: line {line}: invalid XML ({e})") from None
        _check_depth(root, shown)
        if root.tag != "scene":
            raise SceneError(f"{shown}: <root>: expected a <scene> element, got <{root.tag}>")
        version = root.attrib.get("version", "")
        if depth == 0 and not re.fullmatch(r"[23](\.\d+)*", version):
            raise SceneError(f"{shown}: scene: expected version=\"3.x\" (Mitsuba 3 XML), got {version!r}")
        node = Node("scene", {}, shown, "scene")
        self.children(root, node, path.resolve().parent, depth, chain + (path.resolve(),), top=True)
        return node

    def children(self, elem, parent: Node, folder: Path, depth: int, chain, top: bool = False):
        counts: dict[str, int] = {}
        tags = [c.tag for c in elem]
        for child in elem:
            tag = child.tag
            if not isinstance(tag, str):  # comments, processing instructions
                continue
            attrs = {k: self.substitute(v, parent, tag, k) for k, v in child.attrib.items()}
            k = counts.get(tag, 0)
            counts[tag] = k + 1
            if "name" in attrs and tag in PROPERTY_TAGS:
                step = attrs["name"]
            else:
                step = f"{tag}[{k}]" if top or tags.count(tag) > 1 else tag
            node = Node(tag, attrs, parent.file, f"{parent.path}/{step}")
            self.count += 1
            if self.count > MAX_NODES:
                fail(node, f"more than {MAX_NODES} elements")
            if tag == "default":
                name, value = attrs.get("name"), attrs.get("value")
                if not name or value is None:
                    fail(node, "<default> needs name and value attributes")
                self.params.setdefault(name, value)
                continue
            if tag == "include":
                self.include(node, folder, depth, chain, parent)
                continue
            self.children(child, node, folder, depth, chain)
            parent.children.append(node)

    def include(self, node: Node, folder: Path, depth: int, chain, parent: Node):
        name = node.get("filename")
        if not name:
            fail(node, "<include> needs a filename attribute")
        target = (folder / name).resolve()
        if Path(name).is_absolute() or self.top_dir not in target.parents:
            fail(node, f"include must stay inside the scene's folder {self.top_dir}, got {name!r}")
        if depth + 1 > MAX_INCLUDE_DEPTH or target in chain:
            fail(node, f"include cycle or nesting deeper than {MAX_INCLUDE_DEPTH}: {name!r}")
        if not target.is_file():
            fail(node, f"included file not found: {target}")
        sub = self.read_file(target, str(Path(node.file).parent / name), depth + 1, chain)
        parent.children.extend(sub.children)

    def substitute(self, value: str, parent: Node, tag: str, key: str) -> str:
        if len(value) > MAX_ATTR_CHARS:
            raise SceneError(f"{parent.file}: {parent.path}/{tag}: attribute {key!r} longer than "
                             f"{MAX_ATTR_CHARS} characters")

        def repl(m):
            if m.group(1) not in self.params:
                raise SceneError(f"{parent.file}: {parent.path}/{tag}: attribute {key!r}: undefined "
                                 f"parameter ${m.group(1)} (add <default name=\"{m.group(1)}\" value=...> "
                                 f"or pass it in params)")
            return self.params[m.group(1)]

        out = _VAR.sub(repl, value)
        if len(out) > MAX_ATTR_CHARS:
            raise SceneError(f"{parent.file}: {parent.path}/{tag}: attribute {key!r} longer than "
                             f"{MAX_ATTR_CHARS} characters after substitution")
        return out


def _check_depth(root, shown: str) -> None:
    stack = [(root, 1)]
    while stack:
        e, d = stack.pop()
        if d > MAX_DEPTH:
            raise SceneError(f"{shown}: <{e.tag}>: elements nested deeper than {MAX_DEPTH}")
        stack.extend((c, d + 1) for c in e)


def _resolve_refs(root: Node) -> None:
    ids: dict[str, Node] = {}
    stack = [root]
    while stack:
        n = stack.pop()
        if n.tag != "ref" and "id" in n.attrs:
            if n.attrs["id"] in ids:
                fail(n, f"duplicate id {n.attrs['id']!r}")
            ids[n.attrs["id"]] = n
        stack.extend(n.children)
    budget = [MAX_NODES]

    def visit(n: Node, on_path: set[int]) -> None:
        # ``on_path``: the elements between the root and ``n``; meeting one again is a cycle.
        on_path.add(id(n))
        for i, c in enumerate(n.children):
            budget[0] -= 1
            if budget[0] < 0:
                fail(c, f"more than {MAX_NODES} elements after <ref> expansion")
            if c.tag == "ref":
                rid = c.get("id")
                if rid not in ids:
                    fail(c, f"<ref> to unknown id {rid!r} (known: {sorted(ids)[:20]})")
                target = ids[rid]
                if id(target) in on_path:
                    fail(c, f"<ref> cycle through id {rid!r}")
                if c.get("name") is not None and target.get("name") != c.get("name"):
                    # The reference names the slot it fills (e.g. name="bsdf"): a shallow copy.
                    target = Node(target.tag, {**target.attrs, "name": c.get("name")}, target.file,
                                  target.path, target.children)
                n.children[i] = c = target
            if id(c) in on_path:
                fail(c, "<ref> cycle")
            visit(c, on_path)
        on_path.discard(id(n))

    visit(root, set())


def read_scene_tree(path: str | Path, params: dict | None = None) -> tuple[Node, dict[str, str]]:
    """Read, include, substitute and resolve a Mitsuba scene file. Returns the root node
    and the final parameter table (caller's ``params`` over the file's ``<default>``s)."""
    path = Path(path)
    given = {str(k): _param_text(v) for k, v in (params or {}).items()}
    reader = _Reader(path, given)
    root = reader.read_file(path, str(path), 0, ())
    _resolve_refs(root)
    return root, reader.params


def _param_text(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)
