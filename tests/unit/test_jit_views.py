"""The compiled kernels' views of their buffers (:func:`saar_mj.saar.jit.shaped`, :func:`saar_mj.saar.jit.borrowed`):
the same arrays as numpy's, no reference left behind, and no view of a borrowed buffer handed to Python."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import numpy as np
import pytest

from saar_mj.saar import jit

ROOT = Path(__file__).resolve().parents[2]
# The compiled functions whose answer holds views of borrowed buffers: only compiled code may call them.
VIEW_RETURNING = {"_views", "_thread_views", "_packed_answer", "_attitude_answer"}


@pytest.fixture(scope="module")
def kernels():
    numba = jit.load()

    @numba.njit
    def view(a, shape):
        return jit.shaped(a, shape).copy()

    @numba.njit
    def write(a):
        b = jit.shaped(jit.borrowed(a), (2, 3))
        b[1, 2] = 7.0
        return b.sum()

    @numba.njit
    def many_views(a, n):
        s = 0.0
        for _ in range(n):
            b = jit.borrowed(a)
            s += jit.shaped(b, (2, 2))[1, 1] + b[1:][0]
        return s

    return view, write, many_views


@pytest.mark.parametrize("shape", [(6,), (2, 3), (3, 2), (2, 1, 3), (1, 2, 1, 3)])
def test_shaped_is_reshape_of_the_buffers_start(kernels, shape):
    view, write, _ = kernels
    a = np.arange(10.0)
    n = int(np.prod(shape))
    np.testing.assert_array_equal(view(a, shape), a[:n].reshape(shape))
    plain = jit.shaped(a, shape)  # the Python function: a view too
    np.testing.assert_array_equal(plain, a[:n].reshape(shape))
    assert np.shares_memory(plain, a)
    mixed = (np.int32(shape[0]),) + tuple(np.int64(x) for x in shape[1:])  # a tuple of mixed integer types
    np.testing.assert_array_equal(view(a, mixed), a[:n].reshape(shape))


def test_a_write_through_a_borrowed_view_lands_in_the_buffer(kernels):
    _, write, _ = kernels
    a = np.zeros(8)
    assert write(a) == 7.0 and a[5] == 7.0 and np.count_nonzero(a) == 1


def test_borrowed_views_leave_no_reference_behind(kernels):
    """Ten thousand borrowed views of a buffer: its reference count is what it was (a view that took the buffer's
    owner without giving it back would raise it; one that gave back what it never took would lower it)."""
    _, _, many_views = kernels
    a = np.arange(8.0)
    before = sys.getrefcount(a)
    assert many_views(a, 10_000) == 10_000 * (a[3] + a[1])
    assert sys.getrefcount(a) == before


def _calls_outside_compiled_code(source: str, names: set[str]) -> list[str]:
    """Calls of ``names`` by name from functions that are not compiled (no ``njit_with`` decorator), or at module
    level; ``f.py_func(...)`` (the plain Python function, owned views) is not such a call."""
    found = []

    def compiled(fn):
        return any("njit" in ast.unparse(d) for d in fn.decorator_list)

    def visit(node, in_compiled):
        for child in ast.iter_child_nodes(node):
            inner = in_compiled
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                inner = compiled(child)
            if isinstance(child, ast.Call) and isinstance(child.func, ast.Name) and child.func.id in names \
                    and not in_compiled:
                found.append(f"line {child.lineno}: {child.func.id}")
            visit(child, inner)

    visit(ast.parse(source), False)
    return found


def test_no_view_of_a_borrowed_buffer_reaches_python():
    """A view of a borrowed buffer has no owner: handed to Python it outlives nothing and may point at freed memory.
    So no Python code calls a compiled function that returns such views, and the check sees one that does."""
    files = [p for d in ("saar_mj", "scripts", "tests") for p in (ROOT / d).rglob("*.py") if "__pycache__" not in p.parts]
    bad = {str(p.relative_to(ROOT)): c for p in files if (c := _calls_outside_compiled_code(p.read_text(), VIEW_RETURNING))}
    assert bad == {}
    planted = "def f(F, I, B):\n    return _views(F, I, B)\n\n@njit_with(cache=True)\ndef g(F, I, B):\n    return _views(F, I, B)[0]\n"
    assert _calls_outside_compiled_code(planted, VIEW_RETURNING) == ["line 2: _views"]
