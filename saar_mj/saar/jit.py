"""The decorators of every compiled kernel; numba is imported the first time one is needed.

``njit`` compiles with the cache, no fast-math and numpy's error model; ``njit_inline`` the same,
inlined into its callers; ``njit_with(**options)`` with the options given (numba's own defaults
for the rest); ``prange`` is numba's parallel range.  Kernel modules take these from here and
never import numba themselves.

A decorated function is a :class:`Kernel`: its Python definition and its options.  Importing a
kernel module therefore does not import numba (some 0.2 s of every process).  The first call or
inspection of any kernel's dispatcher (:func:`load`) imports numba, makes the dispatcher of every
kernel defined so far, and puts each in place of its :class:`Kernel` in the globals of every loaded
module, where numba's compiler looks its callees up; kernels defined after that are dispatchers
from the start.  A run whose entry points :mod:`saar_mj.aot` built ahead of time has them call that code
(:meth:`Kernel.use`), without numba.

:func:`shaped` and :func:`borrowed` are the two array operations defined here, for kernels that take many views of
buffers: a view that numba's ``reshape`` gives only after a run-time check in C, built in place, and an array whose
views count no references.
"""

from __future__ import annotations

import importlib.util
import sys

AVAILABLE = importlib.util.find_spec("numba") is not None

numba = None  # the module, once :func:`load` imported it
_kernels: list["Kernel"] = []  # every kernel defined before numba was imported
_on_load: list = []  # callbacks of :func:`when_loaded`


class Kernel:
    """A compiled function before numba is imported: its definition ``py_func`` and numba
    ``options``.  Calls go to the function built ahead of time where one was chosen
    (:meth:`use`), else to numba's dispatcher; any other attribute is the dispatcher's."""

    def __init__(self, py_func, options: dict):
        self.py_func, self.options, self.dispatcher = py_func, options, None
        self.__name__, self.__qualname__ = py_func.__name__, py_func.__qualname__
        self.__module__, self.__doc__, self.__wrapped__ = py_func.__module__, py_func.__doc__, py_func
        self._target = None

    def __call__(self, *args):
        target = self._target
        if target is None:
            target = self._target = self.jit()
        return target(*args)

    def use(self, function) -> None:
        """Calls go to ``function`` from now on (the same definition, built ahead of time)."""
        self._target = function

    def jit(self):
        """numba's dispatcher of this kernel (:func:`load` on first use)."""
        if self.dispatcher is None:
            load()
        return self.dispatcher

    def __getattr__(self, name):
        if name.startswith("__") or name in ("dispatcher", "py_func", "options", "_target"):
            raise AttributeError(name)
        return getattr(self.jit(), name)

    def __repr__(self) -> str:
        return f"<kernel {self.__module__}.{self.__qualname__}>"


def njit_with(**options):
    """numba's ``njit`` with exactly ``options``: a :class:`Kernel` until numba is imported, numba's
    dispatcher after."""

    def decorate(py_func):
        if numba is not None:
            return numba.njit(**options)(py_func)
        kernel = Kernel(py_func, options)
        _kernels.append(kernel)
        return kernel

    return decorate


class _ParallelRange:
    """``prange`` before numba is imported (:func:`load` puts ``numba.prange`` in its place)."""


prange = _ParallelRange()


def load():
    """Import numba, make every kernel's dispatcher and put the dispatchers, and ``numba.prange``,
    in place of the kernels in the globals of every loaded module; returns numba."""
    global numba
    if numba is not None:
        return numba
    import numba as module

    _compile_views()
    for kernel in _kernels:
        kernel.dispatcher = module.njit(**kernel.options)(kernel.py_func)
    numba = module
    for loaded in list(sys.modules.values()):
        names = getattr(loaded, "__dict__", None)
        if not isinstance(names, dict):
            continue
        for name, value in list(names.items()):
            if isinstance(value, Kernel):
                names[name] = value.dispatcher
            elif isinstance(value, _ParallelRange):
                names[name] = module.prange
    _kernels.clear()
    for callback in _on_load:
        callback(module)
    _on_load.clear()
    return module


def shaped(a, shape):
    """The first ``prod(shape)`` items of ``a`` (one-dimensional, C-ordered) as a C-ordered array of ``shape`` that
    shares them: ``a[:prod(shape)].reshape(shape)``.  Compiled, the view is built in place, its strides those of C
    order, with no call and no test: numba's ``reshape`` calls a C function (whether the view needs a copy) and
    checks the size, some 0.1 us each.  The caller sees to it that ``a`` holds that many items."""
    size = 1
    for n in shape:
        size *= n
    return a[:size].reshape(shape)


def borrowed(a):
    """``a`` itself.  Compiled, the same array without its owner: numba counts the references to an array's memory,
    an atomic update of the count for every view taken and dropped (some 10 ns a pair), and counts none of a view
    whose array has no owner.  So a kernel that takes many views of buffers its caller holds for the whole call
    borrows them first; no view of a borrowed array may outlive the call or be returned to Python."""
    return a


def _compile_views() -> None:
    """numba's typing and code of :func:`shaped` (the same array type as ``reshape``'s) and :func:`borrowed`."""
    from numba.core import cgutils, types
    from numba.core.imputils import impl_ret_borrowed, impl_ret_untracked, lower_builtin
    from numba.extending import type_callable
    from numba.np.arrayobj import make_array, populate_array

    @type_callable(shaped)
    def _typed(context):
        def typer(a, shape):
            if (isinstance(a, types.Array) and a.ndim == 1 and a.layout == "C" and isinstance(shape, types.BaseTuple)
                    and len(shape) >= 1 and all(isinstance(n, types.Integer) for n in shape)):
                return a.copy(ndim=len(shape), layout="C")
        return typer

    @lower_builtin(shaped, types.Array, types.BaseTuple)
    def _built(context, builder, sig, args):
        flat, out_type = make_array(sig.args[0])(context, builder, args[0]), sig.return_type
        dims = [context.cast(builder, n, t, types.intp)
                for n, t in zip(cgutils.unpack_tuple(builder, args[1]), sig.args[1])]
        strides = [flat.itemsize]
        for n in dims[:0:-1]:
            strides.insert(0, builder.mul(strides[0], n))
        out = make_array(out_type)(context, builder)
        populate_array(out, data=flat.data, shape=dims, strides=strides, itemsize=flat.itemsize, meminfo=flat.meminfo,
                       parent=flat.parent)
        return impl_ret_borrowed(context, builder, out_type, out._getvalue())

    @type_callable(borrowed)
    def _typed_borrowed(context):
        def typer(a):
            if isinstance(a, types.Array):
                return a
        return typer

    @lower_builtin(borrowed, types.Array)
    def _built_borrowed(context, builder, sig, args):
        owned, out = make_array(sig.args[0])(context, builder, args[0]), make_array(sig.return_type)(context, builder)
        populate_array(out, data=owned.data, shape=owned.shape, strides=owned.strides, itemsize=owned.itemsize,
                       meminfo=None, parent=None)
        return impl_ret_untracked(context, builder, sig.return_type, out._getvalue())


def loaded() -> bool:
    """Whether numba has been imported (by :func:`load`, or by anything else)."""
    return numba is not None or "numba" in sys.modules


def when_loaded(callback) -> None:
    """``callback(numba)`` now where :func:`load` has run, else when it runs."""
    if numba is not None:
        callback(numba)
    else:
        _on_load.append(callback)


def forget(callback) -> None:
    """No call of ``callback`` by :func:`load` (one :func:`when_loaded` registered)."""
    if callback in _on_load:
        _on_load.remove(callback)


if AVAILABLE:
    njit = njit_with(cache=True, fastmath=False, error_model="numpy")
    njit_inline = njit_with(cache=True, fastmath=False, error_model="numpy", inline="always")
