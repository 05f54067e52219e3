"""Every signature the README writes out in full (a code span `saar_mj.module.name(arguments)`)
matches the code: the same parameters in the same order, with the same defaults."""

from __future__ import annotations

import ast
import importlib
import inspect
import re
from pathlib import Path

import pytest

README = (Path(__file__).resolve().parents[2] / "README.md").read_text()
SPANS = re.findall(r"`(saar_mj(?:\.\w+)+)\(([^`]*)\)`", README)


def written(arguments: str) -> list[tuple[str, object]]:
    """The README's parameters: (name, default or inspect.Parameter.empty)."""
    call = ast.parse(f"f({' '.join(arguments.split())})", mode="eval").body
    params = [(a.id, inspect.Parameter.empty) for a in call.args]
    return params + [(k.arg, ast.literal_eval(k.value)) for k in call.keywords]


def resolve(dotted: str):
    module, _, name = dotted.rpartition(".")
    return getattr(importlib.import_module(module), name)


def test_the_readme_writes_out_signatures():
    assert SPANS, "no `saar_mj.module.name(...)` signature found in README.md"


@pytest.mark.parametrize("dotted, arguments", SPANS, ids=[s[0] for s in SPANS])
def test_signature_matches_the_code(dotted, arguments):
    code = [(p.name, p.default) for p in inspect.signature(resolve(dotted)).parameters.values()]
    assert written(arguments) == code, f"README.md writes {dotted}({' '.join(arguments.split())})"


def test_a_wrong_signature_is_seen():
    """The comparison fails on the README's form of safety_filter without its last parameter."""
    dotted = "saar_mj.saar.barrier.safety_filter"
    code = [(p.name, p.default) for p in inspect.signature(resolve(dotted)).parameters.values()]
    assert written('x, ubar, A, B, d_s, delta, solver="exact", radius=None, input_bound=None') != code
