"""Fast reading of a large obstacle list: one building per line, straight into columns.

pyyaml builds and resolves a Python node per value (~10 µs each here): 100,000 buildings, about
two million values, take tens of seconds, and one pydantic model per building another two. Most
large files (the bundled `city.yaml`, `bench/citygen.py`, `scripts/make_city.py`) write the
obstacle list in one canonical form, one flow mapping per line:

    obstacles:
      - {name: b1, box: {center: [X, Y], size: [LX, LY], yaw: W}, base: B, top: T}
      - {name: b2, polygon: [[X, Y], [X, Y], ...], base: B, top: T}

(`yaw` and `base` optional; exactly this key order and spacing; names made of letters, digits and
`_ . -` starting with a letter or `_`; plain decimal numbers). `split` recognises such a block
under a top-level `obstacles:` key — every line up to the next top-level key must be an item line,
a blank line or a comment line — and parses it with one regular expression into an
`ObstacleTable`. Every value it accepts means in YAML exactly what pyyaml would decode
(plain scalars: the names are checked against pyyaml's own implicit resolvers, numbers are
decimal literals that pyyaml and Python's float() read alike), and every obstacle it accepts
passes the schema's per-field rules (checked here in bulk: coordinate, size and yaw ranges, name
length and vertex count); the rest of the file, with the block's lines left blank (line numbers
unchanged) and the key's value replaced by a placeholder, goes through the general bounded
reader and the schema. Anything else — another layout, an unusual value, a building that breaks a
per-field rule, any YAML problem in the rest of the file — makes the fast path decline, and the
general reader handles the whole file as before (same result, same messages, only slower).
"""

from __future__ import annotations

import math
import re
import secrets

import numpy as np
import yaml

from .fields import MAX_COORD, MAX_ITEMS, MAX_NODES, MAX_OBSTACLES, MAX_POLYGON_VERTICES
from .table import ObstacleTable

# a decimal literal pyyaml (YAML 1.1) and float() read alike: no '+', no leading zeros, no '_',
# no exponent, no '-0' (an int -0 is 0, not -0.0)
_NUM = r"(?:-?(?:[1-9][0-9]{0,15}|0)\.[0-9]{1,20}|-?[1-9][0-9]{0,15}|0)"
_NAME = r"[A-Za-z_][A-Za-z0-9_.\-]{0,99}"
_P = rf"\[{_NUM}, {_NUM}\]"
_ITEM = re.compile(
    rf"(?P<ind> *)- \{{name: (?P<name>{_NAME}), "
    rf"(?:box: \{{center: \[(?P<cx>{_NUM}), (?P<cy>{_NUM})\], size: \[(?P<sx>{_NUM}), (?P<sy>{_NUM})\]"
    rf"(?:, yaw: (?P<yaw>{_NUM}))?\}}"
    rf"|polygon: \[(?P<pts>{_P}(?:, {_P})*)\])"
    rf"(?:, base: (?P<base>{_NUM}))?, top: (?P<top>{_NUM})\}} *")
_NUM_RE = re.compile(_NUM)
_KEY_LINE = re.compile(r"obstacles: *(?:#.*)?")
_SKIP_LINE = re.compile(r" *(?:#.*)?")  # blank or comment-only
_RESOLVER = yaml.resolver.Resolver()
_STR_TAG = "tag:yaml.org,2002:str"


def _is_plain_str(name: str) -> bool:
    """pyyaml resolves this plain scalar to a string (not a bool, null, number, ...)."""
    return _RESOLVER.resolve(yaml.ScalarNode, name, (True, False)) == _STR_TAG


def _floats(strings) -> np.ndarray:
    return np.fromiter(map(float, strings), dtype=float, count=len(strings))


def split(text: str) -> tuple[str, ObstacleTable, int, str] | None:
    """(rest of the text, the obstacles, their YAML node count, placeholder) or None (decline).

    The rest is `text` with the block's item lines blank and `obstacles:` given the placeholder
    scalar; the caller must find exactly that placeholder as the top-level `obstacles` value."""
    lines = text.split("\n")
    try:
        k = lines.index("obstacles:")
    except ValueError:
        k = next((i for i, ln in enumerate(lines) if ln.startswith("obstacles:") and _KEY_LINE.fullmatch(ln)), None)
        if k is None:
            return None
    j = k + 1
    items: list[int] = []
    while j < len(lines):
        ln = lines[j]
        if ln.startswith(" ") or ln.startswith("-") or ln == "" or ln.startswith("#"):
            if ln.lstrip(" ").startswith("- "):
                items.append(j)
            elif not _SKIP_LINE.fullmatch(ln):
                return None
            j += 1
            continue
        if not (ln[0].isascii() and (ln[0].isalpha() or ln[0] == "_")):
            return None  # the block must end at a plain top-level key (or the end of the file)
        break
    if not items or len(items) > min(MAX_OBSTACLES, MAX_ITEMS):
        return None
    ms = [_ITEM.fullmatch(lines[i]) for i in items]
    if not all(ms):
        return None
    groups = [m.groupdict() for m in ms]
    if len({g["ind"] for g in groups}) != 1:
        return None
    names = [g["name"] for g in groups]
    check = {nm for nm in set(names) if nm[0] in _RESOLVER.yaml_implicit_resolvers}
    if None in _RESOLVER.yaml_implicit_resolvers:
        check = set(names)
    if not all(_is_plain_str(nm) for nm in check):
        return None
    tab, nodes = _columns(groups, names)
    if tab is None or nodes > MAX_NODES:
        return None
    placeholder = "sutm_fast_obstacles_" + secrets.token_hex(12)
    if placeholder in text:
        return None
    out = list(lines)
    out[k] = "obstacles: " + placeholder
    for i in items:
        out[i] = ""
    return "\n".join(out), tab, nodes, placeholder


def _columns(groups: list[dict], names: list[str]) -> tuple[ObstacleTable | None, int]:
    """The obstacle columns and the YAML node count; (None, 0) if a per-field rule is broken."""
    n = len(groups)
    has_box = np.fromiter((g["cx"] is not None for g in groups), dtype=bool, count=n)
    boxes = [g for g in groups if g["cx"] is not None]
    polys = [g for g in groups if g["cx"] is None]
    center = np.full((n, 2), np.nan)
    size = np.full((n, 2), np.nan)
    yaw = np.full(n, np.nan)
    bi = np.flatnonzero(has_box)
    if len(bi):
        center[bi, 0] = _floats([g["cx"] for g in boxes])
        center[bi, 1] = _floats([g["cy"] for g in boxes])
        size[bi, 0] = _floats([g["sx"] for g in boxes])
        size[bi, 1] = _floats([g["sy"] for g in boxes])
        yaw[bi] = _floats([g["yaw"] or "0.0" for g in boxes])
    count = np.zeros(n, dtype=np.int64)
    pts = [g["pts"] for g in polys]
    pi = np.flatnonzero(~has_box)
    if len(pi):
        count[pi] = np.fromiter((p.count("[") for p in pts), dtype=np.int64, count=len(pts))
    coords = _NUM_RE.findall(", ".join(pts)) if pts else []
    vertices = _floats(coords).reshape(-1, 2)
    base = _floats([g["base"] or "0.0" for g in groups])
    top = _floats([g["top"] for g in groups])
    # the schema's per-field rules (fields.Coord, Length, BoxFootprint.yaw, Obstacle.polygon)
    ok = (np.all(np.abs(center[bi]) <= MAX_COORD) and np.all(size[bi] > 0) and np.all(size[bi] <= MAX_COORD)
          and np.all(yaw[bi] >= -2 * math.pi) and np.all(yaw[bi] <= 2 * math.pi)
          and np.all(np.abs(vertices) <= MAX_COORD) and np.all(count <= MAX_POLYGON_VERTICES)
          and np.all(np.abs(base) <= MAX_COORD) and np.all(np.abs(top) <= MAX_COORD))
    if not ok:
        return None, 0
    has_yaw = sum(g["yaw"] is not None for g in boxes)
    has_base = sum(g["base"] is not None for g in groups)
    # YAML nodes (keys and values): a box item 15 (+2 yaw), a polygon item 7 + 3 K; +2 with base
    nodes = 15 * len(boxes) + 2 * has_yaw + 7 * len(polys) + 3 * int(count.sum()) + 2 * has_base
    tab = ObstacleTable(names=names, has_box=has_box, has_poly=~has_box, center=center, size=size, yaw=yaw,
                        vstart=np.cumsum(count) - count, vcount=count, vertices=vertices, base=base, top=top)
    return tab, nodes


def set_aside_obstacles(text: str) -> tuple[str, list[str], str] | None:
    """(rest, item lines, placeholder) of an already validated scenario text whose top-level
    `obstacles:` block is one flow mapping per line (`- {...}`, blank and comment lines allowed),
    or None. rest is the text without those lines and with the key's value a placeholder scalar: a
    writer can re-read the small rest with yaml, change it, dump it and put the item lines back
    verbatim under `obstacles:` (the same YAML), without decoding 100,000 buildings again."""
    lines = text.split("\n")
    k = next((i for i, ln in enumerate(lines) if ln.startswith("obstacles:") and _KEY_LINE.fullmatch(ln)), None)
    if k is None:
        return None
    items: list[int] = []
    j = k + 1
    while j < len(lines):
        ln = lines[j]
        if ln.startswith(" ") or ln.startswith("-") or ln == "" or ln.startswith("#"):
            s = ln.strip()
            if s.startswith("- {") and s.endswith("}"):
                items.append(j)
            elif not _SKIP_LINE.fullmatch(ln):
                return None
            j += 1
            continue
        break
    placeholder = "sutm_obstacles_" + secrets.token_hex(12)
    if not items or placeholder in text:
        return None
    block = [lines[i] for i in items]
    drop = set(items)
    out = [("obstacles: " + placeholder) if i == k else ln for i, ln in enumerate(lines) if i not in drop]
    return "\n".join(out), block, placeholder
