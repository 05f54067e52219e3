"""Scene files: load a TOML scenario, validate it, and hold it as arrays.

A scene describes one whole experiment: the leaders' command generator ``S`` and initial states,
the heterogeneous followers ``(A_i, B_i, Q_i, U_i)`` with their gains and initial states, the
digraph (``a_ij``, ``g_ir``), the attacks, the safety distance ``d_s``, the run length, the
integration settings and the world position of the state-space origin.

Every rule violation raises :class:`~saar_mj.errors.SceneError` naming the file and the field.
The paper-specific assumptions (controllability, regulator equation, reachability, spectrum of
``S``) are checked here too, so that nothing downstream runs on a scene the theory excludes.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .errors import SceneError
from .graph import GraphSchedule

PROJECT_ROOT = Path(__file__).resolve().parents[1]
SCENES_DIR = PROJECT_ROOT / "scenes"
ASSETS_DIR = PROJECT_ROOT / "assets"
PAPER_SCENE = SCENES_DIR / "paper.toml"

BODY_TYPES = ("none", "pointmass", "quadrotor")
# the compiled fixed-grid integrators (saar_mj/saar/stepper.py); the others are scipy's adaptive ones
IMPLICIT_EULER_METHOD, BDF2_METHOD = "implicit-euler", "bdf2"
FIXED_STEP_METHODS = (IMPLICIT_EULER_METHOD, BDF2_METHOD)
INTEGRATION_METHODS = ("Radau", "BDF", "LSODA") + FIXED_STEP_METHODS
ATTACK_EXPONENTS = ("t", "t-start")
ATTACK_KINDS = ("exponential", "constant", "sinusoid", "ramp")

# Tolerances of the structural checks (relative to the size of the matrices involved).
REGULATOR_TOL = 1e-9
RANK_TOL = 1e-9
IMAG_AXIS_TOL = 1e-9


@dataclass(frozen=True)
class AttackSet:
    """FDI attacks on the control-input layer (``a``, [N, m]) and the observer layer (``ol``, [N, n]).

    The paper's family is ``kind = "exponential"``: ``amp * exp(rate * tau)`` with ``tau`` equal to
    ``t`` (``exponent = "t"``, the paper's literal form) or ``t - start``.  Kinds beyond the paper,
    per follower and layer: ``constant`` (``amp``), ``sinusoid`` (``amp * sin(omega (t - start) +
    phase)``) and ``ramp`` (``amp + rate (t - start)``).  Every attack is zero before its onset;
    ``a_start``/``ol_start`` [N] hold each follower's onset (default: the global ``start``).
    """

    start: float
    exponent: str
    a_amp: np.ndarray  # control-input layer gamma^a_i
    a_rate: np.ndarray
    ol_amp: np.ndarray  # observer layer gamma^ol_i
    ol_rate: np.ndarray
    a_kind: np.ndarray | None = None  # [N] index into ATTACK_KINDS (None: all exponential)
    ol_kind: np.ndarray | None = None
    a_omega: np.ndarray | None = None  # [N, m] rad/s (sinusoid)
    a_phase: np.ndarray | None = None
    ol_omega: np.ndarray | None = None
    ol_phase: np.ndarray | None = None
    a_start: np.ndarray | None = None  # [N] s
    ol_start: np.ndarray | None = None

    def layer(self, name: str) -> dict[str, np.ndarray]:
        """Arrays of one layer ("a" or "ol") with every optional field filled in."""
        amp = getattr(self, f"{name}_amp")
        N = amp.shape[0]

        def get(key, default):
            value = getattr(self, f"{name}_{key}")
            return default if value is None else value

        return {"amp": amp, "rate": getattr(self, f"{name}_rate"), "kind": get("kind", np.zeros(N, int)),
                "omega": get("omega", np.zeros_like(amp)), "phase": get("phase", np.zeros_like(amp)),
                "start": get("start", np.full(N, self.start))}

    @property
    def paper_family(self) -> bool:
        """True when every attack is the paper's exponential with the global onset."""
        return all(not np.any(self.layer(k)["kind"]) and np.all(self.layer(k)["start"] == self.start)
                   for k in ("a", "ol"))


@dataclass(frozen=True)
class LinkLoss:
    """A communication link that is down on [start, end): follower ``receiver`` stops hearing
    follower ``sender`` (a_ij = 0) or, with ``from_leader``, leader ``sender`` (g_ir = 0)."""

    receiver: int  # 0-based follower index
    sender: int  # 0-based follower or leader index
    from_leader: bool
    start: float
    end: float


@dataclass(frozen=True)
class IntegrationSettings:
    """Reference-layer integrator (see README "Numerics"): an implicit scipy solver ("Radau",
    "BDF", "LSODA") with rtol, atol and max_step, or a compiled fixed-grid one ("implicit-euler",
    "bdf2") with step and step_tol."""

    method: str = "Radau"
    rtol: float = 1e-6
    atol: float = 1e-8
    max_step: float = 0.05  # s
    step: float = 1e-3  # s, the largest step of the fixed-grid methods (a divisor of the output period)
    step_tol: float = 1e-5  # fixed-grid methods: local error indicator allowed per step (relative to 1 + |y|)
    output_rate: float = 1000.0  # Hz, samples written to trajectory.npz
    wall_timeout: float = 900.0  # s of wall time before the run is stopped by the guard
    qp_solver: str = "exact"  # "exact" (active-set LDP) or "osqp"
    kernel: str = "numba"  # "numba" (compiled right-hand side) or "numpy" (the plain definition)


@dataclass(frozen=True)
class SafetySettings:
    """Which pairs the CBF filter considers.

    ``all-pairs`` is the paper's sequential scheme.  ``neighbourhood`` keeps only pairs closer than
    ``radius = d_s_reference + 2 speed_bound refresh_period`` at each refresh (every
    ``refresh_period`` seconds): two followers moving at most ``speed_bound`` close their distance by
    at most ``2 speed_bound refresh_period`` before the next refresh, so a pair left out cannot come
    closer than d_s_reference in between.  The bound is checked at every refresh and violations are
    counted in the summary.  ``joint`` and ``joint-neighbourhood`` (beyond the paper) solve one QP
    over all followers' inputs instead of the sequential ones, over all pairs or over the
    neighbour list (see ``saar_mj.saar.barrier``).
    """

    scheme: str = "all-pairs"
    speed_bound: float = 20.0  # m/s
    refresh_period: float = 0.02  # s
    input_bound: float | None = None  # |u_ik| <= input_bound in every CBF QP (None: the paper's QP)

    def radius(self, d_s_reference: float) -> float:
        return d_s_reference + 2.0 * self.speed_bound * self.refresh_period

    @property
    def joint(self) -> bool:
        """One QP over all inputs (else the paper's sequential backward scheme)."""
        return self.scheme.startswith("joint")

    @property
    def neighbourhood(self) -> bool:
        """Pairs limited to the neighbour list of each refresh."""
        return self.scheme.endswith("neighbourhood")


CBF_SCHEMES = ("all-pairs", "neighbourhood", "joint", "joint-neighbourhood")
CONTACT_CHECKS = ("auto", "sensors", "contact-list")
LOOPS = ("reference", "closed")  # physics.loop: bodies follow the integrated reference, or SAAR runs on them
STARTS = ("reference", "hover")  # physics.start: bodies start on the reference's motion, or at rest at its start


@dataclass(frozen=True)
class MeasurementNoise:
    """White Gaussian noise on the body states the tracking loops measure (a fault beyond the paper).

    At every control update each follower's measured position and linear velocity get
    independent zero-mean Gaussian noise of standard deviation ``position`` (m) and
    ``velocity`` (m/s) per axis.  Only the controller's measurement is noisy: the physics and
    the recorded body states stay true.  ``seed`` makes the noise reproducible.
    """

    position: float = 0.0  # m, standard deviation per axis
    velocity: float = 0.0  # m/s, standard deviation per axis
    seed: int = 0

    @property
    def active(self) -> bool:
        return self.position > 0.0 or self.velocity > 0.0


@dataclass(frozen=True)
class WeakMotor:
    """One weakened actuator (a fault beyond the paper): from ``start`` the actuator of number
    ``motor`` (1-based, in the body model's order: rotors 1..4 of the quadrotor, forces x, y, z
    of the point mass) of follower ``follower`` (its scene name) delivers ``factor`` times the
    force it is commanded.  The tracking loop is not told."""

    follower: str
    motor: int  # 1-based
    factor: float  # in [0, 1]
    start: float = 0.0  # s


@dataclass(frozen=True)
class Wind:
    """A gust (a fault beyond the paper): from ``start`` to ``end`` (s) an external force ``force``
    (N, world frame) pushes the bodies of the followers named in ``followers`` (all when empty),
    through MuJoCo's ``xfrc_applied``.  Neither the trackers nor the body certificate are told."""

    force: tuple[float, float, float] = (0.0, 0.0, 0.0)  # N, world frame
    start: float = 0.0  # s
    end: float = math.inf  # s
    followers: tuple[str, ...] = ()  # scene names; empty: every follower

    def __post_init__(self) -> None:
        object.__setattr__(self, "force", tuple(float(f) for f in self.force))
        object.__setattr__(self, "followers", tuple(str(f) for f in self.followers))

    @property
    def active(self) -> bool:
        return any(f != 0.0 for f in self.force) and self.end > self.start


@dataclass(frozen=True)
class PhysicsSettings:
    """MuJoCo timing, the measured reference-level safety margin per body type, the physics-layer
    faults (measurement noise, weakened motors) and how shell contacts are counted.

    ``contact_check``: "sensors" (a MuJoCo contact sensor per follower pair and per follower
    and the floor), "contact-list" (the same contacts read from ``mjData.contact``, no
    sensors) or "auto" (sensors up to ``saar_mj.sim.scene.AUTO_SENSORS_MAX_N`` followers).

    ``loop``: "reference" (the SAAR reference is integrated first and the bodies follow it) or
    "closed" (the SAAR controller runs every control period on the measured body states;
    :mod:`saar_mj.sim.closed_loop`).

    ``start``: "reference" (the bodies start on the reference: its position, velocity and
    acceleration) or "hover" (at the reference's initial positions, at rest and level).
    """

    timestep: float = 0.001  # s
    control_period: float = 0.001  # s, an integer multiple of timestep
    margin: dict[str, float] = field(default_factory=dict)  # m, body type -> margin
    noise: MeasurementNoise = MeasurementNoise()
    weak_motor: tuple[WeakMotor, ...] = ()
    contact_check: str = "auto"
    loop: str = "reference"
    body_filter: bool = True  # the body certificate (saar_mj.sim.certificate) in the physics loop
    wind: Wind = Wind()
    start: str = "reference"

    def __post_init__(self) -> None:
        # Accept the plain dicts and lists of the JSON stored in trajectory.npz (physics_json).
        if isinstance(self.noise, dict):
            object.__setattr__(self, "noise", MeasurementNoise(**self.noise))
        if isinstance(self.wind, dict):
            object.__setattr__(self, "wind", Wind(**self.wind))
        object.__setattr__(self, "weak_motor", tuple(WeakMotor(**w) if isinstance(w, dict) else w
                                                     for w in self.weak_motor))


@dataclass(frozen=True)
class Scenario:
    """A validated scene.  Shapes: N followers, M leaders, state dim n, input dim m."""

    name: str
    path: Path | None
    S: np.ndarray  # [n, n]
    leaders_x0: np.ndarray  # [M, n]
    follower_names: tuple[str, ...]
    A: np.ndarray  # [N, n, n]
    B: np.ndarray  # [N, n, m]
    Q: np.ndarray  # [N, n, n]
    U: np.ndarray  # [N, m, m]
    x0: np.ndarray  # [N, n]
    zeta0: np.ndarray  # [N, n]
    theta0: np.ndarray  # [N]
    rhohat0: np.ndarray  # [N]
    q: np.ndarray  # [N]   observer adaptation gains q_i
    alpha: np.ndarray  # [N] compensator adaptation gains alpha_i
    c: np.ndarray  # [N]   boundary-layer decay c_i
    delta: np.ndarray  # [N, N] CBF class-K gains delta_ij
    c0: float  # fixed observer gain of the standard controller
    layer_floor: float  # floor on the compensator's boundary layer exp(-c_i t^2); 0 = the paper
    adjacency: np.ndarray  # [N, N] a_ij: follower i receives from follower j
    pinning: np.ndarray  # [N, M] g_ir: follower i receives from leader r
    attacks: AttackSet
    d_s: float  # m
    duration: float  # s
    origin: np.ndarray  # [3] world position of the state origin, m
    integration: IntegrationSettings
    physics: PhysicsSettings
    link_loss: tuple[LinkLoss, ...] = ()
    safety: SafetySettings = SafetySettings()

    @property
    def N(self) -> int:
        return self.A.shape[0]

    @property
    def M(self) -> int:
        return self.leaders_x0.shape[0]

    @property
    def n(self) -> int:
        return self.S.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[2]

    def with_(self, **changes: Any) -> "Scenario":
        """A copy with some fields replaced (no re-validation of the structure)."""
        return replace(self, **changes)

    def margin_for(self, body: str) -> float:
        """Reference-level safety margin for ``body`` (0 for the reference layer alone)."""
        if body == "none":
            return 0.0
        return float(self.physics.margin.get(body, 0.0))


# --------------------------------------------------------------------------------------------
# Parsing helpers


class TomlTable:
    """A TOML table that knows its file and dotted location; its readers raise SceneError naming both."""

    def __init__(self, path: Path | None, where: str, data: Any):
        self.path = path
        self.where = where
        if not isinstance(data, dict):
            raise SceneError(path, where or "<root>", f"must be a table, got {type(data).__name__}")
        self.data = data

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def error(self, key: str, message: str) -> SceneError:
        return SceneError(self.path, self._name(key), message)

    def check_keys(self, allowed: set[str]) -> None:
        unknown = sorted(set(self.data) - allowed)
        if unknown:
            raise self.error(unknown[0], f"unknown key; allowed keys here: {', '.join(sorted(allowed))}")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        if key not in self.data:
            if default is ...:
                raise self.error(key, "missing required key")
            return default
        return self.data[key]

    def table(self, key: str, required: bool = True) -> "TomlTable":
        if key not in self.data:
            if required:
                raise self.error(key, "missing required table")
            return TomlTable(self.path, self._name(key), {})
        return TomlTable(self.path, self._name(key), self.data[key])

    def tables(self, key: str) -> list["TomlTable"]:
        value = self.raw(key)
        if not isinstance(value, list) or not value:
            raise self.error(key, "must be a non-empty array of tables ([[...]])")
        return [TomlTable(self.path, f"{self._name(key)}[{k}]", v) for k, v in enumerate(value)]

    def number(self, key: str, default: Any = ..., *, positive: bool = False, nonneg: bool = False) -> float:
        return self._number(key, self.raw(key, default), positive=positive, nonneg=nonneg)

    def _number(self, key: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self.error(key, f"must be finite, got {value}")
        if positive and value <= 0:
            raise self.error(key, f"must be positive, got {value}")
        if nonneg and value < 0:
            raise self.error(key, f"must be non-negative, got {value}")
        return value

    def integer(self, key: str, default: Any = ..., *, minimum: int | None = None) -> int:
        """A TOML integer (not a float, not a bool), at least ``minimum``."""
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"must be an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(key, f"must be at least {minimum}, got {value}")
        return value

    def boolean(self, key: str, default: Any = ...) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"must be true or false, got {value!r}")
        return value

    def interval(self, key: str, default: Any = ..., *, positive: bool = False,
                 nonneg: bool = False) -> tuple[float, float]:
        """``[low, high]``, or one number for low = high; ``positive``/``nonneg`` bound low."""
        value = self.raw(key, default)
        if isinstance(value, list):
            if len(value) != 2:
                raise self.error(key, f"must be [low, high] or one number, got a list of {len(value)}")
            low, high = (self._number(key, v) for v in value)
        else:
            low = high = self._number(key, value)
        if low > high:
            raise self.error(key, f"low must not exceed high, got [{low}, {high}]")
        if (positive and low <= 0) or (nonneg and low < 0):
            raise self.error(key, f"every value must be {'>' if positive else '>='} 0, got low = {low}")
        return low, high

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str):
            raise self.error(key, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(key, f"must be one of {', '.join(choices)}; got {value!r}")
        return value

    def array(self, key: str, shape: tuple[int | None, ...], default: Any = ...) -> np.ndarray:
        value = self.raw(key, default)
        return _as_array(value, shape, lambda msg: self.error(key, msg))


def _as_array(value: Any, shape: tuple[int | None, ...], err) -> np.ndarray:
    def check_numbers(v: Any, depth: int) -> None:
        if depth == len(shape):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise err(f"entries must be numbers, got {v!r}")
            return
        if not isinstance(v, list):
            raise err(f"must be a {len(shape)}-d array of numbers, got {v!r}")
        for item in v:
            check_numbers(item, depth + 1)

    check_numbers(value, 0)
    try:
        arr = np.array(value, dtype=float)
    except ValueError:
        raise err("rows have unequal lengths") from None
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "x".join("?" if s is None else str(s) for s in shape)
        got = "x".join(str(a) for a in arr.shape) if arr.ndim else "scalar"
        raise err(f"must have shape {want}, got {got}")
    if not np.all(np.isfinite(arr)):
        raise err("entries must be finite (no NaN or inf)")
    return arr


# --------------------------------------------------------------------------------------------
# Structural checks from the paper


def controllable(A: np.ndarray, B: np.ndarray) -> bool:
    """Kalman rank test rank [B, AB, ..., A^(n-1) B] = n (Assumption 3)."""
    n = A.shape[0]
    blocks, AkB = [], B
    for _ in range(n):
        blocks.append(AkB)
        AkB = A @ AkB
    ctrb = np.hstack(blocks)
    sv = np.linalg.svd(ctrb, compute_uv=False)
    return bool(sv[-1] > RANK_TOL * max(1.0, sv[0])) if len(sv) >= n else False


def regulator_residual(A: np.ndarray, B: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares Pi_i of S = A_i + B_i Pi_i (eq: solution for tracking) and its residual."""
    Pi, *_ = np.linalg.lstsq(B, S - A, rcond=None)
    return Pi, float(np.linalg.norm(A + B @ Pi - S))


def reachable_followers(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """Boolean mask: followers with a directed path from at least one leader (Assumption 1)."""
    reached = pinning.sum(axis=1) > 0
    while True:
        new = reached | ((adjacency > 0) & reached[None, :]).any(axis=1)
        if (new == reached).all():
            return reached
        reached = new


def spectrum_meets_assumption2(S: np.ndarray) -> tuple[bool, str]:
    """Assumption 2: Re(lambda) <= 0, and eigenvalues on the imaginary axis are not repeated."""
    lam = np.linalg.eigvals(S)
    scale = max(1.0, float(np.abs(lam).max()))
    if np.any(lam.real > IMAG_AXIS_TOL * scale):
        return False, f"has eigenvalues with positive real part: {np.round(lam, 6).tolist()}"
    axis = lam[np.abs(lam.real) <= IMAG_AXIS_TOL * scale]
    for a in range(len(axis)):
        for b in range(a + 1, len(axis)):
            if abs(axis[a] - axis[b]) <= 1e-7 * scale:
                return False, f"has a repeated eigenvalue on the imaginary axis: {axis[a]:.6g}"
    return True, ""


def _is_symmetric_pd(M: np.ndarray) -> bool:
    if not np.allclose(M, M.T, atol=1e-12 * max(1.0, np.abs(M).max())):
        return False
    return bool(np.linalg.eigvalsh(M).min() > 0)


# --------------------------------------------------------------------------------------------
# Loading


def load_scene(path: str | Path) -> Scenario:
    """Read and validate a scene file; raises SceneError naming the file and field."""
    path = Path(path)
    return parse_scene(read_toml(path, "scene"), path)


def read_toml(path: Path, what: str) -> dict:
    """The TOML file at ``path``; SceneError (field '<file>') when it is missing or not valid TOML."""
    if not path.is_file():
        raise SceneError(path, "<file>", f"no such {what} file")
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(path, "<file>", f"not valid TOML: {exc}") from None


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
                      "qp_solver", "kernel"})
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
        qp_solver=integ.string("qp_solver", d.qp_solver, ("exact", "osqp")),
        kernel=integ.string("kernel", d.kernel, ("numba", "numpy")),
    )


def _read_physics(phys: TomlTable, integration: IntegrationSettings, names: list[str] | None) -> PhysicsSettings:
    """[physics]: timestep and control period (each a whole multiple of the one below it, down to the
    fixed-grid step), margins, noise, weak motors and wind (naming followers in ``names``), the contact
    check, the loop, the bodies' start and the body certificate."""
    path = phys.path
    phys.check_keys({"timestep", "control_period", "margin", "noise", "weak_motor", "contact_check", "loop",
                     "body_filter", "wind", "start"})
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
                           body_filter=phys.boolean("body_filter", pd.body_filter), wind=wind,
                           start=phys.string("start", pd.start, STARTS))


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


# --------------------------------------------------------------------------------------------
# The scenario inside trajectory.npz


def scenario_arrays(sc: Scenario) -> dict[str, Any]:
    """The scenario's numbers under the names of the output contract (trajectory.npz)."""
    import json
    from dataclasses import asdict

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
    import json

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
