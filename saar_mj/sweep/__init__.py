"""Monte Carlo sweeps: ``saar-mj sweep SPEC``.

The package holds the SPEC (``spec``), the runs (``tasks``), the back ends (``pool``,
``ray_cluster``), the outputs (``report``) and the command (``command``).

A sweep SPEC (TOML) names a base scene, a number of runs, a seed, the follower body, the
controller flags and ranges of perturbations.  Every run draws its own perturbation of the base
scene from its own seed, runs it (a local process pool, or Ray with ``--ray``) and becomes one row
of ``DIR/runs.csv``; ``DIR/sweep.json`` holds the resolved spec and the aggregate, and
``DIR/sweep.png`` plots the containment-error tail bound and the minimum pair distance against
the attack growth rate kappa.

SPEC layout (every key but ``sweep.runs`` is optional; unknown keys are rejected)::

    [sweep]
    name = "paper"            # default: the file's stem
    scene = "paper.toml"      # base scene, relative to the SPEC's folder; default scenes/paper.toml
    runs = 200
    seed = 2024               # default 0
    body = "pointmass"        # none | pointmass | quadrotor
    body_filter = true        # the body certificate ([physics] body_filter); default: the scene's
    duration = 20.0           # s; default: the scene's
    ec_tail_bound = 1.0       # optional: runs whose ec_norm_tail_max exceeds it are counted

    [controller]              # the flags of ``saar-mj run``
    controller = "saar"       # saar | standard
    no_cbf = false
    observer = "resilient"    # resilient | fixed (default: the controller's)
    no_compensation = false

    [perturb]                 # a range is [low, high] (uniform) or one number (fixed)
    x0_jitter = 0.2           # m: each follower's x0 moves uniformly inside a ball of this radius
    attack_amp_scale = [0.5, 1.5]     # multiplies every attack amplitude (both layers)
    attack_rate_scale = [0.8, 1.2]    # multiplies every exponential attack rate
    attack_rate_offset = [0.0, 0.05]  # 1/s, added to every exponential attack rate (after the scale)
    q = [5.0, 20.0]           # observer adaptation gain, every follower
    alpha = [0.5, 2.0]        # compensator adaptation gain, every follower
    c = [0.005, 0.02]         # boundary-layer decay, every follower
    delta = [3.0, 8.0]        # CBF class-K gain delta_ij, every pair

A gain range sets the one value that every follower (every pair for ``delta``) gets in that run.
A perturbation without a range keeps the scene's value.  The attack scale and offset apply to
every follower and component (a rate scale and offset only to attacks of the exponential kind).
Per run, ``kappa`` is the largest exponential rate over all non-zero attack components after the
perturbation: the attacks then satisfy ||gamma(t)|| <= c e^(kappa t) (Assumption 4).

Seeds: run i draws from ``seed_i``, an integer taken from child i of
``numpy.random.SeedSequence(seed).spawn(runs)``, so that the sweep is reproducible, a row does
not depend on the number of workers or the order in which runs finish, and run i is the same run
whatever ``runs`` is.  Each perturbation has its own stream spawned from ``seed_i``, so adding a
range for one quantity leaves the draws of the others unchanged.  Initial positions closer than
d_s are redrawn (from the same stream, so deterministically).

Outputs: ``runs.csv`` (one row per run, sorted by run index: ``run``, ``seed``, ``kappa``, the
drawn values, ``x0_shift_max``/``x0_min_separation``/``x0_redraws`` and the per-follower offsets
``dx0_<follower>_<axis>``, then the run's summary fields, ``speed_bound_violations``, the
integrator's counters ``steps``, ``rejected_steps``, ``steps_at_min``, ``qp_switch_steps``,
``newton_misses`` and ``newton_unresolved``, the companion run's ``companion_status``,
``companion_ec_norm_tail_max`` and ``companion_min_pair_distance`` (empty where none ran), ``stopped_at``, ``max_theta``, ``max_rhohat``, ``max_input_norm`` and
``error``; ``status`` is ``error`` when the run raised); ``sweep.json`` (``spec``, ``backend``,
``aggregate``); ``sweep.png``.  Files are written to a temporary name and renamed, and
``runs.csv`` is checkpointed every 30 s during a long sweep.  The aggregate counts runs by status
(``inaccurate`` among them), runs with follower-follower contacts (``runs_with_contacts``) and
floor contacts, runs below d_s (reference and bodies), runs with a relaxed QP, runs with each
integrator counter above zero, the rejected steps of all runs, the runs checked by a companion
run (``runs_with_companion``) and those it flagged (``runs_flagged_by_companion``: it runs only
after a run that completed, so a checked run that says ``inaccurate`` parted from it).  ``ec_norm_tail_max`` holds the
max and percentiles (values of actual runs) of the tail bound over every run, a run that did not
complete entering as unbounded (+inf, written null: a percentile is null once that share of the
runs did not complete); ``ec_norm_tail_max_completed`` the same over completed runs alone.  The
minimum of the minimum distances is over every run (up to its stop); with ``ec_tail_bound`` the
aggregate counts the runs not shown to be under it (``runs_over_ec_tail_bound``: every run that did
not complete, and completed runs above it) and the completed runs above it.  ``wall_s`` is the only
column that differs between two identical sweeps.

Exit status: 0 every run completed; 2 bad SPEC or option (nothing run); 3 some run stopped by a
numerical guard, inaccurate or failed (its row says why; all outputs written); 130 interrupted
(the rows done so far are written).  Contacts do not change the exit status: they are a result.
"""

from .spec import PERTURBATIONS, GAINS, Range, SweepSpec, base_scene_dict, load_spec, parse_spec
from .tasks import RunTask, build_tasks, error_row, execute, perturb_scene, run_seeds
from .pool import run_pool
from .ray_cluster import run_ray
from .report import NOT_REPRODUCIBLE, aggregate, columns, plot, write_csv, write_json
from .command import SweepResult, add_parser, cmd_sweep, main, run_sweep

__all__ = ["PERTURBATIONS", "GAINS", "Range", "SweepSpec", "base_scene_dict", "load_spec", "parse_spec",
           "RunTask", "build_tasks", "error_row", "execute", "perturb_scene", "run_seeds", "run_pool",
           "run_ray", "NOT_REPRODUCIBLE", "aggregate", "columns", "plot", "write_csv", "write_json",
           "SweepResult", "add_parser", "cmd_sweep", "main", "run_sweep"]
