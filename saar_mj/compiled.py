"""Where numba keeps the compiled kernels, and the notice printed before they are compiled.

numba checks a cached kernel against its own source file only, not against the files of the
kernels it calls and inlines: an edit of ``kernel_qp.py`` would leave ``kernel.py``'s cached
``closed_loop_batch`` running the old QP code.  So :func:`configure_cache` (called by ``import
saar_mj``, before numba loads) points ``NUMBA_CACHE_DIR`` at a folder named after a digest of every
source file that holds compiled code (:func:`kernel_digest`): any edit of any of them starts an
empty folder, and a folder is never read by other sources than its own.  The folder is
``saar_mj/__pycache__/numba-<digest>`` where the package can be written, else
``$XDG_CACHE_HOME/saar-mj/numba-<digest>`` (default ``~/.cache``), else one under the system's
temporary folder.  A ``NUMBA_CACHE_DIR`` set by the user is left alone.  ``saar-mj compile``
removes the folders of other digests (:func:`prune_stale`).

A run's compile takes half a minute or more of CPU; :func:`announce_compile` prints one line before it
so that the first run after an install is not silent.  ``saar-mj compile`` (run by
``scripts/setup.sh``) does it once, up front (:mod:`saar_mj.precompile`).  A first run with bodies on an
empty cache compiles its bodies' control period in a second process (:func:`start_body_compile`)
while it compiles its reference layer itself.

A run whose entry points all have code built ahead of time (:mod:`saar_mj.aot`) uses that code
and never imports numba (:func:`ahead_of_time`, tried first by :func:`prepare_run`); a run that
finds its parts missing builds them (one line, then a few seconds per part, in parallel).  Else,
and where nothing can be built, numba's path below.

When every kernel of a run is cached, :func:`prepare_run` loads them without numba's compiler
set-up (:func:`load_cached`): before a cache load numba installs the implementations of every
function its compiler knows (some 250 registries, and scipy.linalg for its BLAS bindings), which a
kernel loaded from the cache does not use; it needs numba's runtime, which is started here.
"""

from __future__ import annotations

import os
import re
import sys
from contextlib import contextmanager
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent


def _package_writable() -> bool:
    """Whether numba can cache beside the sources (checked without touching the disk)."""
    folder = PACKAGE_DIR / "__pycache__"
    probe = folder if folder.is_dir() else folder.parent
    return os.access(probe, os.W_OK | os.X_OK)


def _writable(folder: Path) -> bool:
    """The test numba applies to a cache folder: it can be created and a file written in it."""
    import tempfile

    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError:
        return False
    return True


def user_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "saar-mj"


# A line of code that compiles: a decorator naming njit (``@njit``, ``@njit_inline``,
# ``@numba.njit(...)``) or an assignment of one (``njit = numba.njit(...)``).  The word alone, in a
# docstring or a comment, does not make a file a kernel source.
_COMPILES = re.compile(rb"[ \t]*(?:@[\w.]*\bnjit\w*\b|\w+[ \t]*=[ \t]*[\w.]*\bnjit\w*\()")  # from a line's start


def kernel_sources(root: Path) -> list[Path]:
    """The source files under ``root`` that hold compiled code (:data:`_COMPILES`), sorted."""
    return [path for path in sorted(root.rglob("*.py")) if _compiles(path.read_bytes())]


def _compiles(text: bytes) -> bool:
    """Whether a line of ``text`` that names njit compiles (each such line tested from its start:
    a few times faster than a search of every line)."""
    at = text.find(b"njit")
    while at >= 0:
        if _COMPILES.match(text, text.rfind(b"\n", 0, at) + 1):
            return True
        at = text.find(b"njit", at + 4)
    return False


def kernel_digest(root: Path | None = None) -> str:
    """A digest of every source file of the package that holds compiled code
    (:func:`kernel_sources`), their relative paths included."""
    import hashlib

    root = PACKAGE_DIR if root is None else root
    digest = hashlib.sha1()
    for path in kernel_sources(root):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:16]


_digest: str | None = None


def current_digest() -> str:
    """:func:`kernel_digest` of the installed package, computed once per process."""
    global _digest
    if _digest is None:
        _digest = kernel_digest()
    return _digest


def _cache_parents() -> list[Path]:
    import tempfile

    uid = os.getuid() if hasattr(os, "getuid") else "user"
    parents = [user_cache_dir(), Path(tempfile.gettempdir()) / f"saar-mj-{uid}"]
    return ([PACKAGE_DIR / "__pycache__"] if _package_writable() else []) + parents


def configure_cache() -> str | None:
    """Point NUMBA_CACHE_DIR at ``numba-<kernel_digest()>`` in the first writable parent.

    Returns the folder it chose, or None when it left numba's choice alone (NUMBA_CACHE_DIR set by
    the user, or no folder could be written)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return None
    name = f"numba-{current_digest()}"
    for parent in _cache_parents():
        folder = parent / name
        if _writable(folder):
            os.environ["NUMBA_CACHE_DIR"] = str(folder)
            if "numba" in sys.modules:  # numba read the environment already; its locators read this
                sys.modules["numba"].config.CACHE_DIR = str(folder)
            return str(folder)
    return None


def prune_stale() -> list[str]:
    """Remove the cache folders of other kernel sources next to the one in use, and the cache
    files numba wrote beside the sources before (``*.nbi``, ``*.nbc``); returns what it removed."""
    import shutil

    current = os.environ.get("NUMBA_CACHE_DIR")
    if not current or not Path(current).name.startswith("numba-"):
        return []
    removed = []
    if _package_writable():
        for pattern in ("*/__pycache__/*.nbi", "*/__pycache__/*.nbc", "__pycache__/*.nb[ic]"):
            for path in PACKAGE_DIR.glob(pattern):
                path.unlink(missing_ok=True)
                removed.append(str(path))
    for parent in _cache_parents():
        for folder in parent.glob("numba-*"):
            if folder.is_dir() and folder != Path(current):
                shutil.rmtree(folder, ignore_errors=True)
                removed.append(str(folder))
    return removed


def cache_location() -> str:
    """Where the compiled kernels are cached, in words."""
    return os.environ.get("NUMBA_CACHE_DIR") or f"{PACKAGE_DIR}/**/__pycache__ (numba's default)"


def is_cached(dispatcher) -> bool:
    """Whether ``dispatcher`` (a numba ``njit(cache=True)`` function) is compiled in this process or
    numba's cache holds code of its current source for this machine (any argument types)."""
    if dispatcher.overloads:
        return True
    try:
        return bool(_cached_signatures(dispatcher))
    except Exception:  # pragma: no cover - numba's cache internals moved: say nothing rather than guess
        return True


_announced = False


def say_no_more() -> None:
    """No :func:`announce_compile` line in this process: its caller has said what compiles."""
    global _announced
    _announced = True


def announce_compile(dispatchers, what: str = "the kernels of this run") -> bool:
    """Print one line to stderr when some of ``dispatchers`` are about to be compiled; returns
    whether any is.  Printed once per process."""
    global _announced
    missing = [d for d in dispatchers if d is not None and not is_cached(d)]
    if missing and not _announced:
        _announced = True
        print(f"saar-mj: compiling {what} ({len(missing)} numba function{'' if len(missing) == 1 else 's'}; a minute or two). "
              f"This happens once: the code is cached in {cache_location()}", file=sys.stderr, flush=True)
    return bool(missing)


def run_kernels(system, sc, body: str) -> list:
    """The compiled functions a run of scenario ``sc`` with reference system ``system`` and bodies
    ``body`` calls from Python (each loads its own library from numba's cache)."""
    from .metrics import _min_distance2, _min_distance2_numpy
    from .saar import kernel
    from .saar.compiled_reference import FastReferenceSystem
    from .scenario import FIXED_STEP_METHODS

    entries = [_min_distance2] if _min_distance2 is not _min_distance2_numpy else []
    if sc.physics.loop == "closed":
        from .sim.closed_loop import _control_period

        entries += [_control_period, kernel.out_views]
    elif isinstance(system, FastReferenceSystem):
        entries.append(system.batch)
        if sc.integration.method in FIXED_STEP_METHODS:
            from .saar.stepper import fixed_grid_steps

            entries.append(fixed_grid_steps)
    if body != "none":  # one compiled control period per body type, with the certificate or without it
        from .sim import control_step
        from .sim.certificate_threads import certificate_threads

        threaded = sc.physics.body_filter and certificate_threads(sc.physics.certificate_threads, sc.N, body) > 1
        entries.append(control_step._pointmass_period if body == "pointmass" else
                       control_step._quadrotor_period_threads if threaded else control_step._quadrotor_period)
    return entries


def prepare_run(system, sc, body: str, helper: bool = False):
    """Before a run: have its kernels (:func:`run_kernels`) call the code built ahead of time
    (:func:`ahead_of_time`) where it can; else load them when numba's cache holds them all, or print
    the compile notice (:func:`announce_compile`).  With ``helper``, where the compile to come
    includes the bodies' control period of a reference-loop run, the helper that compiles it
    meanwhile is started (:func:`start_body_compile`) and returned: the caller waits for it before
    the bodies' first period.  Returns None otherwise."""
    kernels = run_kernels(system, sc, body)
    if body == "quadrotor":
        from .sim import certificate_threads, control_step

        if kernels[-1] is control_step._quadrotor_period_threads:  # before it is loaded (launch_threads)
            certificate_threads.launch_threads()
    if ahead_of_time(kernels):
        return None
    if not announce_compile(kernels):
        load_cached(kernels)
        return None
    period = kernels[-1]  # run_kernels lists the bodies' control period last
    if helper and body != "none" and sc.physics.loop == "reference" and not is_cached(period):
        return start_body_compile(sc, body)
    return None


def aot_place() -> tuple[Path, str] | None:
    """Where the code built ahead of time lives and the digest it is built for: the kernel cache
    folder (NUMBA_CACHE_DIR) and :func:`current_digest`; None without a cache folder."""
    folder = os.environ.get("NUMBA_CACHE_DIR")
    return (Path(folder), current_digest()) if folder else None


def ahead_of_time(kernels, build_missing: bool = True) -> bool:
    """Have ``kernels`` call their code built ahead of time (:mod:`saar_mj.aot`, in the cache
    folder, for the current sources): the parts that hold them are imported, those missing built
    first (one line on stderr, then in parallel processes).  False, with nothing changed, where a
    kernel has no such code (numba compiles it), numba is imported already, no cache folder is
    set, or (``build_missing`` false) a part is missing; False with one line on stderr where the build
    cannot be done or fails."""
    from .aot import bind, build, cannot_build, load, parts_for
    from .saar import jit

    place, parts = aot_place(), parts_for(kernels)
    if place is None or parts is None or not all(isinstance(k, jit.Kernel) for k in kernels):
        return False
    folder, digest = place
    missing = [part for part in parts if load(folder, part, digest) is None]
    if missing and not build_missing:
        return False
    if missing:
        reason = cannot_build()
        if reason is None:
            print(f"saar-mj: building the compiled code of this run ({', '.join(missing)}, with numba.pycc; "
                  f"up to a minute). "
                  f"This happens once: it is kept in {folder}", file=sys.stderr, flush=True)
            failed = build(folder, digest, missing, usable_cores())
            reason = "; ".join(f"{part}: {line}" for part, line in failed.items()) or None
        modules = [load(folder, part, digest) for part in parts]
        if reason is None and None in modules:
            reason = "a module built did not import"
        if reason is not None:
            print(f"saar-mj: no code built ahead of time ({reason}); numba compiles the run's kernels instead",
                  file=sys.stderr, flush=True)
            return False
    return bind({part: load(folder, part, digest) for part in parts})


def usable_cores() -> int:
    """How many cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - no affinity outside Linux
        return os.cpu_count() or 1


def start_body_compile(sc, body: str):
    """A process that compiles the control period of ``body`` bodies (``python -m saar_mj.precompile
    bodies``) while this one compiles a run's reference layer, where there are two cores or more;
    else None (also where no process can be started: the run then compiles it itself).  It shares
    this process's cache folder (NUMBA_CACHE_DIR is set by then) and prints nothing."""
    import subprocess

    if usable_cores() < 2:
        return None
    scene = [str(sc.path)] if sc.path else []
    try:
        return subprocess.Popen([sys.executable, "-m", "saar_mj.precompile", "bodies", body, *scene],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except OSError:
        return None


def _cached_signatures(dispatcher) -> list:
    """The argument types of every variant numba's cache holds of ``dispatcher`` (its current
    source, this machine)."""
    cache = dispatcher._cache
    codegen = dispatcher.targetctx.codegen()
    _, magic, code = cache._index_key((), codegen)
    return [key[0] for key in cache._cache_file._load_index() if key[1] == magic and key[2] == code]


def _scipy_blas_present() -> bool:
    """Whether SciPy's BLAS bindings (``scipy.linalg.cython_blas``, numba's BLAS) are installed,
    found without importing scipy.linalg."""
    import importlib.machinery
    import importlib.util

    spec = importlib.util.find_spec("scipy")
    if spec is None or not spec.submodule_search_locations:
        return False
    folder = Path(spec.submodule_search_locations[0]) / "linalg"
    return any((folder / f"cython_blas{suffix}").is_file() for suffix in importlib.machinery.EXTENSION_SUFFIXES)


@contextmanager
def _blas_check_deferred():
    """A cached kernel's environment imports ``numba.np.arraymath``, whose import checks that
    numba's BLAS can be had by importing ``scipy.linalg.cython_blas``, which imports the
    scipy.linalg package.  Where that file is installed the check's answer (yes) is given without
    the import; the bindings are imported, as before, when a function that calls BLAS is compiled."""
    if "numba.np.arraymath" in sys.modules or not _scipy_blas_present():
        yield
        return
    from numba.np import linalg

    ensure_blas = linalg.ensure_blas
    linalg.ensure_blas = lambda: None
    try:
        yield
    finally:
        linalg.ensure_blas = ensure_blas
        arraymath = sys.modules.get("numba.np.arraymath")
        if arraymath is not None and getattr(arraymath, "ensure_blas", None) is not ensure_blas:
            arraymath.ensure_blas = ensure_blas


@contextmanager
def _runtime_only(targetctx, seconds: dict | None = None):
    """numba's cache loads with its runtime started, the compiler's registry refresh skipped (the
    refresh runs as usual before anything is compiled) and its BLAS check deferred
    (:func:`_blas_check_deferred`); with ``seconds``, the time of the runtime's start and of the
    check's import of numba.np are added to it."""
    import time

    t0 = time.perf_counter()
    from numba.core.runtime import nrt

    nrt.rtsys.initialize(targetctx)  # compiles the runtime's own functions, in every process
    t1 = time.perf_counter()
    targetctx.refresh = lambda: None  # shadows the method on this instance only
    try:
        with _blas_check_deferred():
            if seconds is not None:
                seconds["numba runtime start"] = t1 - t0
                seconds["numba.np implementation modules"] = time.perf_counter() - t1
            yield
    finally:
        del targetctx.refresh


def load_cached(dispatchers, seconds: dict | None = None) -> int:
    """Load every variant numba's cache holds of each of ``dispatchers`` not loaded yet, without
    calling them; returns how many variants it loaded.  With ``seconds``, the time of each step is
    added to it (the runtime's start, then each kernel by name: its index read and its libraries
    loaded).  Should numba's internals have moved (or a cache file be unreadable), it loads nothing
    and each kernel is loaded, or compiled, by numba's own path on its first call."""
    import time

    todo = [d for d in dispatchers if not d.overloads]
    if not todo:
        return 0
    loaded = 0
    try:
        with _runtime_only(todo[0].targetctx, seconds):
            for dispatcher in todo:
                t0 = time.perf_counter()
                for sig in _cached_signatures(dispatcher):
                    dispatcher.compile(sig)
                    loaded += 1
                if seconds is not None:
                    seconds[f"load {dispatcher.__name__}"] = time.perf_counter() - t0
    except Exception:  # pragma: no cover - a numba whose cache or context changed
        pass
    return loaded
