"""A small, safe filter language over episode metadata (`geohat-data edit keep --where`).

`length < 150 and success_step is not None`, `seed in [3, 5, 8]`, `'apple' in source_file`,
`not (label == 'grasped')`, `mshab.build_config_name == 'v3_sc1'`: comparisons (chained too),
`and` / `or` / `not`, `in` / `not in`, `is None` / `is not None`, constants and lists of them,
and `a.b` for a key inside a metadata object. The text is parsed with `ast` and evaluated node
by node over a whitelist; nothing is ever passed to `eval`, so no call, import or attribute of a
Python object can run.

A field is one of `FIELDS` or any key some episode's metadata has; another name is an error
that names it. An episode without the key reads it as None; an ordering comparison (`<`, `>=`,
...) with None is False (an episode with no success step does not match `success_step < 50`).
"""

from __future__ import annotations

import ast
import operator
from collections.abc import Callable, Iterable
from typing import Any

# Always known (None where an episode lacks them). `label` is the episode's label, or the
# MS-HAB event label the collector records as `mshab_label`.
FIELDS = (
    "index",
    "length",
    "start",
    "success_step",
    "seed",
    "source",
    "source_file",
    "trajectory",
    "label",
    "task",
)

_COMPARE: dict[type, Callable[[Any, Any], bool]] = {
    ast.Eq: operator.eq,
    ast.NotEq: operator.ne,
    ast.Lt: operator.lt,
    ast.LtE: operator.le,
    ast.Gt: operator.gt,
    ast.GtE: operator.ge,
    ast.In: lambda a, b: a in b,
    ast.NotIn: lambda a, b: a not in b,
    ast.Is: lambda a, b: a is b,
    ast.IsNot: lambda a, b: a is not b,
}
_ORDERING = (ast.Lt, ast.LtE, ast.Gt, ast.GtE)
_SYMBOL = {
    ast.Eq: "==",
    ast.NotEq: "!=",
    ast.Lt: "<",
    ast.LtE: "<=",
    ast.Gt: ">",
    ast.GtE: ">=",
    ast.In: "in",
    ast.NotIn: "not in",
    ast.Is: "is",
    ast.IsNot: "is not",
}


class WhereError(ValueError):
    """The --where expression does not parse, uses something outside the language, names an
    unknown field or compares values that cannot be compared."""


def episode_fields(meta: dict[str, Any]) -> dict[str, Any]:
    """The values an expression sees for one episode: its metadata plus the derived fields."""
    fields = {name: None for name in FIELDS}
    fields.update(meta)
    if fields["label"] is None:
        fields["label"] = meta.get("mshab_label")
    return fields


def _check(node: ast.AST, names: set[str], text: str) -> None:
    """Refuse every node outside the language; collect the top-level field names."""
    if isinstance(node, ast.Expression):
        _check(node.body, names, text)
    elif isinstance(node, ast.BoolOp):
        for value in node.values:
            _check(value, names, text)
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.Not, ast.USub)):
        _check(node.operand, names, text)
    elif isinstance(node, ast.Compare):
        for op, right in zip(node.ops, node.comparators, strict=True):
            if type(op) not in _COMPARE:
                raise WhereError(f"--where {text!r}: operator {type(op).__name__} is not supported")
            if isinstance(op, (ast.Is, ast.IsNot)) and not (
                isinstance(right, ast.Constant) and right.value is None
            ):
                raise WhereError(
                    f"--where {text!r}: `is` / `is not` compare with None only; use == or !="
                )
        for part in (node.left, *node.comparators):
            _check(part, names, text)
    elif isinstance(node, ast.Name):
        names.add(node.id)
    elif isinstance(node, ast.Attribute):
        _check(node.value, names, text)
    elif isinstance(node, ast.Constant):
        if not isinstance(node.value, (int, float, str, bool, type(None))):
            raise WhereError(f"--where {text!r}: constant {node.value!r} is not supported")
    elif isinstance(node, (ast.List, ast.Tuple, ast.Set)):
        for elt in node.elts:
            _check(elt, names, text)
    else:
        what = ast.get_source_segment(text, node) or type(node).__name__
        raise WhereError(
            f"--where {text!r}: {what!r} is not part of the filter language (comparisons, "
            f"and / or / not, in, is None, constants and lists of them)"
        )


def _eval(node: ast.AST, fields: dict[str, Any], text: str) -> Any:
    if isinstance(node, ast.BoolOp):
        if isinstance(node.op, ast.And):
            return all(bool(_eval(v, fields, text)) for v in node.values)
        return any(bool(_eval(v, fields, text)) for v in node.values)
    if isinstance(node, ast.UnaryOp):
        value = _eval(node.operand, fields, text)
        if isinstance(node.op, ast.Not):
            return not value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise WhereError(f"--where {text!r}: cannot negate {value!r}")
        return -value
    if isinstance(node, ast.Compare):
        left = _eval(node.left, fields, text)
        for op, right_node in zip(node.ops, node.comparators, strict=True):
            right = _eval(right_node, fields, text)
            if isinstance(op, _ORDERING) and (left is None or right is None):
                return False
            try:
                if isinstance(op, (ast.In, ast.NotIn)) and right is None:  # a missing key
                    ok = isinstance(op, ast.NotIn)
                else:
                    ok = _COMPARE[type(op)](left, right)
            except TypeError:
                raise WhereError(
                    f"--where {text!r}: cannot evaluate {left!r} {_SYMBOL[type(op)]} {right!r} "
                    f"for episode {fields.get('index')}"
                ) from None
            if not ok:
                return False
            left = right
        return True
    if isinstance(node, ast.Name):
        return fields.get(node.id)
    if isinstance(node, ast.Attribute):
        base = _eval(node.value, fields, text)
        return base.get(node.attr) if isinstance(base, dict) else None
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, (ast.List, ast.Tuple, ast.Set)):
        return [_eval(e, fields, text) for e in node.elts]
    raise WhereError(f"--where {text!r}: unsupported node {type(node).__name__}")  # not reached


def compile_where(text: str, known_keys: Iterable[str] = ()) -> Callable[[dict[str, Any]], bool]:
    """A predicate over one episode's metadata (`episode_fields` is applied inside); `known_keys`
    are the metadata keys the store's episodes have, which become fields beside `FIELDS`."""
    if not text or not text.strip():
        raise WhereError("--where: empty expression")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise WhereError(f"--where {text!r}: does not parse ({exc.msg})") from None
    names: set[str] = set()
    _check(tree, names, text)
    known = set(FIELDS) | set(known_keys)
    unknown = sorted(names - known)
    if unknown:
        raise WhereError(
            f"--where {text!r}: unknown field {unknown[0]!r} (fields: {', '.join(sorted(known))})"
        )

    def predicate(meta: dict[str, Any]) -> bool:
        return bool(_eval(tree.body, episode_fields(meta), text))

    return predicate
