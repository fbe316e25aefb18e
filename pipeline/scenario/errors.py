"""One-line scenario errors: `FILE: FIELD: what was expected (got VALUE)`.

`ScenarioError` carries the three parts; `format_path` writes a pydantic location as the dotted
field path users see (`plan.waypoints[3][0]`, union tags dropped); `explain` words one pydantic
error as "expected ..." with the offending value.
"""

from __future__ import annotations

import re
import typing

from pydantic import BaseModel

_MSG_LIMIT = 300
_FIELD_LIMIT = 160
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")  # fullmatch: "$" also matches before a final newline


def _one_line(text: str, limit: int) -> str:
    """Printable, single-line, bounded text (control characters escaped)."""
    s = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))
    return s if len(s) <= limit else s[: limit - 3] + "..."


class ScenarioError(Exception):
    """A scenario problem, reported as one line naming the file and field."""

    def __init__(self, file: str, field: str, message: str):
        file, field, message = _one_line(file, 500), _one_line(field, _FIELD_LIMIT), _one_line(message, _MSG_LIMIT)
        self.file, self.field, self.message = file, field, message
        super().__init__(f"{file}: {field}: {message}")


def _tags():
    from .schema import UNION_TAGS

    return UNION_TAGS


def format_path(loc) -> str:
    """('plan', 'waypoints', 3, 0) -> 'plan.waypoints[3][0]'; odd keys shown as ['...']."""
    tags = _tags()
    parts: list[str] = []
    prev = None
    for item in loc:
        if isinstance(prev, str) and prev in tags and isinstance(item, str) and item in tags[prev]:
            prev = None
            continue  # a union tag, not a field
        if item == "[key]":
            continue  # pydantic's marker for "the key of the previous item"
        if isinstance(item, int) and not isinstance(item, bool):
            parts.append(f"[{item}]")
        elif isinstance(item, str) and _IDENT.fullmatch(item) and len(item) <= 60:
            parts.append(("." if parts else "") + item)
        else:
            shown = repr(item)
            parts.append(f"[{shown[:40] + '...' if len(shown) > 40 else shown}]")
        prev = item
    return "".join(parts) or "(top level)"


def _unwrap_model(annotation):
    """The pydantic model inside an annotation (Optional/list/Annotated/Union), or None."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        m = _unwrap_model(arg)
        if m is not None:
            return m
    return None


def _allowed_fields(loc) -> list[str] | None:
    """Field names accepted at the mapping that holds loc[-1] (for 'unknown field' messages)."""
    from .schema import ScenarioFile

    tags = _tags()
    model = ScenarioFile
    prev = None
    for item in loc[:-1]:
        if isinstance(item, int):
            prev = item
            continue
        if isinstance(prev, str) and prev in tags and item in tags[prev]:
            model = tags[prev][item] or model
            prev = None
            continue
        f = model.model_fields.get(item) if isinstance(item, str) else None
        if f is None:
            return None
        model = _unwrap_model(f.annotation)
        if model is None:
            return None
        prev = item
    return list(model.model_fields)


def _shown(value) -> str:
    try:
        s = repr(value)
    except Exception:  # noqa: BLE001 - e.g. a recursive structure
        s = f"<{type(value).__name__}>"
    return s if len(s) <= 60 else s[:57] + "..."


def explain(err: dict) -> tuple[str | None, str]:
    """(field override or None, message) for one pydantic error."""
    from .schema import OBSTACLE_NAME_PATTERN
    from .vehicles import expected_types

    typ = err.get("type", "")
    ctx = err.get("ctx") or {}
    loc = err.get("loc", ())
    got = f" (got {_shown(err['input'])})" if "input" in err else ""
    if typ == "extra_forbidden":
        allowed = _allowed_fields(loc)
        return None, "unknown field" + (f" (expected one of: {', '.join(allowed)})" if allowed else "")
    if typ == "missing":
        return None, "required field is missing"
    if typ == "union_tag_not_found":
        return format_path(tuple(loc) + (ctx.get("discriminator", "type").strip("'"),)), \
            f"required field is missing (expected {expected_types()})"
    if typ == "union_tag_invalid":
        return None, f"expected type to be one of {ctx.get('expected_tags', '')} (got {_shown(ctx.get('tag'))})"
    if typ in ("too_short", "too_long"):
        n = ctx.get("min_length" if typ == "too_short" else "max_length")
        what = "at least" if typ == "too_short" else "at most"
        unit = "characters" if isinstance(err.get("input"), str) else "items"
        actual = ctx.get("actual_length")
        if actual is None and hasattr(err.get("input"), "__len__"):
            actual = len(err["input"])
        return None, f"expected {what} {n} {unit} (got {actual})"
    if typ in ("string_too_short", "string_too_long"):
        n = ctx.get("min_length" if typ == "string_too_short" else "max_length")
        what = "at least" if typ == "string_too_short" else "at most"
        return None, f"expected {what} {n} characters (got {len(err.get('input', ''))})"
    if typ == "string_pattern_mismatch":
        if loc and loc[-1] == "name" and len(loc) == 1:
            return None, "expected letters, digits, _ . - only, starting with a letter or digit" + got
        if ctx.get("pattern") == OBSTACLE_NAME_PATTERN:
            return None, ("expected printable characters without '/', control, separator, bidi or invisible "
                          "format characters (zero-width space, soft hyphen, ...)" + got)
        return None, f"expected text matching {ctx.get('pattern')}" + got
    bound = {"greater_than": ("gt", "greater than"), "greater_than_equal": ("ge", "greater than or equal to"),
             "less_than": ("lt", "less than"), "less_than_equal": ("le", "less than or equal to")}.get(typ)
    if bound and bound[0] in ctx:
        limit = ctx[bound[0]]
        shown = f"{limit:g}" if isinstance(limit, float) else str(limit)
        return None, f"expected {bound[1]} {shown}" + got
    if typ == "finite_number":
        return None, "expected a finite number" + got
    if typ in ("model_type", "model_attributes_type", "dict_type"):
        return None, "expected a mapping of fields" + got
    msg = str(err.get("msg", "invalid value"))
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    msg = msg.replace("Input should be", "expected").replace("Keys should be strings", "expected text keys")
    return None, msg + ("" if "(got " in msg else got)  # a validator's own message may show the value


# the names the single module used to export
_format_path = format_path
_explain = explain
