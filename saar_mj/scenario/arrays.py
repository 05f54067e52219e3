"""The scenario inside trajectory.npz: its numbers under the output contract's names, and the
Scenario rebuilt from them."""

from __future__ import annotations

import json
from dataclasses import asdict
from typing import Any

import numpy as np

from .model import AttackSet, IntegrationSettings, LinkLoss, PhysicsSettings, SafetySettings, Scenario


def scenario_arrays(sc: Scenario) -> dict[str, Any]:
    """The scenario's numbers under the names of the output contract (trajectory.npz)."""
    a = sc.attacks
    return {
        "A": sc.A, "B": sc.B, "S": sc.S, "adjacency": sc.adjacency, "pinning": sc.pinning, "Q": sc.Q, "U": sc.U,
        "d_s": sc.d_s, "q": sc.q, "alpha": sc.alpha, "c": sc.c, "delta": sc.delta, "c0": sc.c0,
        "attack_a_amp": a.a_amp, "attack_a_rate": a.a_rate, "attack_ol_amp": a.ol_amp, "attack_ol_rate": a.ol_rate,
        "attack_start": a.start, "attack_exponent": a.exponent, "origin": sc.origin, "leaders_x0": sc.leaders_x0,
        "follower_names": np.array(sc.follower_names), "scene_name": sc.name, "duration": sc.duration,
        "integration_json": json.dumps(asdict(sc.integration)), "physics_json": json.dumps(asdict(sc.physics)),
        "layer_floor": sc.layer_floor, "safety_json": json.dumps(asdict(sc.safety)),
        "link_loss_json": json.dumps([asdict(loss) for loss in sc.link_loss]),
        "attacks_json": json.dumps({layer: {k: np.asarray(v).tolist() for k, v in a.layer(layer).items()}
                                    for layer in ("a", "ol")}),
    }


def scenario_from_arrays(arr: dict[str, np.ndarray]) -> Scenario:
    """Rebuild the Scenario of a run from its trajectory.npz (follower initial states are the first
    samples; the leaders' initial states are stored exactly in ``leaders_x0``)."""
    def f(k):
        return float(np.asarray(arr[k]))

    integ = json.loads(str(arr["integration_json"]))
    phys = json.loads(str(arr["physics_json"]))
    return Scenario(
        name=str(arr["scene_name"]), path=None, S=arr["S"], leaders_x0=arr["leaders_x0"],
        follower_names=tuple(str(s) for s in arr["follower_names"]), A=arr["A"], B=arr["B"], Q=arr["Q"], U=arr["U"],
        x0=arr["x"][0], zeta0=arr["zeta"][0], theta0=arr["theta"][0], rhohat0=arr["rhohat"][0], q=arr["q"],
        alpha=arr["alpha"], c=arr["c"], delta=arr["delta"], c0=f("c0"), layer_floor=f("layer_floor"),
        link_loss=tuple(LinkLoss(**d) for d in json.loads(str(arr["link_loss_json"]))), adjacency=arr["adjacency"],
        safety=SafetySettings(**json.loads(str(arr["safety_json"]))),
        pinning=arr["pinning"],
        attacks=AttackSet(start=f("attack_start"), exponent=str(arr["attack_exponent"]), **{
            f"{layer}_{k}": np.array(v, dtype=int if k == "kind" else float)
            for layer, table in json.loads(str(arr["attacks_json"])).items() for k, v in table.items()}),
        d_s=f("d_s"), duration=f("duration"), origin=arr["origin"], integration=IntegrationSettings(**integ),
        physics=PhysicsSettings(**phys),
    )
