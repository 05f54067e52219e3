"""Command line: ``saar-mj run | figures | bench | margin | scene generate | sweep``.

Exit status: 0 completed, 1 an engine that fails the shells' self-test, 2 bad input (nothing
written), 3 stopped by a numerical guard or a MuJoCo warning, or inaccurate (the run reached its
end, but its integrator or the neighbourhood scheme's speed bound says its numbers are not to be
trusted), 130 interrupted (3 and 130 with the outputs up to that time).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from contextlib import contextmanager
from pathlib import Path

from .errors import InputError, SaarError
from .bench_cases import DEFAULT_CASES, check_cases
from .scenario import BODY_TYPES, CBF_SCHEMES, FIXED_STEP_METHODS, LOOPS, PAPER_SCENE


def _add_controller_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("controller (each switch is one ablation; all are recorded in summary.json)")
    g.add_argument("--controller", choices=("saar", "standard"), default="saar",
                   help="saar (default) or the paper's standard baseline: fixed-gain observer, no compensation, no CBF")
    g.add_argument("--no-cbf", action="store_true", help="turn the CBF safety filter off")
    g.add_argument("--observer", choices=("resilient", "fixed"), default=None,
                   help="observer layer: resilient (adaptive gain, default for saar) or fixed (gain c0)")
    g.add_argument("--no-compensation", action="store_true", help="turn the adaptive compensational signal off")


def _options(args):
    from .saar.reference import ControllerOptions

    return ControllerOptions.from_flags(args.controller, args.no_cbf, args.observer, args.no_compensation)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text!r}")
    return value


def _add_run_parser(sub) -> None:
    """``saar-mj run``: one scene headless, with its recorders."""
    run = sub.add_parser("run", help="run a scene headless and write summary.json and trajectory.npz",
                         description="Run a scene (default: the paper's) and write DIR/summary.json and "
                                     "DIR/trajectory.npz.")
    run.add_argument("scene", nargs="?", default=str(PAPER_SCENE), help="scene file (TOML); default: scenes/paper.toml")
    run.add_argument("--out", type=Path, default=None, help="output folder (default runs/<scene>-<controller>-<body>)")
    run.add_argument("--body", choices=BODY_TYPES, default="pointmass",
                     help="follower bodies in MuJoCo (default pointmass); none keeps the reference layer alone")
    run.add_argument("--duration", type=_positive_float, default=None, help="simulated seconds (default: the scene's)")
    run.add_argument("--body-filter", choices=("on", "off"), default=None,
                     help="the body certificate: a braking-distance safety filter on the measured body states "
                          "(default: the scene's physics.body_filter, on)")
    run.add_argument("--qp", choices=("exact", "osqp"), default=None,
                     help="CBF QP solver (default: the scene's integration.qp_solver)")
    run.add_argument("--cbf-scheme", choices=CBF_SCHEMES, default=None,
                     help="CBF scheme (default: the scene's controller.cbf_scheme; all-pairs is the paper's "
                          "sequential scheme, joint solves one QP over all followers, beyond the paper)")
    run.add_argument("--loop", choices=LOOPS, default=None,
                     help="reference: the bodies follow the integrated SAAR reference; closed: the SAAR controller "
                          "runs every control period on the measured body states (default: the scene's physics.loop)")
    _add_controller_flags(run)
    rec = run.add_argument_group("recorders")
    rec.add_argument("--rrd", type=Path, default=None, help="write a rerun recording to FILE")
    rec.add_argument("--spawn", action="store_true", help="open a rerun viewer and stream the run to it")
    rec.add_argument("--connect", nargs="?", const="rerun+http://127.0.0.1:9876/proxy", default=None, metavar="ADDR",
                     help="stream to a running rerun viewer (default address rerun+http://127.0.0.1:9876/proxy)")
    rec.add_argument("--video", type=Path, default=None, help="write an MP4 of the MuJoCo scene to FILE")
    rec.add_argument("--fps", type=_positive_float, default=30.0, help="video frame rate (default 30)")
    rec.add_argument("--resolution", default="640x480", help="video WIDTHxHEIGHT (default 640x480)")
    run.add_argument("--layer-floor", type=_positive_float, default=None, metavar="W",
                     help="DEVIATION from the paper for long runs: floor W on the compensator's boundary layer "
                          "exp(-c_i t^2) (default: the scene's controller.layer_floor, 0 in the paper scene)")
    run.add_argument("--compress", action="store_true",
                     help="deflate trajectory.npz (about a sixth smaller, and slower to write than the run)")
    run.add_argument("--quiet", action="store_true", help="no progress display and no summary print")


def _add_figures_parser(sub) -> None:
    """``saar-mj figures``: the paper's figures from runs of the paper scene."""
    fig = sub.add_parser("figures", help="reproduce the paper's figures (and videos) from runs of the paper scene")
    fig.add_argument("--out", type=Path, default=Path("figures"), help="output folder (default ./figures)")
    fig.add_argument("--body", choices=("pointmass", "quadrotor"), default="pointmass")
    fig.add_argument("--no-video", action="store_true", help="skip the MP4 of both runs")
    fig.add_argument("--loop", choices=LOOPS, default=None,
                     help="reference or closed (see run --loop; default: the scene's physics.loop)")


def _bench_cases(text: str) -> list[str]:
    try:
        return check_cases(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _add_bench_parser(sub) -> None:
    """``saar-mj bench``: speed, memory and accuracy per case."""
    bench = sub.add_parser("bench", help="speed, memory and accuracy per case (each in its own process)")
    bench.add_argument("--cases", type=_bench_cases, default=list(DEFAULT_CASES),
                       help=f"comma-separated cases (default {','.join(DEFAULT_CASES)}; also N<k> for k "
                            "generated followers, N<k>@<s> with targets s d_s apart, +nb for the neighbourhood "
                            "filter, +joint for the joint QP, e.g. N100+nb, N30@2.2+joint; +quadrotor for "
                            "quadrotor followers, +off with the body certificate off)")
    bench.add_argument("--duration", type=_positive_float, default=None, help="simulated seconds per case")
    bench.add_argument("--no-convergence", action="store_true", help="skip the reference-layer convergence table")
    bench.add_argument("--no-schemes", action="store_true",
                       help="skip the table of CBF schemes (sequential, neighbourhood, joint) at N = 30 and 100")
    bench.add_argument("--no-whole-process", action="store_true",
                       help="skip the table of whole `saar-mj` processes timed from outside")
    bench.add_argument("--warm-runs", type=int, default=5, metavar="K",
                       help="whole-process runs per command with the install's numba cache (default 5)")
    bench.add_argument("--cold-runs", type=int, default=2, metavar="K",
                       help="whole-process runs per command with an empty numba cache, each compiling "
                            "the kernels (default 2; 0 skips them)")


def _add_compile_parser(sub) -> None:
    """``saar-mj compile``: every kernel a run can use, compiled up front."""
    p = sub.add_parser("compile", help="compile the numba kernels now (once per install; scripts/setup.sh runs it)",
                       description="Compile, or load from numba's cache, every kernel a run can use: the reference "
                                   "layer (Radau with each CBF scheme and the fixed-grid integrators), both body "
                                   "types' tracking laws and SAAR in the loop; each kind of run in a worker "
                                   "process, as many at once as there are cores; then build the runs' entry "
                                   "points ahead of time (extension modules, numba.pycc), a worker per part.")
    p.add_argument("--workers", type=_positive_int, default=None, metavar="K",
                   help="worker processes at once (default: the cores this process may use; 1 compiles in "
                        "this process)")


def _add_margin_parser(sub) -> None:
    """``saar-mj margin``: the reference-level safety margin of a body type."""
    margin = sub.add_parser("margin", help="measure the reference-level safety margin of a body type")
    margin.add_argument("scene", nargs="?", default=str(PAPER_SCENE))
    margin.add_argument("--body", choices=("pointmass", "quadrotor"), required=True)


def _add_scene_parser(sub) -> None:
    from .generate import add_parser

    add_parser(sub)


def _add_sweep_parser(sub) -> None:
    from .sweep import add_parser

    add_parser(sub)


SUB_PARSERS = {"run": _add_run_parser, "figures": _add_figures_parser, "bench": _add_bench_parser,
               "compile": _add_compile_parser, "margin": _add_margin_parser, "scene": _add_scene_parser,
               "sweep": _add_sweep_parser}


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The command line's parser; where ``argv`` starts with a sub-command, only that sub-command's
    parser is built (``scene`` and ``sweep`` import their modules to build theirs)."""
    parser = argparse.ArgumentParser(prog="saar-mj", description=(
        "Safety-aware and attack-resilient (SAAR) containment control of a heterogeneous swarm, "
        "simulated on MuJoCo bodies."))
    sub = parser.add_subparsers(dest="command", required=True)
    named = argv[0] if argv and argv[0] in SUB_PARSERS else None
    for name, add in SUB_PARSERS.items():
        if named in (None, name):
            add(sub)
    return parser


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--resolution: expected WIDTHxHEIGHT such as 640x480, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise InputError(f"--resolution: width and height must be positive, got {text!r}")
    return w, h


def cmd_run(args) -> int:
    with _collector_paused():
        from .runner import run_scene, resolve_scene
        if args.body != "none":
            from .sim import physics  # noqa: F401 - the run imports it after its reference layer

    options = _options(args)
    sc = resolve_scene(args.scene)
    if args.qp:
        from dataclasses import replace

        if args.qp != "exact" and sc.integration.method in FIXED_STEP_METHODS:
            raise InputError(f"--qp {args.qp}: {sc.path or 'the scene'} integrates with integration.method = "
                             f'"{sc.integration.method}", which solves its QPs on the compiled kernel only '
                             f'(--qp exact); the scipy methods (Radau, BDF, LSODA) take either solver')
        sc = sc.with_(integration=replace(sc.integration, qp_solver=args.qp))
    if args.cbf_scheme is not None:
        from dataclasses import replace

        sc = sc.with_(safety=replace(sc.safety, scheme=args.cbf_scheme))
    if args.layer_floor is not None:
        sc = sc.with_(layer_floor=args.layer_floor)
    if args.loop is not None:
        from dataclasses import replace

        sc = sc.with_(physics=replace(sc.physics, loop=args.loop))
    if args.video is not None:
        from .record.video import check_video_options

        check_video_options(args.video, *_resolution(args.resolution), args.fps)
    if args.connect:
        from .record.rerun_rec import viewer_reachable

        if not viewer_reachable(args.connect):
            raise InputError(f"--connect {args.connect}: no rerun viewer listens there (start one with `rerun`)")
    out = args.out or Path("runs") / f"{sc.name}-{options.controller}-{args.body}"
    body_filter = None if args.body_filter is None else args.body_filter == "on"
    result = run_scene(sc, options, body=args.body, duration=args.duration, out_dir=out,
                       progress=False if args.quiet else None, compress=args.compress, body_filter=body_filter)
    s = result.summary
    if args.rrd or args.spawn or args.connect:
        from .record.rerun_rec import record_rerun

        record_rerun(result.trajectory, s, rrd_path=args.rrd, spawn=args.spawn, connect=args.connect)
    if args.video is not None:
        from .record.video import render_video

        from .progress import Progress

        w, h = _resolution(args.resolution)
        bar = Progress("video", s["simulated_s"], enabled=False if args.quiet else None)
        info = render_video(result.scenario, result.trajectory, args.video, body=args.body, fps=args.fps, width=w,
                            height=h, progress=bar)
        bar.close()
        if not args.quiet:
            print(f"wrote {args.video} ({info['frames']} frames, {info['seconds']:.1f} s)")
    if not args.quiet:
        _show_summary(s)
        print(f"wrote {result.out_dir}/summary.json and trajectory.npz")
    if s["stopped_at"] is None and s["status"] != "completed":
        print(f"saar-mj: run {s['status']} (it reached t = {s['simulated_s']:.3f} s): {s['stop_reason']}",
              file=sys.stderr)
    elif s["status"] != "completed":
        print(f"saar-mj: run stopped at t = {s['stopped_at']:.3f} s: {s['stop_reason']}", file=sys.stderr)
    return result.exit_status


def _show_summary(s: dict) -> None:
    """The summary's main values, as `saar-mj run` prints them."""
    keys = ("status", "controller", "body", "ec_norm_final", "ec_norm_tail_max", "min_pair_distance",
            "min_pair_distance_body", "contacts_pairs", "contacts_floor", "max_tracking_error",
            "body_filter", "body_filter_active_s", "body_filter_backup_steps", "qp_infeasible",
            "speed_bound_violations", "wall_s", "real_time_factor")
    counters = ("method", "steps", "rejected_steps", "steps_at_min", "qp_switch_steps", "newton_misses",
                "newton_unresolved", "rhs_evaluations")
    shown = {k: s[k] for k in keys if k in s}
    shown["integrator"] = {k: s["integrator"][k] for k in counters if k in s["integrator"]}
    print(json.dumps(shown, indent=1))


def cmd_figures(args) -> int:
    from .record.figures import make_figures

    paths = make_figures(args.out, body=args.body, video=not args.no_video, loop=args.loop)
    for p in paths:
        print(p)
    return 0


def cmd_bench(args) -> int:
    from .bench import run_bench

    run_bench(None, cases=args.cases, duration=args.duration,
              convergence=not args.no_convergence, whole_process=not args.no_whole_process,
              warm_runs=args.warm_runs, cold_runs=args.cold_runs, schemes=not args.no_schemes)
    return 0


def cmd_compile(args) -> int:
    import time

    from .compiled import cache_location, prune_stale
    from .precompile import compile_all, worker_count
    from .runner import compile_runs

    runs = compile_runs()
    workers = worker_count(runs, args.workers)
    print(f"saar-mj compile: the kernels of {len(runs)} kinds of run and the code built ahead of time, "
          + (f"in {workers} worker processes at once" if workers > 1 else "one after the other")
          + f" (minutes on a small machine the first time, a moment once cached in {cache_location()})",
          file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    try:
        again = compile_all(workers)
    except RuntimeError as err:
        print(f"saar-mj compile: {err}", file=sys.stderr)
        return 1
    stale = prune_stale()
    print(f"saar-mj compile: kernels ready after {time.perf_counter() - t0:.1f} s (cached in {cache_location()}"
          + (f"; {len(again)} kinds compiled again after their worker" if again else "")
          + (f"; {len(stale)} stale cache entries of other sources removed)" if stale else ")"))
    return 0


def cmd_margin(args) -> int:
    from .runner import resolve_scene
    from .sim.margin import measure_margin

    from dataclasses import asdict

    def show(step) -> None:
        print(", ".join(f"{key} = {value:.4g}" if isinstance(value, float) else f"{key} = {value}"
                        for key, value in asdict(step).items()), flush=True)

    result = measure_margin(resolve_scene(args.scene), args.body, progress=show)
    verdict = "converged" if result.converged else "did NOT converge"
    print(f"{args.body}: {verdict}; margin = {result.margin:.3f} m "
          f"(set [physics] margin.{args.body} in the scene to use it)")
    return 0 if result.converged else 3


def _cmd_scene(args) -> int:
    from .generate import cmd_scene

    return cmd_scene(args)


def _cmd_sweep(args) -> int:
    from .sweep import cmd_sweep

    return cmd_sweep(args)


def main(argv: list[str] | None = None) -> int:
    # Ctrl-C must stop a run even when the parent started us with SIGINT ignored (background jobs).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    args = build_parser(sys.argv[1:] if argv is None else argv).parse_args(argv)
    # Offscreen rendering must be chosen before mujoco is first imported; a run without a video
    # renders nothing, so it skips loading an OpenGL back end.
    renders = args.command != "run" or args.video is not None
    os.environ.setdefault("MUJOCO_GL", "osmesa" if renders else "disable")
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    handler = {"run": cmd_run, "figures": cmd_figures, "bench": cmd_bench, "compile": cmd_compile,
               "margin": cmd_margin, "scene": _cmd_scene, "sweep": _cmd_sweep}[args.command]
    try:
        return handler(args)
    except SaarError as err:
        print(f"saar-mj: error: {err}", file=sys.stderr)
        return err.exit_status
    except KeyboardInterrupt:
        print("saar-mj: interrupted", file=sys.stderr)
        return 130
    finally:
        _quick_exit()


@contextmanager
def _collector_paused():
    """Imports without cycle collections, their objects then frozen.

    Importing numba, MuJoCo and the kernel modules creates objects that live as long as the
    process; the collections the interpreter ran among them found nothing to free and took 40 to
    60 ms of a run's start-up (127 collections, load near 4).  Frozen, they are also left out of
    the run's own collections."""
    import gc

    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if enabled:
            gc.enable()


def _quick_exit() -> None:
    """Let the interpreter end without scanning every object for reference cycles.

    numba, scipy and MuJoCo leave hundreds of thousands of long-lived objects; the cycle
    collections the interpreter runs while it tears its modules down took longer than
    loading them (measured: 0.5 to 1 s of a `saar-mj run`).  Freezing them moves them out
    of the collector's reach; they are freed as usual, files are closed and atexit handlers
    (the rerun recording's flush) still run."""
    import gc

    gc.freeze()


if __name__ == "__main__":
    sys.exit(main())
