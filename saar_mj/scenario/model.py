"""What a scenario is: the frozen settings of one experiment (leaders, followers, digraph, attacks,
integration, physics, safety) and the names of the choices each field may take."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

PROJECT_ROOT = Path(__file__).resolve().parents[2]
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
    wall_timeout: float = 900.0  # s of wall time integrating (compile time not counted) before the guard stops it
    # fixed-grid methods: check the run against a companion run at a quarter of step_tol (see companion_on)
    companion: bool = True
    qp_solver: str = "exact"  # "exact" (active-set LDP) or "osqp"
    kernel: str = "numba"  # "numba" (compiled right-hand side) or "numpy" (the plain definition)

    def companion_on(self, method: str | None = None) -> bool:
        """Whether a run with ``method`` (default: this method) is checked by a companion run: a
        fixed-grid run with ``companion`` set.  Each of their steps can stay within step_tol and the
        run still part from Radau where the compensator's boundary layer turns state errors far below
        the tolerance into other inputs (README "The fixed-grid integrators")."""
        return self.companion and (method or self.method) in FIXED_STEP_METHODS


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
# physics.start: bodies start on the reference's motion, at rest at its start, or at its start moving along its
# velocity as fast as lets every body still brake to rest apart (sim/physics.py, safe_start_factor)
STARTS = ("reference", "hover", "safe")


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
    acceleration), "hover" (at the reference's initial positions, at rest and level) or "safe" (at
    those positions, level, moving along the reference's initial velocity scaled by the largest factor
    at which the whole swarm can still brake to rest apart, :func:`saar_mj.sim.physics.safe_start_factor`).
    """

    timestep: float = 0.001  # s
    control_period: float = 0.001  # s, an integer multiple of timestep
    margin: dict[str, float] = field(default_factory=dict)  # m, body type -> margin
    noise: MeasurementNoise = MeasurementNoise()
    weak_motor: tuple[WeakMotor, ...] = ()
    contact_check: str = "auto"
    loop: str = "reference"
    body_filter: bool = True  # the body certificate (saar_mj.sim.certificate) in the physics loop
    certificate_threads: int | str = "auto"  # its threads: "auto" or a number, 1 serial (saar_mj.sim.certificate_threads)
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
