"""Compiling ahead of the runs: `saar-mj compile`'s worker processes and a first run's helper."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from saar_mj import compiled, precompile
from saar_mj.runner import compile_runs


def _variants(index: Path) -> Counter:
    """Argument types -> count of the entries of one numba index file (its format: a pickled
    version, then a pickled (source stamp, {(signature, target, code): data file}))."""
    with open(index, "rb") as f:
        pickle.load(f)
        _, overloads = pickle.loads(f.read())
    return Counter(str(key[0]) for key in overloads)


def test_functions_cached_in_two_variants_are_compiled_by_one_worker():
    """The premise of workers sharing one cache folder: a function cached for several argument
    types is compiled by one worker only, which then writes its index alone.  Those functions
    (read from the install's cache after `saar-mj compile`, which set-up runs) are the body
    layer's (saar_mj.sim, called by runs with bodies only), and every kind with bodies is in one
    group; a function of another module with two variants is named."""
    from saar_mj import cli

    assert cli.main(["compile", "--workers", "1"]) == 0  # a moment when set-up compiled already
    folder = Path(os.environ["NUMBA_CACHE_DIR"])
    indexes = list(folder.rglob("*.nbi"))
    assert len(indexes) >= 20
    several = {f"{index.parent.name}/{index.name}": sorted(v) for index in indexes if len(v := _variants(index)) > 1}
    assert several and all(name.startswith("sim_") for name in several), several
    runs = compile_runs()
    with_bodies = [k for k, (_, body) in enumerate(runs) if body != "none"]
    assert with_bodies in precompile.compile_groups(runs)


def test_index_reader_sees_two_variants(tmp_path):
    """The reader above can fail: an index with two signatures gives two."""
    index = tmp_path / "f-1.py311.nbi"
    with open(index, "wb") as f:
        pickle.dump("0.68.1", f)
        f.write(pickle.dumps(("stamp", {("(int64,)", "m", "c"): "f-1.py311.1.nbc",
                                        ("(float64,)", "m", "c"): "f-1.py311.2.nbc"})))
    assert sorted(_variants(index)) == ["(float64,)", "(int64,)"]


@pytest.mark.parametrize("workers", ["1", "2"])
def test_compile_in_workers_or_in_process(workers, capfd):
    """Each kind of run gets its line, with workers (processes) or one after the other here."""
    from saar_mj import cli

    assert cli.main(["compile", "--workers", workers]) == 0
    err = capfd.readouterr().err  # the workers write to this process's stderr
    assert ("in 2 worker processes at once" if workers == "2" else "one after the other") in err, err
    assert sum(f"/{len(compile_runs())}] " in line for line in err.splitlines()) == len(compile_runs())


def test_a_failing_worker_names_its_kinds(capfd):
    """A worker that fails stops the compile, naming its kinds; its own message is printed."""
    runs = compile_runs()
    with pytest.raises(RuntimeError, match=rf"worker compiling kinds {len(runs) + 1} failed"):
        precompile._pool([[len(runs)]], 2)  # a kind the worker does not have
    assert "IndexError" in capfd.readouterr().err


def test_groups_keep_every_kind_once():
    runs = compile_runs()
    groups = precompile.compile_groups(runs)
    assert sorted(k for group in groups for k in group) == list(range(len(runs))) and len(groups) >= 2


def test_workers_must_be_positive(capsys):
    from saar_mj import cli

    with pytest.raises(SystemExit):
        cli.main(["compile", "--workers", "0"])
    assert "--workers: must be at least 1" in capsys.readouterr().err


def test_the_helper_compiles_the_variant_a_run_calls():
    """The helper's control period has the argument types of a run's, for both bodies: a run after
    it in the same process calls the variant it loaded and compiles or loads no other."""
    code = """
from saar_mj import precompile
from saar_mj.runner import run_scene
from saar_mj.sim import control_step
for body, fn in (("pointmass", control_step._pointmass_period), ("quadrotor", control_step._quadrotor_period)):
    precompile.compile_bodies(body)
    first = list(fn.signatures)
    run_scene(None, body=body, duration=0.05, progress=False)
    print(body, len(first), fn.signatures == first)"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["pointmass", "1", "True", "quadrotor", "1", "True"]


class _Started:
    def __init__(self, argv, **kwargs):
        self.argv = argv


@pytest.mark.parametrize("body, loop, cores, cached, starts", [
    ("pointmass", "reference", 2, False, True), ("quadrotor", "reference", 4, False, True),
    ("pointmass", "reference", 1, False, False),  # one core: the run compiles it after its reference layer
    ("pointmass", "reference", 2, True, False),  # only the reference layer to compile
    ("pointmass", "closed", 2, False, False),  # the closed loop calls both from its first period
    ("none", "reference", 2, False, False)])
def test_a_first_run_starts_the_helper_where_it_helps(monkeypatch, body, loop, cores, cached, starts):
    from dataclasses import replace

    from saar_mj.design import design
    from saar_mj.runner import resolve_scene
    from saar_mj.saar.compiled_reference import build_reference
    from saar_mj.saar.reference import ControllerOptions
    from saar_mj.sim import control_step

    sc = resolve_scene(None)
    sc = sc.with_(physics=replace(sc.physics, loop=loop))
    system = build_reference(sc, design(sc), ControllerOptions())
    period = {"pointmass": control_step._pointmass_period, "quadrotor": control_step._quadrotor_period}.get(body)
    monkeypatch.setattr(compiled, "ahead_of_time", lambda kernels: False)  # numba's path
    monkeypatch.setattr(compiled, "is_cached", lambda fn: cached and fn is period)
    monkeypatch.setattr(compiled, "say_no_more", lambda: None)
    monkeypatch.setattr(compiled, "_announced", True)  # no notice printed by this test
    monkeypatch.setattr(compiled, "usable_cores", lambda: cores)
    monkeypatch.setattr(subprocess, "Popen", _Started)
    helper = compiled.prepare_run(system, sc, body, helper=True)
    assert (helper is not None) == starts
    if starts:
        assert helper.argv[1:] == ["-m", "saar_mj.precompile", "bodies", body, str(sc.path)]
    assert compiled.prepare_run(system, sc, body) is None  # only when asked
