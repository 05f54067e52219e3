"""Scene files: load a TOML scenario, validate it, and hold it as arrays.

A scene describes one whole experiment: the leaders' command generator ``S`` and initial states,
the heterogeneous followers ``(A_i, B_i, Q_i, U_i)`` with their gains and initial states, the
digraph (``a_ij``, ``g_ir``), the attacks, the safety distance ``d_s``, the run length, the
integration settings and the world position of the state-space origin.

Every rule violation raises :class:`~saar_mj.errors.SceneError` naming the file and the field.
The paper-specific assumptions (controllability, regulator equation, reachability, spectrum of
``S``) are checked too, so that nothing downstream runs on a scene the theory excludes.

The parts: :mod:`.model` (the Scenario and its settings), :mod:`.toml_table` (typed field
readers), :mod:`.assumptions` (the paper's assumptions as tests), :mod:`.readers` (one reader per
table of the file) and :mod:`.arrays` (the scenario inside trajectory.npz).  Every public name is
importable from ``saar_mj.scenario``.
"""

from .arrays import scenario_arrays, scenario_from_arrays
from .assumptions import (IMAG_AXIS_TOL, RANK_TOL, REGULATOR_TOL, controllable, reachable_followers,
                          regulator_residual, spectrum_meets_assumption2)
from .model import (ASSETS_DIR, ATTACK_EXPONENTS, ATTACK_KINDS, BDF2_METHOD, BODY_TYPES, CBF_SCHEMES,
                    CONTACT_CHECKS, FIXED_STEP_METHODS, IMPLICIT_EULER_METHOD, INTEGRATION_METHODS, LOOPS,
                    PAPER_SCENE, PROJECT_ROOT, SCENES_DIR, STARTS, AttackSet, IntegrationSettings, LinkLoss,
                    MeasurementNoise, PhysicsSettings, SafetySettings, Scenario, WeakMotor, Wind)
from .readers import FOLLOWER_FIELDS, check_sample_period, load_scene, parse_scene
from .toml_table import TomlTable, read_toml

__all__ = [
    "ASSETS_DIR", "ATTACK_EXPONENTS", "ATTACK_KINDS", "BDF2_METHOD", "BODY_TYPES", "CBF_SCHEMES",
    "CONTACT_CHECKS", "FIXED_STEP_METHODS", "FOLLOWER_FIELDS", "IMAG_AXIS_TOL", "IMPLICIT_EULER_METHOD",
    "INTEGRATION_METHODS", "LOOPS", "PAPER_SCENE", "PROJECT_ROOT", "RANK_TOL", "REGULATOR_TOL", "SCENES_DIR",
    "STARTS", "AttackSet", "check_sample_period", "controllable", "IntegrationSettings", "LinkLoss",
    "load_scene", "MeasurementNoise", "parse_scene", "PhysicsSettings", "reachable_followers", "read_toml",
    "regulator_residual", "SafetySettings", "Scenario", "scenario_arrays", "scenario_from_arrays",
    "spectrum_meets_assumption2", "TomlTable", "WeakMotor", "Wind",
]
