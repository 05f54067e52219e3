"""One run end to end: scene -> design -> SAAR reference -> bodies -> metrics.

:func:`simulate` runs a checked scene and returns the run (its summary and trajectory are the
contents of summary.json and trajectory.npz); :func:`run_scene`, what ``saar-mj run`` calls,
checks its arguments, simulates, and hands the run to :func:`saar_mj.record.outputs.record_run`
when ``out_dir`` is given.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .compiled import prepare_run
from .design import Design, design
from .errors import InputError
from .metrics import containment_error, ec_norm, min_pair_distance, tail_max
from .progress import Progress
from .saar.compiled_reference import FastReferenceSystem, build_reference
from .saar.reference import ControllerOptions, ReferenceRun, integrate
from .scenario import BODY_TYPES, PAPER_SCENE, Scenario, check_sample_period, load_scene, scenario_arrays

# "inaccurate": the run reached its end, but its integrator or the neighbourhood scheme's speed bound
# says the numbers are not to be trusted (stop_reason says why)
EXIT_STATUS = {"completed": 0, "inaccurate": 3, "non-finite": 3, "timed-out": 3, "physics-fault": 3,
               "interrupted": 130}


@dataclass
class RunResult:
    scenario: Scenario
    options: ControllerOptions
    body: str
    design: Design
    reference: ReferenceRun
    bodies: Any | None  # saar_mj.sim.physics.BodyRun
    summary: dict[str, Any]
    trajectory: dict[str, Any]
    out_dir: Path | None = None

    @property
    def exit_status(self) -> int:
        return EXIT_STATUS[self.summary["status"]]


def resolve_scene(scene: str | Path | Scenario | None) -> Scenario:
    if isinstance(scene, Scenario):
        return scene
    return load_scene(PAPER_SCENE if scene is None else scene)


def compile_runs() -> list:
    """The (scenario, body) pairs `saar-mj compile` runs for a moment, so that every kernel a run of
    the paper scene calls (each scheme, each integrator family, each body, both loops) is cached, and the
    quadrotors' threaded certificate period that large swarms use (``physics.certificate_threads``)."""
    sc = resolve_scene(None)
    closed = sc.with_(physics=replace(sc.physics, loop="closed"))
    threaded = sc.with_(physics=replace(sc.physics, certificate_threads=2))
    return [(sc, "none"), (sc.with_(safety=replace(sc.safety, scheme="joint")), "none"),
            (sc.with_(integration=replace(sc.integration, method="bdf2")), "none"),
            (sc, "pointmass"), (sc, "quadrotor"), (closed, "pointmass"), (closed, "quadrotor"),
            (threaded, "quadrotor")]


def run_scene(scene: str | Path | Scenario | None = None, options: ControllerOptions | None = None,
              body: str = "pointmass", duration: float | None = None, out_dir: str | Path | None = None,
              progress: bool | None = None, compress: bool = False, body_filter: bool | None = None) -> RunResult:
    """Run one scenario; ``progress=None`` shows progress only on a terminal; ``compress`` deflates
    trajectory.npz; ``body_filter`` overrides the scene's ``physics.body_filter`` (the body
    certificate) when given.  With ``out_dir`` the run is recorded there (the folder is checked
    before the run starts)."""
    sc = checked_scene(scene, body, duration, body_filter)
    if out_dir is not None:
        from .record.outputs import check_output_dir, record_run

        check_output_dir(out_dir)
    result = simulate(sc, options or ControllerOptions(), body, progress)
    if out_dir is not None:
        record_run(result, out_dir, compress=compress)
    return result


def checked_scene(scene: str | Path | Scenario | None, body: str, duration: float | None = None,
                  body_filter: bool | None = None) -> Scenario:
    """The scene of a run with ``duration`` and ``body_filter`` applied, or InputError where the run's
    arguments do not fit it."""
    if body not in BODY_TYPES:
        raise InputError(f"--body: must be one of {', '.join(BODY_TYPES)}; got {body!r}")
    sc = resolve_scene(scene)
    if duration is not None:
        if not duration > 0 or not np.isfinite(duration):
            raise InputError(f"--duration: must be a positive number of seconds, got {duration}")
        sc = sc.with_(duration=float(duration))
    if body_filter is not None:
        sc = sc.with_(physics=replace(sc.physics, body_filter=bool(body_filter)))
    if sc.physics.loop == "closed" and body == "none":
        raise InputError(f'{sc.path or "scene"}: physics.loop = "closed" runs the controller on measured bodies; '
                         "choose --body pointmass or quadrotor")
    if body == "pointmass":
        for weak in sc.physics.weak_motor:
            if weak.motor > 3:
                raise InputError(f"{sc.path or 'scene'}: field 'physics.weak_motor': a point mass has actuators "
                                 f"1..3 (forces x, y, z), got motor {weak.motor}")
    check_sample_period(sc, body)
    return sc


def simulate(sc: Scenario, options: ControllerOptions, body: str, progress: bool | None = None) -> RunResult:
    """Run the checked scene ``sc`` (see :func:`checked_scene`) and return the run; writes nothing."""
    wall0 = time.perf_counter()
    dz = design(sc)
    d_s_reference = sc.d_s + sc.margin_for(body)
    system = build_reference(sc, dz, options, d_s_reference)
    helper = prepare_run(system, sc, body, helper=True)  # compiling the bodies' period meanwhile, or None
    output_period = 1.0 / sc.integration.output_rate
    sample_period = output_period if body == "none" else sc.physics.control_period
    decimate = int(round(output_period / sample_period))

    bodies = x_cmd = None
    if sc.physics.loop == "closed":
        from .sim.closed_loop import simulate_closed_loop

        bar = Progress(f"{body} closed loop", sc.duration, enabled=progress)
        ref, bodies, x_cmd = simulate_closed_loop(sc, system, body, progress=bar)
        bar.close()
    else:
        bar = Progress("reference", sc.duration, enabled=progress)
        ref = integrate(system, sc.duration, sample_period, progress=bar)
        bar(ref.t[-1])
        bar.close()
    if body != "none" and bodies is None:
        from .sim.physics import simulate_bodies

        if helper is not None:
            helper.wait()  # its period is cached now, unless it failed: then the first period compiles it

        bar = Progress(body, float(ref.t[-1]), enabled=progress)
        bodies = simulate_bodies(sc, ref, body, progress=bar)
        bar.close()
    wall_s = time.perf_counter() - wall0

    summary, trajectory = _assemble(sc, options, body, dz, ref, bodies, d_s_reference, decimate, wall_s)
    if x_cmd is not None:
        _closed_loop_outputs(summary, trajectory, x_cmd, decimate)
    summary["kernel"] = "numba" if isinstance(system, FastReferenceSystem) else "numpy"
    return RunResult(sc, options, body, dz, ref, bodies, summary, trajectory)


def _assemble(sc: Scenario, options: ControllerOptions, body: str, dz: Design, ref: ReferenceRun, bodies: Any,
              d_s_reference: float, decimate: int, wall_s: float) -> tuple[dict, dict]:
    """summary.json's values and trajectory.npz's arrays (every ``decimate``-th sample) of a run."""
    status, stopped_at, reason, n_kept = _run_end(ref, bodies)
    idx = slice(0, n_kept, decimate)  # a view where nothing is decimated or cut
    e_c = containment_error(ref.x[:n_kept], ref.leaders[:n_kept], dz.W)
    ec_n = ec_norm(e_c)
    t = ref.t[:n_kept]

    traj: dict[str, Any] = {
        "t": t[idx], "x": ref.x[idx], "leaders": ref.leaders[idx], "zeta": ref.zeta[idx], "theta": ref.theta[idx],
        "rhohat": ref.rhohat[idx], "u": ref.u[idx], "ubar": ref.ubar[idx], "e_c": e_c[idx],
        "gammahat": ref.gammahat[idx], "gamma_a": ref.gamma_a[idx], "gamma_ol": ref.gamma_ol[idx],
        "cbf_active": ref.cbf_active[idx], "v": ref.v[idx], "qp_infeasible_samples": ref.infeasible[idx],
        "d_s_reference": d_s_reference, **scenario_arrays(sc),
    }
    summary: dict[str, Any] = {
        "scene": sc.name, "controller": options.controller, "body": body, "duration_s": sc.duration,
        "wall_s": wall_s, "real_time_factor": float(t[-1]) / wall_s if wall_s > 0 else None,
        "ec_norm_final": float(ec_n[-1]), "ec_norm_tail_max": tail_max(ec_n, t),
        "min_pair_distance": min_pair_distance(ref.x[:n_kept]),
        "min_pair_distance_body": None, "contacts_pairs": None, "contacts_floor": None,
        "max_tracking_error": None, "ec_norm_tail_max_body": None, "body_filter": None,
        "body_filter_active_s": None, "body_filter_max_override": None, "body_filter_backup_steps": None,
        "max_accel_error": None, "d_s": sc.d_s, "d_s_reference": d_s_reference, "cbf": options.cbf,
        "observer": options.observer, "compensation": options.compensation, "status": status,
        "stopped_at": stopped_at, "qp_infeasible": int(ref.infeasible[:n_kept].astype(bool).sum()),
        "stop_reason": reason, "simulated_s": float(t[-1]), "tail_start_s": 0.75 * float(t[-1]),
        "qp_solver": sc.integration.qp_solver, "integrator": _integrator_summary(sc, ref),
        "cbf_scheme": sc.safety.scheme, "neighbourhood_radius": sc.safety.radius(d_s_reference)
        if sc.safety.neighbourhood else None,
        "speed_bound_violations": ref.speed_bound_violations, "margin": sc.margin_for(body), "max_theta": float(ref.theta[:n_kept].max()),
        "max_rhohat": float(ref.rhohat[:n_kept].max()), "max_input_norm": float(
            np.linalg.norm(ref.u[:n_kept], axis=-1).max()),
        "scene_path": str(sc.path) if sc.path else None, "saar_mj_version": __version__, "loop": sc.physics.loop,
    }
    if bodies is not None:
        _body_outputs(sc, dz, ref, bodies, n_kept, decimate, summary, traj)
    return summary, traj


def _run_end(ref: ReferenceRun, bodies: Any) -> tuple[str, float | None, str | None, int]:
    """status, stopped_at, stop_reason and the samples kept: the reference's, unless the bodies stopped first."""
    status, stopped_at, reason = ref.status, ref.stopped_at, ref.stop_reason
    n_kept = len(ref.t)
    if bodies is not None and bodies.status != "completed" and (status in ("completed", "inaccurate")
                                                               or len(bodies.body_pos) < n_kept):
        status, stopped_at, reason = bodies.status, None, bodies.stop_reason  # the bodies stopped first
    if bodies is not None:
        n_kept = min(n_kept, len(bodies.body_pos))
        if status not in ("completed", "inaccurate") and stopped_at is None:  # an inaccurate run was not stopped
            stopped_at = float(ref.t[n_kept - 1])
    return status, stopped_at, reason, n_kept


def _integrator_summary(sc: Scenario, ref: ReferenceRun) -> dict[str, Any]:
    """summary["integrator"]: the reference integrator's settings and its counts."""
    integ = sc.integration
    return {"method": integ.method, "rtol": integ.rtol, "atol": integ.atol, "max_step": integ.max_step,
            "step": integ.step, "step_tol": integ.step_tol, "steps": ref.n_steps, "rejected_steps": ref.rejected_steps,
            "steps_at_min": ref.steps_at_min, "rhs_evaluations": ref.n_rhs, "newton_misses": ref.newton_misses,
            "newton_unresolved": ref.newton_unresolved, "qp_switch_steps": ref.qp_switch_steps,
            "qp_switch_worst": ref.qp_switch_worst, "companion": ref.companion, "wall_s": ref.wall_s}


def _body_outputs(sc: Scenario, dz: Design, ref: ReferenceRun, bodies: Any, n_kept: int, decimate: int,
                  summary: dict, traj: dict) -> None:
    """The bodies' arrays and summary values (contacts, tracking, the body certificate) added to a run's."""
    idx = slice(0, n_kept, decimate)
    traj.update(body_pos=bodies.body_pos[idx], body_quat=bodies.body_quat[idx],
                tracking_error=bodies.tracking_error[idx], body_filter_override=bodies.body_filter_override[idx])
    e_c_body = containment_error(bodies.body_pos[:n_kept] - sc.origin, ref.leaders[:n_kept], dz.W)
    for key in ("contacts_pair_steps", "contacts_floor_steps"):
        # Counts are the most over each output sample's window (to the next output sample), so
        # an output rate below the control rate loses no contact.
        traj[key] = np.maximum.reduceat(getattr(bodies, key)[:n_kept], np.arange(0, n_kept, decimate))
    summary.update(
        min_pair_distance_body=float(bodies.min_pair_distance_body), contacts_pairs=int(bodies.contacts_pairs),
        contacts_floor=int(bodies.contacts_floor), max_tracking_error=float(bodies.max_tracking_error),
        max_tilt_deg=float(bodies.max_tilt_deg), saturated_s=float(bodies.saturated_s),
        physics_timestep=sc.physics.timestep, control_period=sc.physics.control_period,
        physics_wall_s=float(bodies.physics_wall_s), contact_check=bodies.contact_check,
        measurement_noise=asdict(sc.physics.noise), weak_motors=[asdict(w) for w in sc.physics.weak_motor],
        wind=asdict(sc.physics.wind) if sc.physics.wind.active else None,
        ec_norm_tail_max_body=tail_max(ec_norm(e_c_body), ref.t[:n_kept]),
        body_filter=bool(bodies.body_filter), body_filter_active_s=float(bodies.body_filter_active_s),
        body_filter_max_override=float(bodies.body_filter_max_override),
        body_filter_backup_steps=int(bodies.body_filter_backup_steps),
        body_filter_distance=float(bodies.body_filter_distance), body_filter_alpha=float(bodies.body_filter_alpha),
        body_filter_lag_s=float(bodies.body_filter_lag), max_accel_error=float(bodies.max_accel_error),
        max_accel_change_lag=None if bodies.max_accel_change_lag is None else float(bodies.max_accel_change_lag),
        body_filter_wall_s=float(bodies.body_filter_wall_s),
        body_filter_projected_s=float(bodies.body_filter_projected_s),
        body_filter_start_outside=bodies.body_filter_start_outside,
        body_filter_prediction_error=bodies.body_filter_prediction_error,
        body_filter_lag_error=bodies.body_filter_lag_error,
        body_filter_condition_held=bodies.body_filter_condition_held)


def _closed_loop_outputs(summary: dict, traj: dict, x_cmd: np.ndarray, decimate: int) -> None:
    """What changes in the closed loop: ``x`` holds the measured states (set by _assemble from
    the controller's record), ``x_cmd`` the positions the trackers followed, ``v`` the commanded
    velocities; the controller takes one implicit step per control period instead of an integrator."""
    n_kept = len(traj["t"]) * decimate
    traj["x_cmd"] = x_cmd[:n_kept:decimate]
    integ = summary["integrator"]
    summary["integrator"] = {key: None for key in integ} | {
        "method": "sampled", "step": summary["control_period"], "steps": integ["steps"],
        "newton_misses": integ["newton_misses"], "wall_s": integ["wall_s"]}
