"""Bounded YAML reading: hostile files fail fast with one line naming the field.

The file is read only up to `MAX_FILE_BYTES`; a pass over the YAML event stream (iterative, no
recursion, no construction) rejects nesting deeper than `MAX_DEPTH`, more than `MAX_NODES` values
once aliases are expanded, more than `MAX_ALIAS_NODES` of them reached through aliases (YAML bombs,
rejected before anything is built), recursive aliases, duplicate keys and integer literals too
long to convert. A decoded mapping handed to `parse_scenario` directly gets the same depth/size
walk (`check_tree`).
"""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from .errors import ScenarioError, format_path
from ..files import InputFileError, read_regular
from .fields import MAX_ALIAS_NODES, MAX_DEPTH, MAX_FILE_BYTES, MAX_INT_DIGITS, MAX_ITEMS, MAX_NODES

_LOADER_BASE = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml when available (faster)


class _BadValue(yaml.constructor.ConstructorError):
    """A scalar the YAML constructor could not decode (e.g. an impossible date)."""


class _Loader(_LOADER_BASE):
    """Safe loader whose value-decoding failures (ValueError etc. from the constructors) become
    YAML errors carrying the node's position."""

    def construct_object(self, node, deep=False):
        try:
            return super().construct_object(node, deep)
        except yaml.YAMLError:
            raise
        except (ValueError, TypeError, KeyError, AttributeError, OverflowError, IndexError) as exc:
            raise _BadValue(None, None, f"{type(exc).__name__}: {exc}",
                            node.start_mark) from None


# YAML 1.2 (core schema) reads 6e1 as the float 60; PyYAML's YAML 1.1 rules read it as the text '6e1'
_FLOAT_12 = re.compile(r"^[-+]?[0-9]+[eE][-+]?[0-9]+$")
_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_12, list("-+0123456789"))

_RESOLVER = yaml.resolver.Resolver()
_INT_TAG = "tag:yaml.org,2002:int"
_FLOAT_TAG = "tag:yaml.org,2002:float"
# plain scalars that YAML 1.1 (PyYAML) reads as numbers but YAML 1.2 as text, or as another
# number: digit separators (6_0 -> 60), base 60 (1:30 -> 90), leading-zero octal (010 -> 8),
# binary (0b11 -> 3). A user who wrote one almost never meant what YAML 1.1 makes of it.
_YAML11_NUMBER = re.compile(r"^[-+]?(?:[0-9][0-9_]*_[0-9_]*(?:\.[0-9_]*)?|\.?[0-9_]*_[0-9_]*"
                            r"|[0-9][0-9_]*(?::[0-5]?[0-9])+(?:\.[0-9_]*)?|0[0-7_]+|0b[01_]+)$")


class _Fail(Exception):
    def __init__(self, path, message):
        self.path, self.message = path, message


def _scan_yaml(text: str, find: tuple[int, int] | None = None):
    """One pass over the YAML events (no recursion, no construction): depth, expanded size,
    recursive aliases, duplicate keys, integer literal length. Raises _Fail(path, message).
    Returns the number of values once aliases are expanded; with `find=(line, column)` (0-based),
    the path of the node starting there instead (None if there is none)."""
    E = yaml.events
    stack: list[list] = []  # [kind 'map'|'seq', path, index-or-expect_key, keys{}, current key, anchor]
    anchor_size: dict[str, int] = {}
    open_anchors: set[str] = set()
    sizes: list[int] = []   # expanded node count per open collection
    total = 0
    aliased = 0   # values reached through aliases, expanded
    aliases = False
    loader = _LOADER_BASE(text)
    try:
        while loader.check_event():
            ev = loader.get_event()
            if isinstance(ev, (E.StreamStartEvent, E.StreamEndEvent, E.DocumentStartEvent, E.DocumentEndEvent)):
                continue
            if isinstance(ev, E.CollectionEndEvent):
                frame = stack.pop()
                size = sizes.pop()
                if frame[5] is not None:
                    anchor_size[frame[5]] = size
                    open_anchors.discard(frame[5])
                if sizes:
                    sizes[-1] += size
                _after_node(stack)
                continue
            # a node starts: where is it?
            is_key = False
            if not stack:
                path = ()
            elif stack[-1][0] == "seq":
                path = stack[-1][1] + (stack[-1][2],)
                stack[-1][2] += 1
                if stack[-1][2] > MAX_ITEMS:
                    raise _Fail(stack[-1][1], f"expected at most {MAX_ITEMS:,} items (got more)")
            elif stack[-1][2]:  # mapping, expecting a key
                is_key = True
                path = stack[-1][1] + ("<key>",)
            else:
                path = stack[-1][1] + (stack[-1][4],)
            mark = ev.start_mark
            if find is not None and mark is not None and (mark.line, mark.column) == find and not is_key:
                return path
            if isinstance(ev, E.AliasEvent):
                aliases = True
                if ev.anchor in open_anchors:
                    raise _Fail(path, f"expected no recursive alias (*{ev.anchor} refers to a node that contains it)")
                size = anchor_size.get(ev.anchor, 1)
                aliased += size
                if aliased > MAX_ALIAS_NODES:
                    raise _Fail(path, f"expected at most {MAX_ALIAS_NODES:,} values reached through YAML "
                                      f"aliases (a YAML bomb?)")
            elif isinstance(ev, E.ScalarEvent):
                size = 1
                tag = ev.tag
                if ev.implicit[0] and (tag is None or tag == "!"):
                    tag = _RESOLVER.resolve(yaml.ScalarNode, ev.value, (True, False))
                if tag in (_INT_TAG, "!!int") and len(ev.value) > MAX_INT_DIGITS:
                    raise _Fail(path, f"expected a number of at most {MAX_INT_DIGITS} digits "
                                      f"(got {len(ev.value)} characters)")
                if (ev.implicit[0] and not ev.style and tag in (_INT_TAG, _FLOAT_TAG)
                        and _YAML11_NUMBER.match(ev.value)):
                    raise _Fail(path, f"expected a plain decimal number, or text in quotes (got {ev.value}, which "
                                      f"YAML 1.1 reads as {yaml.safe_load(ev.value)!r}: write that, or quote it)")
                if ev.anchor is not None:
                    anchor_size[ev.anchor] = 1
            else:  # collection start
                size = 1
                if len(stack) + 1 > MAX_DEPTH:
                    raise _Fail(path, f"expected at most {MAX_DEPTH} levels of nesting")
            total += size
            if total > MAX_NODES:
                raise _Fail(path, f"expected at most {MAX_NODES:,} values in the file" +
                            (" once YAML aliases are expanded (a YAML bomb?)" if aliases else ""))
            if is_key:
                frame = stack[-1]
                key = ev.value if isinstance(ev, E.ScalarEvent) else "?"
                if isinstance(ev, E.ScalarEvent) and key != "<<":
                    if key in frame[3]:
                        raise _Fail(frame[1] + (key,), f"expected each key once (duplicate; first at line {frame[3][key]})")
                    frame[3][key] = (mark.line + 1) if mark is not None else "?"
                    if len(frame[3]) > MAX_ITEMS:
                        raise _Fail(frame[1], f"expected at most {MAX_ITEMS:,} items (got more)")
                frame[4] = key
            if isinstance(ev, E.CollectionStartEvent):
                if ev.anchor is not None:
                    open_anchors.add(ev.anchor)
                kind = "map" if isinstance(ev, E.MappingStartEvent) else "seq"
                stack.append([kind, path, True if kind == "map" else 0, {}, None, ev.anchor])
                sizes.append(size)
                continue
            if sizes:
                sizes[-1] += size
            _after_node(stack)
    finally:
        loader.dispose()
    return None if find is not None else total


def _after_node(stack) -> None:
    """A node just ended inside the top frame: a mapping alternates key / value."""
    if not stack or stack[-1][0] != "map":
        return
    stack[-1][2] = not stack[-1][2]


def read_yaml(path: Path) -> tuple[dict, str]:
    """Read, bound-check and decode a YAML file: (mapping, text)."""
    text = read_text(path)
    return decode(text, str(path)), text


def read_text(path: Path) -> str:
    """The file's text: at most MAX_FILE_BYTES, UTF-8 (one-line errors otherwise)."""
    label = str(path)
    try:
        raw = read_regular(path, MAX_FILE_BYTES)
    except InputFileError as exc:
        raise ScenarioError(label, "(file)", str(exc)) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(label, "(file)", f"expected UTF-8 text (got byte 0x{raw[exc.start]:02x} "
                                             f"at offset {exc.start})") from None
    return text


def decode(text: str, label: str) -> dict:
    """The mapping of a YAML text, after the bounded event pass (one-line errors otherwise)."""
    try:
        _scan_yaml(text)
        data = yaml.load(text, Loader=_Loader)  # noqa: S506 - a safe loader
    except _Fail as exc:
        raise ScenarioError(label, format_path(exc.path), exc.message) from None
    except yaml.reader.ReaderError as exc:
        raise ScenarioError(label, "(yaml)", f"expected printable text (got character #x{exc.character:x} "
                                             f"at offset {exc.position}: {exc.reason})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "an unknown position"
        problem = getattr(exc, "problem", None) or "syntax error"
        if isinstance(exc, yaml.constructor.ConstructorError) and mark is not None:
            try:
                found = _scan_yaml(text, (mark.line, mark.column))
            except Exception:  # noqa: BLE001 - best effort: fall back to the position
                found = None
            if found is not None:
                raise ScenarioError(label, format_path(found),
                                    f"expected a value YAML can decode (got {problem} at {where})") from None
        raise ScenarioError(label, "(yaml)", f"malformed YAML at {where}: {problem}") from None
    except RecursionError:
        raise ScenarioError(label, "(yaml)", f"expected at most {MAX_DEPTH} levels of nesting") from None
    if not isinstance(data, dict):
        got = "an empty file" if data is None else f"a {type(data).__name__}"
        raise ScenarioError(label, "(top level)", f"expected a mapping of fields (got {got})")
    return data


def check_tree(data, label: str) -> None:
    """Bounded walk of decoded data (iterative): depth, item counts, total size; catches cycles."""
    stack = [(data, 0, ())]
    count = 0
    while stack:
        obj, depth, path = stack.pop()
        count += 1
        if count > MAX_NODES:
            raise ScenarioError(label, format_path(path), f"expected at most {MAX_NODES:,} values in all")
        if isinstance(obj, (dict, list, tuple)):
            if depth >= MAX_DEPTH:
                raise ScenarioError(label, format_path(path), f"expected at most {MAX_DEPTH} levels of nesting")
            if len(obj) > MAX_ITEMS:
                raise ScenarioError(label, format_path(path), f"expected at most {MAX_ITEMS:,} items (got {len(obj):,})")
            if isinstance(obj, dict):
                for k, v in obj.items():
                    stack.append((v, depth + 1, path + (k,)))
            else:
                for i, v in enumerate(obj):
                    stack.append((v, depth + 1, path + (i,)))


_read_yaml = read_yaml
_check_tree = check_tree
