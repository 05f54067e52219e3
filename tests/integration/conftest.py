"""Shared runs of the paper scene (reference layer only), computed once per test session."""

import pytest

from saar_mj.runner import run_scene
from saar_mj.saar.reference import ControllerOptions


@pytest.fixture(scope="session")
def paper_runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    runs = {}
    for name, opts in {"saar": ControllerOptions(), "standard": ControllerOptions.from_flags("standard"),
                       "no_cbf": ControllerOptions.from_flags(no_cbf=True)}.items():
        runs[name] = run_scene(None, opts, body="none", out_dir=out / name, progress=False)
    return runs
