"""CleanRL-style command lines for the experiment scripts: one flag per dataclass field.

Each field's docstring (the string literal after it in the class body) is its ``--help`` text.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
from typing import Sequence, TypeVar

__all__ = ["parse_dataclass_args"]

T = TypeVar("T")


def _field_docs(cls: type) -> dict[str, str]:
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {node.target.id: nxt.value.value for node, nxt in zip(body, body[1:])
            if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)}


def parse_dataclass_args(cls: type[T], argv: Sequence[str] | None = None, *, description: str | None = None) -> T:
    """Parse ``argv`` into an instance of the dataclass ``cls`` (``--field-name VALUE``; a bool is a switch)."""
    docs = _field_docs(cls)
    parser = argparse.ArgumentParser(description=description)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            parser.add_argument(flag, action="store_true", help=docs.get(f.name))
        else:
            parser.add_argument(flag, type=type(f.default), default=f.default,
                                help=f"{docs.get(f.name)} (default: {f.default})")
    return cls(**vars(parser.parse_args(argv)))
