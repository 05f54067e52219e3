"""The run's compiled entry points built ahead of time into extension modules (numba.pycc).

A warm run that loads its kernels from numba's cache still imports numba and has it set up its
runtime and read its cache: about 0.3 s of every process, more than the run's own start-up.  An
extension module built from the same definitions is imported like any other and needs no numba.

:data:`ENTRY_POINTS` names every function a run calls into compiled code from Python, with the
argument and return types the run passes and gets (numba's notation); :data:`PARTS` groups them
into modules, so that a run builds and imports only the layer it needs.  A part's module is
``saar_mj_aot_<part>_<digest>`` (the digest of the kernel sources, :func:`saar_mj.compiled.kernel_digest`)
and lives in the kernel cache folder: a new cache folder starts without modules, and a module of
other sources has another name and is never imported (its initialisation function would not
match either).  A module is built into a temporary file beside it and renamed into place whole,
then the SHA-256 of its bytes beside it (``<module file>.sha256``): a module whose bytes do not
match is never imported (mapping a cut extension file can kill the process).

``python -m saar_mj.aot FOLDER DIGEST PART`` builds one part (what :func:`build` starts, one
process per part).  numba.pycc is deprecated upstream; where it is missing, or no C compiler or
Python headers are found, or a build fails, the run compiles with numba's JIT instead.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

# name -> (module, signature): the exact types of a run's calls (C-contiguous arrays, int64, float64
# and bool scalars; numba's notation), as numba's cache holds them after `saar-mj compile`
# (tests/unit/test_aot.py compares them)
_BATCH = "i8[::1](f8[::1], f8[:, ::1], f8[::1], i8[::1], i8[::1], f8[::1], f8[:, ::1], f8[:, ::1])"
ENTRY_POINTS = {
    "closed_loop_batch": ("saar_mj.saar.kernel", _BATCH),
    "closed_loop_batch_joint": ("saar_mj.saar.kernel", _BATCH),
    "_min_distance2": ("saar_mj.metrics", "f8(f8[:, :, ::1])"),
    "_control_period": ("saar_mj.sim.closed_loop",
                        "i8(f8, f8, f8[:, ::1], f8[::1], f8[::1], i8[::1], i8[::1], f8[::1], i8[::1], f8[::1], "
                        "f8[:, ::1], i8[::1], f8[:, :, ::1], f8[::1], f8[:, :, ::1], f8[:, :, ::1], b1, f8[:, ::1], "
                        "f8[:, ::1])"),
    "out_views": ("saar_mj.saar.kernel",
                  "Tuple((f8[:, ::1], f8[:, ::1], f8[::1], f8[::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], "
                  "f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1]))(f8[::1], i8[::1])"),
    "_pointmass_period": ("saar_mj.sim.control_step",
                          "i8(f8[::1], f8[::1], f8[::1], i8[:, ::1], i8[:, ::1], i8[:, ::1], f8[:, ::1], f8[:, ::1], "
                          "f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], "
                          "f8[::1], i8[::1], b1[::1], b1)"),
    "_quadrotor_period": ("saar_mj.sim.control_step",
                          "i8(f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], i8[:, ::1], i8[:, ::1], i8[:, ::1], "
                          "i8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[::1], f8, "
                          "f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], "
                          "f8[:, ::1], f8[:, :, ::1], f8[:, ::1], f8[::1], i8[::1], b1[::1], b1)"),
    "_predict_attitude": ("saar_mj.sim.certificate",  # once per quadrotor certificate, for its gains
                          "none(f8[:, ::1], f8[:, ::1], f8[:, :, ::1], f8[:, ::1], f8[::1], i8[:, ::1], f8[:, ::1], "
                          "f8[::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[::1])"),
}
# the modules: one per reference layer (a run imports one) and one per body type
PARTS = {
    "sequential": ("closed_loop_batch", "_min_distance2"),
    "joint": ("closed_loop_batch_joint", "_min_distance2"),
    "closed": ("_control_period", "out_views", "_min_distance2"),
    "pointmass": ("_pointmass_period",),
    "quadrotor": ("_quadrotor_period", "_predict_attitude"),
}


def module_name(part: str, digest: str) -> str:
    return f"saar_mj_aot_{part}_{digest}"


def module_path(folder: Path, part: str, digest: str) -> Path:
    return Path(folder) / (module_name(part, digest) + importlib.machinery.EXTENSION_SUFFIXES[0])


def entry_key(kernel) -> str | None:
    """The :data:`ENTRY_POINTS` name of ``kernel``, or None where it is not an entry point."""
    name = getattr(kernel, "__name__", None)
    entry = ENTRY_POINTS.get(name)
    return name if entry is not None and entry[0] == getattr(kernel, "__module__", None) else None


def parts_for(kernels) -> list[str] | None:
    """The parts whose modules hold every one of ``kernels`` (fewest first found), or None where
    one of them is no entry point (such a run needs numba)."""
    keys = [entry_key(k) for k in kernels]
    if None in keys:
        return None
    chosen: list[str] = []
    for key in sorted(keys, key=lambda k: sum(k in names for names in PARTS.values())):
        if not any(key in PARTS[part] for part in chosen):
            chosen.append(next(part for part, names in PARTS.items() if key in names))
    return chosen


def cannot_build() -> str | None:
    """Why no part can be built here (no numba.pycc, C compiler or Python headers), or None."""
    if importlib.util.find_spec("numba") is None or importlib.util.find_spec("setuptools") is None:
        return "numba.pycc needs numba and setuptools"
    if not any(shutil.which(cc) for cc in (os.environ.get("CC") or "cc", "gcc")):
        return "no C compiler (cc or gcc) found"
    if not (Path(sysconfig.get_paths()["include"]) / "Python.h").is_file():
        return f"no Python headers (Python.h) in {sysconfig.get_paths()['include']}"
    return None


_modules: dict[Path, object] = {}


def load(folder: Path, part: str, digest: str):
    """The imported module of ``part`` built for ``digest`` in ``folder``, or None where there is
    none or it cannot be imported (a broken file) or lacks one of the part's functions."""
    path = module_path(folder, part, digest)
    if path in _modules:
        return _modules[path]
    if not path.is_file() or not _intact(path):
        return None
    try:
        name = module_name(part, digest)
        spec = importlib.util.spec_from_file_location(name, path, loader=importlib.machinery.ExtensionFileLoader(name, str(path)))
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    except (ImportError, OSError):
        return None
    if not all(callable(getattr(module, key, None)) for key in PARTS[part]):
        return None
    _modules[path] = module
    return module


def stamp(path: Path) -> Path:
    """The file beside a module that holds the digest of its bytes, written after the module."""
    return path.with_name(path.name + ".sha256")


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def _intact(path: Path) -> bool:
    """Whether the module file at ``path`` has the bytes its build wrote (a cut or damaged file
    can crash the process that maps it, so it is checked before it is imported)."""
    try:
        return stamp(path).read_text().strip() == _sha256(path)
    except OSError:
        return False


def bind(modules: dict) -> bool:
    """Every entry point of each part in ``modules`` (part -> its imported module) runs the
    module's function from now on; False, with nothing bound, where numba is imported already
    (the kernels are its dispatchers)."""
    from .saar import jit

    targets = []
    for part, module in modules.items():
        for key in PARTS[part]:
            kernel = getattr(importlib.import_module(ENTRY_POINTS[key][0]), key)
            if not isinstance(kernel, jit.Kernel):
                return False
            targets.append((kernel, getattr(module, key)))
    for kernel, function in targets:
        kernel.use(_FirstCallChecked(kernel, function))
    return True


_DTYPES = {"f8": "float64", "i8": "int64", "b1": "bool"}


def _scalar_fits(arg, code: str) -> bool:
    """Whether the scalar ``arg`` converts to ``code`` as numba's own dispatch would take it."""
    import numpy as np

    if isinstance(arg, (bool, np.bool_)):
        return code == "b1"
    if code == "i8":
        return isinstance(arg, (int, np.integer))
    return code == "f8" and isinstance(arg, (int, float, np.integer, np.floating))


def argument_types(signature: str) -> list[tuple[str, int]]:
    """(type code, ndim) of each argument of a :data:`ENTRY_POINTS` signature; ndim 0 for a scalar
    (every array of the table is C-contiguous)."""
    depth, start = 0, len(signature) - 1
    for k in range(len(signature) - 1, -1, -1):  # the last parenthesised group holds the arguments
        depth += {")": 1, "(": -1}.get(signature[k], 0)
        if depth == 0:
            start = k
            break
    args, depth, token = [], 0, ""
    for ch in signature[start + 1:-1] + ",":
        depth += {"[": 1, "]": -1}.get(ch, 0)
        if ch == "," and depth == 0:
            token = token.strip()
            args.append((token[:2], token.count(":") - token.count("::")))
            token = ""
        else:
            token += ch
    return args


def type_mismatch(key: str, args) -> str | None:
    """What of ``args`` differs from the types the code of ``key`` was built for (its compiled
    wrapper does not check them: a wrong one can crash the process), or None."""
    types = argument_types(ENTRY_POINTS[key][1])
    if len(args) != len(types):
        return f"{len(args)} arguments where it takes {len(types)}"
    for k, (arg, (code, ndim)) in enumerate(zip(args, types)):
        if ndim == 0:
            if not _scalar_fits(arg, code):
                return f"argument {k + 1} is {type(arg).__name__} where it takes {code}"
        elif (getattr(arg, "ndim", None) != ndim or str(getattr(arg, "dtype", "")) != _DTYPES[code]
              or not arg.flags.c_contiguous):
            return f"argument {k + 1} is not a C-contiguous {ndim}-d {_DTYPES[code]} array"
    return None


class _FirstCallChecked:
    """An entry point's first call: its arguments checked against the table (a run passes the same
    buffers at every call), then the module's function from the next call on; where they differ,
    one line on stderr and numba's dispatcher instead."""

    def __init__(self, kernel, function):
        self.kernel, self.function = kernel, function

    def __call__(self, *args):
        wrong = type_mismatch(self.kernel.__name__, args)
        if wrong is None:
            self.kernel.use(self.function)
            return self.function(*args)
        print(f"saar-mj: {self.kernel.__name__} called with {wrong}; numba compiles it instead of the code "
              f"built ahead of time", file=sys.stderr, flush=True)
        self.kernel.use(self.kernel.jit())
        return self.kernel.jit()(*args)


def build(folder: Path, digest: str, parts: list[str], workers: int) -> dict[str, str]:
    """Build ``parts`` for ``digest`` into ``folder``, ``workers`` processes at a time; returns
    part -> the last line of what its build printed, for each that failed."""
    waiting, running, failed = list(parts), [], {}
    while waiting or running:
        while waiting and len(running) < max(1, workers):
            part = waiting.pop(0)
            argv = [sys.executable, "-m", __name__, str(folder), digest, part]
            running.append((part, subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                                   stderr=subprocess.STDOUT, text=True)))
        for part, proc in list(running):
            if proc.poll() is None:
                continue
            running.remove((part, proc))
            text = proc.stdout.read()
            proc.stdout.close()
            if proc.returncode != 0 or not module_path(folder, part, digest).is_file():
                lines = [line for line in text.splitlines() if line.strip()] or [f"exit {proc.returncode}"]
                failed[part] = lines[-1].strip()
        time.sleep(0.05)
    return failed


def build_part(folder: Path, part: str, digest: str) -> Path:
    """Build the module of ``part`` (its :data:`ENTRY_POINTS` from their Python definitions) and
    rename it into place; returns its path."""
    import tempfile

    from .saar import jit

    jit.load()  # the definitions' callees must be numba's dispatchers
    from numba.pycc import CC

    name = module_name(part, digest)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder, prefix=f".{name}-") as tmp:
        cc = CC(name)
        cc.output_dir = tmp
        for key in PARTS[part]:
            module, signature = ENTRY_POINTS[key]
            kernel = getattr(importlib.import_module(module), key)
            cc.export(key, signature)(kernel.py_func)
        cc.compile()
        built, path = Path(tmp) / module_path(folder, part, digest).name, module_path(folder, part, digest)
        stamped = Path(tmp) / stamp(path).name
        stamped.write_text(_sha256(built) + "\n")
        os.replace(built, path)
        os.replace(stamped, stamp(path))
    return path


def _main(folder: str, digest: str, part: str) -> int:
    """``python -m saar_mj.aot``: build one part; one line on stderr, what failed or how long it took."""
    t0 = time.perf_counter()
    try:
        build_part(Path(folder), part, digest)
    except Exception as err:  # any failure of numba.pycc or the C compiler: the runs take numba's path
        what = " ".join(line.strip() for line in str(err).splitlines() if line.strip())[:300]
        print(f"saar-mj: building {part} ahead of time failed: {type(err).__name__}: {what}", file=sys.stderr)
        return 1
    print(f"  [ahead of time] {part}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_main(*sys.argv[1:4]))
