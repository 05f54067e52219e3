"""The sweep SPEC: its tables read and checked (every key but ``sweep.runs`` optional; unknown
keys rejected), the perturbation ranges and the base scene it names."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..scenario import BODY_TYPES, PAPER_SCENE, TomlTable, parse_scene, read_toml


# Perturbations in the fixed order of their random streams (never reorder: it changes the draws).
PERTURBATIONS = ("x0_jitter", "attack_amp_scale", "attack_rate_scale", "attack_rate_offset", "q", "alpha", "c",
                 "delta")
RANGES = PERTURBATIONS[1:]  # every perturbation but x0_jitter is a range
SCALES = ("attack_amp_scale", "attack_rate_scale")  # ranges >= 0 (the gains' ranges are > 0)
GAINS = ("q", "alpha", "c", "delta")


@dataclass(frozen=True)
class Range:
    """A uniform range [low, high]; low == high is a fixed value."""

    low: float
    high: float

    def draw(self, rng: np.random.Generator) -> float:
        return self.low if self.low == self.high else float(rng.uniform(self.low, self.high))


@dataclass(frozen=True)
class SweepSpec:
    path: Path | None
    name: str
    scene: Path
    runs: int
    seed: int
    body: str = "pointmass"
    duration: float | None = None
    ec_tail_bound: float | None = None
    body_filter: bool | None = None  # None: the base scene's physics.body_filter
    controller: str = "saar"
    no_cbf: bool = False
    observer: str | None = None
    no_compensation: bool = False
    x0_jitter: float = 0.0
    ranges: dict[str, Range] = field(default_factory=dict)  # attack_* and gains

    def with_(self, **changes: Any) -> "SweepSpec":
        return replace(self, **changes)

    def options(self):
        from ..saar.reference import ControllerOptions

        return ControllerOptions.from_flags(self.controller, self.no_cbf, self.observer, self.no_compensation)

    def to_json(self) -> dict[str, Any]:
        """The resolved spec (as written to sweep.json)."""
        return {"path": str(self.path) if self.path else None, "name": self.name, "scene": str(self.scene),
                "runs": self.runs, "seed": self.seed, "body": self.body, "duration": self.duration,
                "ec_tail_bound": self.ec_tail_bound, "body_filter": self.body_filter,
                "controller": {"controller": self.controller, "no_cbf": self.no_cbf, "observer": self.observer,
                               "no_compensation": self.no_compensation},
                "perturb": {"x0_jitter": self.x0_jitter, **{k: [r.low, r.high] for k, r in self.ranges.items()}}}


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a sweep SPEC; raises SceneError naming the file and the field."""
    path = Path(path)
    return parse_spec(read_toml(path, "sweep spec"), path)


def parse_spec(data: dict, path: Path | None = None) -> SweepSpec:
    """Validate a SPEC given as a TOML-shaped dict (``path``: for messages and relative scenes)."""
    root = TomlTable(path, "", data)
    root.check_keys({"sweep", "controller", "perturb"})
    spec = SweepSpec(path=path, **_sweep_fields(root.table("sweep", required=False)),
                     **_controller_fields(root.table("controller", required=False)),
                     **_perturb_fields(root.table("perturb", required=False)))
    base_scene_dict(spec)  # the base scene must load
    return spec


def _sweep_fields(sw: TomlTable) -> dict[str, Any]:
    """The ``[sweep]`` table: name, base scene, runs, seed, body, duration, ec_tail_bound."""
    sw.check_keys({"name", "description", "scene", "runs", "seed", "body", "duration", "ec_tail_bound", "body_filter"})
    if not sw.has("runs"):
        raise sw.error("runs", "missing required key (the number of runs)")
    name = sw.string("name", sw.path.stem if sw.path else "sweep")
    sw.string("description", "")
    if sw.has("scene"):
        scene = Path(sw.string("scene"))
        if not scene.is_absolute() and sw.path is not None:
            scene = sw.path.parent / scene
        if not scene.is_file():
            raise sw.error("scene", f"no such scene file: {scene}")
    else:
        scene = PAPER_SCENE
    return {"name": name, "scene": scene, "runs": sw.integer("runs", minimum=1),
            "seed": sw.integer("seed", 0, minimum=0), "body": sw.string("body", "pointmass", BODY_TYPES),
            "duration": sw.number("duration", positive=True) if sw.has("duration") else None,
            "ec_tail_bound": sw.number("ec_tail_bound", positive=True) if sw.has("ec_tail_bound") else None,
            "body_filter": sw.boolean("body_filter") if sw.has("body_filter") else None}


def _controller_fields(ct: TomlTable) -> dict[str, Any]:
    """The ``[controller]`` table: the flags of ``saar-mj run``."""
    ct.check_keys({"controller", "no_cbf", "observer", "no_compensation"})
    controller = ct.string("controller", "saar", ("saar", "standard"))
    no_cbf = ct.boolean("no_cbf", False)
    observer = ct.string("observer", choices=("resilient", "fixed")) if ct.has("observer") else None
    no_compensation = ct.boolean("no_compensation", False)
    if controller == "standard" and observer == "resilient":
        raise ct.error("observer", "the standard controller uses the fixed-gain observer")
    return {"controller": controller, "no_cbf": no_cbf, "observer": observer, "no_compensation": no_compensation}


def _perturb_fields(pt: TomlTable) -> dict[str, Any]:
    """The ``[perturb]`` table: the jitter radius and the ranges (scales >= 0, gains > 0)."""
    pt.check_keys(set(PERTURBATIONS))
    jitter = pt.number("x0_jitter", 0.0, nonneg=True)
    ranges = {key: Range(*pt.interval(key, positive=key in GAINS, nonneg=key in SCALES))
              for key in RANGES if pt.has(key)}
    return {"x0_jitter": jitter, "ranges": ranges}


def base_scene_dict(spec: SweepSpec) -> dict:
    """The base scene as its TOML dict, validated once (SceneError names the scene file)."""
    data = read_toml(spec.scene, "scene")
    parse_scene(data, spec.scene)
    return data
