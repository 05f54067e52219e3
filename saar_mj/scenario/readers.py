"""Reading a scene file: one reader per table (``[scene]``, ``[integration]``, ``[physics]``,
``[leaders]``, ``[[followers]]``, ``[graph]``, ``[controller]``, ``[attacks]``), each checking its
fields, then the checks across tables."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SceneError
from ..graph import GraphSchedule
from .assumptions import (REGULATOR_TOL, _is_symmetric_pd, controllable, reachable_followers, regulator_residual,
                          spectrum_meets_assumption2)
from .model import (ATTACK_EXPONENTS, ATTACK_KINDS, BODY_TYPES, CBF_SCHEMES, CONTACT_CHECKS, FIXED_STEP_METHODS,
                    INTEGRATION_METHODS, LOOPS, STARTS, AttackSet, IntegrationSettings, LinkLoss, MeasurementNoise,
                    PhysicsSettings, SafetySettings, Scenario, WeakMotor, Wind)
from .toml_table import TomlTable, read_toml


def load_scene(path: str | Path) -> Scenario:
    """Read and validate a scene file; raises SceneError naming the file and field."""
    path = Path(path)
    return parse_scene(read_toml(path, "scene"), path)


def parse_scene(data: dict, path: Path | None = None) -> Scenario:
    """Validate a scene given as a TOML-shaped dict (``path`` is only used in messages).

    One reader per table, in this order (the first problem found is the one reported)."""
    root = TomlTable(path, "", data)
    root.check_keys({"scene", "integration", "physics", "leaders", "graph", "controller", "attacks", "followers"})
    name, duration, d_s, origin = _read_scene(root.table("scene"), path)
    integration = _read_integration(root.table("integration", required=False))
    physics = _read_physics(root.table("physics", required=False), integration, _declared_names(data))
    S, leaders_x0 = _read_leaders(root.table("leaders"))
    followers, attack_entries = _read_followers(root.tables("followers"), S)
    names = followers["name"]
    if len(set(names)) != len(names):
        raise SceneError(path, "followers.name", f"names must be unique, got {names}")
    adjacency, pinning, link_loss = _read_graph(root.table("graph"), names, len(leaders_x0))
    c0, layer_floor, safety, delta = _read_controller(root.table("controller"), len(names))
    attacks = _read_attacks(root.table("attacks", required=False), attack_entries)
    x0 = np.array(followers["x0"])
    _check_initial_distances(path, x0, names, d_s)
    return Scenario(
        name=name, path=path, S=S, leaders_x0=leaders_x0, follower_names=tuple(names),
        A=np.array(followers["A"]), B=np.array(followers["B"]), Q=np.array(followers["Q"]),
        U=np.array(followers["U"]), x0=x0, zeta0=np.array(followers["zeta0"]),
        theta0=np.array(followers["theta0"]), rhohat0=np.array(followers["rhohat0"]), q=np.array(followers["q"]),
        alpha=np.array(followers["alpha"]), c=np.array(followers["c"]), delta=delta, c0=c0,
        layer_floor=layer_floor, adjacency=adjacency, pinning=pinning, attacks=attacks, d_s=d_s,
        duration=duration, origin=origin, integration=integration, physics=physics, link_loss=tuple(link_loss),
        safety=safety,
    )


def _read_scene(scene: TomlTable, path: Path | None) -> tuple[str, float, float, np.ndarray]:
    """[scene]: name (default the file's stem), description, duration > 0, d_s > 0, origin (3)."""
    scene.check_keys({"name", "description", "duration", "d_s", "origin"})
    name = scene.string("name", default=path.stem if path else "scene")
    scene.string("description", default="")
    duration = scene.number("duration", positive=True)
    d_s = scene.number("d_s", positive=True)
    return name, duration, d_s, scene.array("origin", (3,), default=[0.0, 0.0, 0.0])


def _read_integration(integ: TomlTable) -> IntegrationSettings:
    """[integration]: the method and its tolerances (all positive), the output rate, the QP solver and
    kernel; a fixed-grid method needs the compiled kernel's exact QP path."""
    integ.check_keys({"method", "rtol", "atol", "max_step", "step", "step_tol", "output_rate", "wall_timeout",
                      "companion", "qp_solver", "kernel"})
    d = IntegrationSettings()
    return IntegrationSettings(
        method=integ.string("method", d.method, INTEGRATION_METHODS),
        rtol=integ.number("rtol", d.rtol, positive=True),
        atol=integ.number("atol", d.atol, positive=True),
        max_step=integ.number("max_step", d.max_step, positive=True),
        step=integ.number("step", d.step, positive=True),
        step_tol=integ.number("step_tol", d.step_tol, positive=True),
        output_rate=integ.number("output_rate", d.output_rate, positive=True),
        wall_timeout=integ.number("wall_timeout", d.wall_timeout, positive=True),
        companion=integ.boolean("companion", d.companion),
        qp_solver=integ.string("qp_solver", d.qp_solver, ("exact", "osqp")),
        kernel=integ.string("kernel", d.kernel, ("numba", "numpy")),
    )


def _read_physics(phys: TomlTable, integration: IntegrationSettings, names: list[str] | None) -> PhysicsSettings:
    """[physics]: timestep and control period (each a whole multiple of the one below it, down to the
    fixed-grid step), margins, noise, weak motors and wind (naming followers in ``names``), the contact
    check, the loop, the bodies' start and the body certificate."""
    path = phys.path
    phys.check_keys({"timestep", "control_period", "margin", "noise", "weak_motor", "contact_check", "loop",
                     "body_filter", "certificate_threads", "wind", "start"})
    pd = PhysicsSettings()
    timestep = phys.number("timestep", pd.timestep, positive=True)
    control_period = phys.number("control_period", pd.control_period, positive=True)
    _check_multiple(path, "physics.control_period", control_period / timestep, "physics.timestep divided into")
    output_period = 1.0 / integration.output_rate
    _check_multiple(path, "integration.output_rate", output_period / control_period,
                    "the output period divided by physics.control_period")
    if integration.method in FIXED_STEP_METHODS:
        _check_multiple(path, "integration.step", output_period / integration.step,
                        "the output period (1 / integration.output_rate) divided by integration.step")
        if integration.kernel != "numba" or integration.qp_solver != "exact":
            raise SceneError(path, "integration.method", f'"{integration.method}" runs on the compiled kernel '
                             'only (kernel = "numba", qp_solver = "exact")')
    margin_tab = phys.table("margin", required=False)
    margin_tab.check_keys(set(BODY_TYPES) - {"none"})
    margin = {k: margin_tab.number(k, nonneg=True) for k in margin_tab.data}
    noise_tab = phys.table("noise", required=False)
    noise_tab.check_keys({"position", "velocity", "seed"})
    seed = noise_tab.number("seed", 0, nonneg=True)
    if seed != int(seed):
        raise noise_tab.error("seed", f"must be a whole number, got {seed}")
    noise = MeasurementNoise(position=noise_tab.number("position", 0.0, nonneg=True),
                             velocity=noise_tab.number("velocity", 0.0, nonneg=True), seed=int(seed))
    weak_motor = _read_weak_motors(phys, names) if phys.has("weak_motor") else []
    wind = _read_wind(phys.table("wind"), names) if phys.has("wind") else Wind()
    return PhysicsSettings(timestep=timestep, control_period=control_period, margin=margin, noise=noise,
                           weak_motor=tuple(weak_motor),
                           contact_check=phys.string("contact_check", pd.contact_check, CONTACT_CHECKS),
                           loop=phys.string("loop", pd.loop, LOOPS),
                           body_filter=phys.boolean("body_filter", pd.body_filter),
                           certificate_threads=_read_threads(phys, pd.certificate_threads), wind=wind,
                           start=phys.string("start", pd.start, STARTS))


def _read_threads(phys: TomlTable, default: int | str) -> int | str:
    """physics.certificate_threads: "auto" or a whole number of threads >= 1 (1: the serial kernel)."""
    value = phys.raw("certificate_threads", default)
    if value == "auto":
        return value
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise phys.error("certificate_threads", f'must be "auto" or a whole number of threads >= 1, got {value!r}')
    return value


def _declared_names(data: dict) -> list[str] | None:
    """The follower names [[followers]] declares, for the tables read before it (None when
    [[followers]] is not an array; it is checked itself later)."""
    raw = data.get("followers")
    if not isinstance(raw, list):
        return None
    return [str(f.get("name", str(k + 1))) for k, f in enumerate(raw) if isinstance(f, dict)]


def _read_weak_motors(phys: TomlTable, known: list[str] | None) -> list[WeakMotor]:
    """physics.weak_motor: one inline table or an array of them, each a follower's motor 1..4 left
    with a share ``factor`` in [0, 1] of its thrust from ``start``; a motor at most once."""
    raw = phys.raw("weak_motor")
    entries = ([TomlTable(phys.path, f"physics.weak_motor[{k}]", v) for k, v in enumerate(raw)]
               if isinstance(raw, list) else [phys.table("weak_motor")])
    weak_motor: list[WeakMotor] = []
    for wt in entries:
        wt.check_keys({"follower", "motor", "factor", "start"})
        who = wt.string("follower")
        if known is not None and who not in known:
            raise wt.error("follower", f"no follower named {who!r}; followers: {known}")
        motor = wt.number("motor")
        if motor != int(motor) or not 1 <= motor <= 4:
            raise wt.error("motor", f"must be a motor number 1..4 (point masses: 1..3), got {motor:g}")
        factor = wt.number("factor", nonneg=True)
        if factor > 1:
            raise wt.error("factor", f"must lie in [0, 1] (the share of the thrust left), got {factor}")
        entry = WeakMotor(follower=who, motor=int(motor), factor=factor, start=wt.number("start", 0.0, nonneg=True))
        if any((w.follower, w.motor) == (entry.follower, entry.motor) for w in weak_motor):
            raise wt.error("motor", f"motor {entry.motor} of follower {who!r} is weakened twice")
        weak_motor.append(entry)
    return weak_motor


def _read_wind(wt: TomlTable, known: list[str] | None) -> Wind:
    """physics.wind: a force (3) on the named followers (all when none are named) from start to end."""
    wt.check_keys({"force", "start", "end", "followers"})
    start = wt.number("start", 0.0, nonneg=True)
    end = wt.number("end", positive=True) if wt.has("end") else math.inf
    if not end > start:
        raise wt.error("end", f"must come after start ({start:g} s), got {end:g}")
    who = wt.raw("followers", [])
    if not isinstance(who, list) or not all(isinstance(f, str) for f in who):
        raise wt.error("followers", f"must be a list of follower names, got {who!r}")
    for name in who:
        if known is not None and name not in known:
            raise wt.error("followers", f"no follower named {name!r}; followers: {known}")
    return Wind(force=tuple(wt.array("force", (3,))), start=start, end=end, followers=tuple(who))


def _read_leaders(leaders: TomlTable) -> tuple[np.ndarray, np.ndarray]:
    """[leaders]: a square S meeting Assumption 2 and the initial states x0 [M, n], M >= 1."""
    leaders.check_keys({"S", "x0"})
    S = leaders.array("S", (None, None))
    n = S.shape[0]
    if S.shape != (n, n):
        raise leaders.error("S", f"must be square, got {S.shape[0]}x{S.shape[1]}")
    ok, why = spectrum_meets_assumption2(S)
    if not ok:
        raise leaders.error("S", f"violates Assumption 2 (non-positive real parts, simple imaginary eigenvalues): {why}")
    leaders_x0 = leaders.array("x0", (None, n))
    if leaders_x0.shape[0] < 1:
        raise leaders.error("x0", "needs at least one leader")
    return S, leaders_x0


FOLLOWER_FIELDS = ("name", "A", "B", "Q", "U", "x0", "zeta0", "theta0", "rhohat0", "q", "alpha", "c")


def _read_followers(followers: list[TomlTable], S: np.ndarray) -> tuple[dict[str, list], dict[str, list[dict]]]:
    """[[followers]]: every follower's fields (lists by field name) and its attack entries by layer."""
    fields: dict[str, list] = {k: [] for k in FOLLOWER_FIELDS}
    attack_entries: dict[str, list[dict]] = {"a": [], "ol": []}
    m = None
    for k, f in enumerate(followers):
        row, m = _read_follower(f, k, S, m)
        for key in FOLLOWER_FIELDS:
            fields[key].append(row[key])
        for layer in ("a", "ol"):
            dim = m if layer == "a" else S.shape[0]  # gamma^a_i acts on u_i, gamma^ol_i on zeta_i
            attack_entries[layer].append(_read_attack(f, f"attack_{layer}", dim))
    return fields, attack_entries


def _read_follower(f: TomlTable, k: int, S: np.ndarray, m: int | None) -> tuple[dict[str, Any], int]:
    """One follower: (A, B) controllable (Assumption 3) with the regulator equation solvable, the same
    input dimension m as the others, Q and U symmetric positive definite, positive q, alpha, c."""
    n = S.shape[0]
    f.check_keys({*FOLLOWER_FIELDS, "attack_a", "attack_ol"})
    row: dict[str, Any] = {"name": f.string("name", default=str(k + 1))}
    A = f.array("A", (n, n))
    B = f.array("B", (n, None))
    if m is None:
        m = B.shape[1]
    elif B.shape[1] != m:
        raise f.error("B", f"all followers must have the same input dimension m = {m}, got {B.shape[1]}")
    if not controllable(A, B):
        raise f.error("B", "(A, B) is not controllable (Assumption 3)")
    _, res = regulator_residual(A, B, S)
    if res > REGULATOR_TOL * max(1.0, np.linalg.norm(S)):
        raise f.error("B", f"regulator equation S = A + B Pi has no solution (residual {res:.3g})")
    Q = f.array("Q", (n, n))
    if not _is_symmetric_pd(Q):
        raise f.error("Q", "must be symmetric positive definite")
    U = f.array("U", (m, m))
    if not _is_symmetric_pd(U):
        raise f.error("U", "must be symmetric positive definite")
    row.update(A=A, B=B, Q=Q, U=U, x0=f.array("x0", (n,)), zeta0=f.array("zeta0", (n,), default=[0.0] * n),
               theta0=f.number("theta0", 0.0), rhohat0=f.number("rhohat0", 0.0), q=f.number("q", positive=True),
               alpha=f.number("alpha", positive=True), c=f.number("c", positive=True))
    return row, m


def _read_attack(f: TomlTable, key: str, dim: int) -> dict[str, Any]:
    """A follower's attack_a / attack_ol table: its kind and the parameters that kind needs (none: no attack)."""
    zeros = [0.0] * dim
    if not f.has(key):
        return {"kind": 0, "amp": np.zeros(dim), "rate": np.zeros(dim), "omega": np.zeros(dim),
                "phase": np.zeros(dim), "start": None}
    at = f.table(key)
    at.check_keys({"kind", "amp", "rate", "omega", "phase", "start"})
    kind = at.string("kind", "exponential", ATTACK_KINDS)
    needs_rate = kind in ("exponential", "ramp")
    return {"kind": ATTACK_KINDS.index(kind), "amp": at.array("amp", (dim,)),
            "rate": at.array("rate", (dim,)) if needs_rate else at.array("rate", (dim,), zeros),
            "omega": at.array("omega", (dim,)) if kind == "sinusoid" else at.array("omega", (dim,), zeros),
            "phase": at.array("phase", (dim,), zeros),
            "start": at.number("start", None, nonneg=True) if at.has("start") else None}


def _read_graph(graph: TomlTable, names: list[str], M: int) -> tuple[np.ndarray, np.ndarray, list[LinkLoss]]:
    """[graph]: non-negative weights a_ij (no self-loops) and g_ir giving every follower a directed
    path from a leader (Assumption 1), and the link-loss schedule."""
    N = len(names)
    graph.check_keys({"adjacency", "pinning", "link_loss"})
    adjacency = graph.array("adjacency", (N, N))
    pinning = graph.array("pinning", (N, M))
    if np.any(adjacency < 0):
        raise graph.error("adjacency", "weights a_ij must be non-negative")
    if np.any(np.diag(adjacency) != 0):
        raise graph.error("adjacency", "self-loops a_ii must be zero")
    if np.any(pinning < 0):
        raise graph.error("pinning", "weights g_ir must be non-negative")
    reached = reachable_followers(adjacency, pinning)
    if not reached.all():
        bad = [names[i] for i in np.flatnonzero(~reached)]
        raise graph.error("pinning", f"followers {bad} have no directed path from any leader (Assumption 1)")
    link_loss = []
    if graph.has("link_loss"):
        link_loss = [_read_link_loss(lt, names, adjacency, pinning) for lt in graph.tables("link_loss")]
        _check_link_loss_reach(graph, adjacency, pinning, link_loss, names)
    return adjacency, pinning, link_loss


def _read_link_loss(lt: TomlTable, names: list[str], adjacency: np.ndarray, pinning: np.ndarray) -> LinkLoss:
    """One graph.link_loss entry: an existing link into ``receiver`` from one ``sender`` follower or
    ``leader`` (1..M), down from start to a later end."""
    M = pinning.shape[1]
    lt.check_keys({"receiver", "sender", "leader", "start", "end"})
    receiver = lt.string("receiver")
    if receiver not in names:
        raise lt.error("receiver", f"no follower named {receiver!r}; followers: {names}")
    if lt.has("leader") == lt.has("sender"):
        raise lt.error("sender", "give exactly one of sender (a follower name) or leader (1..M)")
    i = names.index(receiver)
    if lt.has("sender"):
        sender = lt.string("sender")
        if sender not in names:
            raise lt.error("sender", f"no follower named {sender!r}; followers: {names}")
        j, from_leader = names.index(sender), False
        if adjacency[i, j] == 0:
            raise lt.error("sender", f"there is no link from follower {sender} to follower {receiver}")
    else:
        r = lt.number("leader")
        if r != int(r) or not 1 <= r <= M:
            raise lt.error("leader", f"must be a leader number 1..{M}, got {r}")
        j, from_leader = int(r) - 1, True
        if pinning[i, j] == 0:
            raise lt.error("leader", f"there is no link from leader {j + 1} to follower {receiver}")
    start, end = lt.number("start", nonneg=True), lt.number("end", positive=True)
    if end <= start:
        raise lt.error("end", f"must be later than start = {start}")
    return LinkLoss(i, j, from_leader, start, end)


def _read_controller(ctrl: TomlTable, N: int) -> tuple[float, float, SafetySettings, np.ndarray]:
    """[controller]: c0 > 0, the layer floor, the CBF scheme and its bounds, and delta (one positive
    number, or an N x N array positive above the diagonal)."""
    ctrl.check_keys({"c0", "delta", "layer_floor", "cbf_scheme", "speed_bound", "refresh_period", "input_bound"})
    c0 = ctrl.number("c0", positive=True)
    layer_floor = ctrl.number("layer_floor", 0.0, nonneg=True)
    sd = SafetySettings()
    safety = SafetySettings(scheme=ctrl.string("cbf_scheme", sd.scheme, CBF_SCHEMES),
                            speed_bound=ctrl.number("speed_bound", sd.speed_bound, positive=True),
                            refresh_period=ctrl.number("refresh_period", sd.refresh_period, positive=True),
                            input_bound=ctrl.number("input_bound", positive=True) if ctrl.has("input_bound") else None)
    delta_raw = ctrl.raw("delta")
    if isinstance(delta_raw, list):
        delta = ctrl.array("delta", (N, N))
        iu = np.triu_indices(N, 1)
        if np.any(delta[iu] <= 0):
            raise ctrl.error("delta", "delta_ij must be positive for every pair i < j")
    else:
        delta = np.full((N, N), ctrl.number("delta", positive=True))
    return c0, layer_floor, safety, delta


def _read_attacks(att: TomlTable, attack_entries: dict[str, list[dict]]) -> AttackSet:
    """[attacks]: the common onset and exponent, joined with the followers' attack tables."""
    att.check_keys({"start", "exponent"})
    start = att.number("start", 0.0, nonneg=True)
    layers = {}
    for layer, entries in attack_entries.items():
        layers.update({f"{layer}_{k}": np.array([e[k] for e in entries]) for k in ("amp", "rate", "omega", "phase")})
        layers[f"{layer}_kind"] = np.array([e["kind"] for e in entries], dtype=int)
        layers[f"{layer}_start"] = np.array([start if e["start"] is None else e["start"] for e in entries])
    return AttackSet(start=start, exponent=att.string("exponent", "t", ATTACK_EXPONENTS), **layers)


def _check_initial_distances(path: Path | None, x0: np.ndarray, names: list[str], d_s: float) -> None:
    """Followers start at least d_s apart."""
    for i in range(len(x0)):
        for j in range(i + 1, len(x0)):
            dist = float(np.linalg.norm(x0[i] - x0[j]))
            if dist < d_s:
                raise SceneError(path, f"followers[{j}].x0",
                                 f"starts {dist:.3g} m from follower {names[i]}, closer than d_s = {d_s}")


def _check_link_loss_reach(graph: "TomlTable", adjacency: np.ndarray, pinning: np.ndarray, losses: list,
                           names: list[str]) -> None:
    """Assumption 1 on every interval of the link-loss schedule: each follower keeps a directed path
    from a leader while links are down."""
    schedule = GraphSchedule(adjacency, pinning, losses)
    switches = schedule.switch_times(0.0, math.inf)
    for t, t_next in zip([0.0] + switches, switches + [math.inf]):
        reached = reachable_followers(*schedule.at(t))
        if not reached.all():
            bad = [names[i] for i in np.flatnonzero(~reached)]
            down = [k for k, loss in enumerate(losses) if loss.start <= t < loss.end]
            raise graph.error("link_loss", f"while entries {down} are down (t in [{t:g}, {t_next:g}) s), followers "
                                           f"{bad} have no directed path from any leader (Assumption 1)")


def check_sample_period(sc: Scenario, body: str) -> None:
    """The fixed-grid step must divide the period at which the reference is sampled: the output
    period for the reference layer alone (checked when the scene is read), physics.control_period
    when bodies follow it.  Raises SceneError naming both fields."""
    if body == "none" or sc.integration.method not in FIXED_STEP_METHODS:
        return
    ratio = sc.physics.control_period / sc.integration.step
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
        raise SceneError(sc.path, "integration.step",
                         f"{sc.integration.step:g} s must divide physics.control_period = "
                         f"{sc.physics.control_period:g} s, the period at which bodies (--body {body}) sample "
                         f"the reference (integration.method = \"{sc.integration.method}\")")


def _check_multiple(path: Path | None, field_name: str, ratio: float, what: str) -> None:
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, abs(ratio)) or round(ratio) < 1:
        raise SceneError(path, field_name, f"{what} must give a positive whole number, got {ratio:.6g}")
