"""``saar-mj sweep``: the sweep end to end (tasks, a back end, the outputs) and its command line."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ..errors import InputError, SaarError
from .pool import _Interrupted, run_pool
from .ray_cluster import _import_ray, _probe, run_ray
from .report import NOT_REPRODUCIBLE, aggregate, columns, plot, write_csv, write_json
from .spec import SweepSpec, load_spec
from .tasks import build_tasks


EXIT_OK, EXIT_BAD_INPUT, EXIT_FAILED_RUNS, EXIT_INTERRUPTED = 0, 2, 3, 130


class _Reporter:
    """Runs done / total on stderr: one updating line on a terminal, else a line every 5 %."""

    def __init__(self, total: int, enabled: bool = True, stream=None):
        self.stream = stream or sys.stderr
        self.total, self.enabled = total, enabled
        self.tty = self.stream.isatty()
        self.done = self.failed = 0
        self.t0 = time.perf_counter()
        self.every = max(1, total // 20)

    def __call__(self, row: dict) -> None:
        self.done += 1
        self.failed += row["status"] != "completed"
        if not self.enabled or (not self.tty and self.done % self.every and self.done != self.total):
            return
        elapsed = time.perf_counter() - self.t0
        left = elapsed / self.done * (self.total - self.done)
        text = (f"sweep: {self.done}/{self.total} runs done ({self.failed} not completed), "
                f"{elapsed:.0f} s elapsed, ~{left:.0f} s left")
        self.stream.write(f"\r{text}\033[K" if self.tty else text + "\n")
        if self.tty and self.done == self.total:
            self.stream.write("\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty and self.done != self.total:
            self.stream.write("\n")


@dataclass
class SweepResult:
    spec: SweepSpec
    rows: list[dict]
    aggregate: dict
    out_dir: Path
    interrupted: bool = False

    @property
    def exit_status(self) -> int:
        if self.interrupted:
            return EXIT_INTERRUPTED
        return EXIT_OK if all(r["status"] == "completed" for r in self.rows) else EXIT_FAILED_RUNS


def provenance() -> dict[str, Any]:
    """Package version, start time and (in a git checkout) the commit and whether tracked files
    differ from it: the code that the workers of this sweep imported."""
    import subprocess
    from datetime import datetime, timezone

    from .. import __version__

    info: dict[str, Any] = {"saar_mj_version": __version__,
                            "started": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10)
        if head.returncode == 0:
            info["git_commit"] = head.stdout.strip()
            dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=10)
            info["git_dirty"] = bool(dirty.stdout.strip()) if dirty.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def default_out_dir(spec: SweepSpec) -> Path:
    tag = spec.controller
    if spec.controller == "saar":
        tag += "-nocbf" if spec.no_cbf else ""
        tag += "-fixedobs" if spec.observer == "fixed" else ""
        tag += "-nocomp" if spec.no_compensation else ""
    tag += "-nobodyfilter" if spec.body_filter is False else ""
    return Path("runs") / f"sweep-{spec.name}-{tag}-{spec.body}"


def run_sweep(spec: SweepSpec, out_dir: str | Path | None = None, workers: int | None = None,
              ray: bool = False, ray_address: str | None = None, progress: bool = True) -> SweepResult:
    """Run a sweep and write runs.csv, sweep.json and sweep.png into ``out_dir``."""
    from ..record.outputs import check_output_dir

    out_dir = check_output_dir(Path(out_dir) if out_dir is not None else default_out_dir(spec))
    if workers is not None and workers < 1:
        raise InputError(f"--workers: must be at least 1, got {workers}")
    if ray:
        _import_ray()
        if ray_address is not None:
            _probe(ray_address)
    tasks = build_tasks(spec)
    out_dir.mkdir(parents=True, exist_ok=True)
    d_s = tasks[0].scenario.d_s
    d_s_reference = d_s + tasks[0].scenario.margin_for(spec.body)

    reporter = _Reporter(len(tasks), enabled=progress)
    csv_path = out_dir / "runs.csv"
    done_rows: list[dict] = []
    last_write = time.perf_counter()

    def on_row(row: dict) -> None:
        nonlocal last_write
        done_rows.append(row)
        reporter(row)
        if time.perf_counter() - last_write > 30:  # checkpoint long sweeps
            write_csv(csv_path, done_rows)
            last_write = time.perf_counter()

    origin = provenance()
    t0 = time.perf_counter()
    interrupted = False
    pool_workers = workers or os.cpu_count() or 1
    backend = {"kind": "ray", "address": ray_address} if ray else {"kind": "process-pool", "workers": pool_workers}
    try:
        if ray:
            rows = run_ray(tasks, ray_address, workers, on_row)
        else:
            rows = run_pool(tasks, pool_workers, on_row)
    except _Interrupted as exc:
        rows, interrupted = exc.rows, True
    finally:
        reporter.close()
    wall_s = time.perf_counter() - t0

    agg = aggregate(rows, d_s, spec.runs, spec.ec_tail_bound)
    write_csv(csv_path, rows)
    write_json(out_dir / "sweep.json", {
        "spec": spec.to_json(), "backend": backend, "provenance": origin, "interrupted": interrupted, "wall_s": wall_s,
        "d_s_reference": d_s_reference, "aggregate": agg, "runs_csv": "runs.csv",
        "columns": columns(rows), "not_reproducible_columns": list(NOT_REPRODUCIBLE)})
    options = spec.options()
    title = (f"sweep {spec.name}: {len(rows)} runs, {options.controller}"
             f"{' no CBF' if spec.no_cbf else ''}, body {spec.body}")
    plot(out_dir / "sweep.png", rows, d_s, d_s_reference if options.cbf and spec.body != "none" else None, title)
    return SweepResult(spec, rows, agg, out_dir, interrupted)


def _int_arg(minimum: int, rule: str) -> Callable[[str], int]:
    """An argparse type: an integer of at least ``minimum`` (``rule`` says so in the message)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{rule}, got {text!r}")
        return value

    return parse


_positive_int = _int_arg(1, "must be at least 1")
_nonneg_int = _int_arg(0, "must be non-negative")


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return value


_RAY_LOCAL = "local"


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``sweep`` subcommand to ``subparsers`` (from ``ArgumentParser.add_subparsers``)."""
    p = subparsers.add_parser(
        "sweep", help="Monte Carlo sweep of perturbed scenes (local process pool or Ray)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Run a Monte Carlo sweep described by SPEC (TOML: [sweep] scene, runs, seed, body, duration;\n"
            "[controller] the run flags; [perturb] x0_jitter (m), attack_amp_scale, attack_rate_scale,\n"
            "attack_rate_offset, q, alpha, c, delta as [low, high]; see scenes/sweep_paper.toml).\n"
            "Writes DIR/runs.csv (one row per run: index, seed, perturbation, kappa = max attack rate,\n"
            "summary fields), DIR/sweep.json (spec and aggregate) and DIR/sweep.png, and prints the\n"
            "aggregate.  Every run has its own seed from the sweep seed (numpy SeedSequence), so rows\n"
            "do not depend on --workers or on the back end."),
        epilog=("exit status: 0 every run completed; 2 bad SPEC or option; 3 some run non-finite, inaccurate\n"
                "or failed "
                "(rows written); 130 interrupted (rows done so far written)."))
    p.add_argument("spec", type=Path, help="sweep spec file (TOML), e.g. scenes/sweep_paper.toml")
    p.add_argument("--runs", type=_positive_int, default=None, help="number of runs (default: the SPEC's sweep.runs)")
    p.add_argument("--seed", type=_nonneg_int, default=None, help="sweep seed (default: the SPEC's sweep.seed)")
    p.add_argument("--duration", type=_positive_float, default=None,
                   help="simulated seconds per run (default: the SPEC's, else the scene's)")
    p.add_argument("--no-cbf", action="store_true", help="turn the CBF safety filter off (overrides the SPEC)")
    p.add_argument("--body-filter", choices=("on", "off"), default=None,
                   help="the body certificate on the bodies (overrides the SPEC's sweep.body_filter and the scene's)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default runs/sweep-<name>-<controller>-<body>)")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="local worker processes (default: os.cpu_count()); with --ray and no ADDRESS, the CPUs "
                        "of the local Ray instance")
    p.add_argument("--ray", nargs="?", const=_RAY_LOCAL, default=None, metavar="ADDRESS",
                   help="run on Ray (pip install 'saar-mj[ray]'): without ADDRESS a new local Ray instance "
                        "for the sweep (--workers CPUs), else the cluster at ADDRESS (HOST:PORT of a head node "
                        "started with `ray start --head`, or 'auto' for the one running here); its nodes need "
                        "saar-mj installed")
    p.add_argument("--quiet", action="store_true", help="no progress display and no aggregate print")
    return p


def cmd_sweep(args) -> int:
    """``saar-mj sweep``: returns the exit status (SaarError propagates to the CLI's handler)."""
    spec = load_spec(args.spec)
    changes: dict[str, Any] = {}
    if args.runs is not None:
        changes["runs"] = args.runs
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.duration is not None:
        changes["duration"] = args.duration
    if args.no_cbf:
        if spec.controller == "standard":
            raise InputError("--no-cbf: the SPEC's standard controller has no CBF")
        changes["no_cbf"] = True
    if args.body_filter is not None:
        changes["body_filter"] = args.body_filter == "on"
    spec = spec.with_(**changes)
    address = None if args.ray in (None, _RAY_LOCAL) else args.ray
    result = run_sweep(spec, out_dir=args.out, workers=args.workers, ray=args.ray is not None,
                       ray_address=address, progress=not args.quiet)
    if not args.quiet:
        print(json.dumps(result.aggregate, indent=1))
        print(f"wrote {result.out_dir}/runs.csv, sweep.json and sweep.png")
    if result.interrupted:
        print(f"saar-mj sweep: interrupted after {len(result.rows)} of {spec.runs} runs", file=sys.stderr)
    elif result.exit_status:
        bad = [r["run"] for r in result.rows if r["status"] != "completed"]
        print(f"saar-mj sweep: {len(bad)} run(s) did not complete: {bad[:20]} (see the status and error columns "
              f"of runs.csv)", file=sys.stderr)
    return result.exit_status


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry ``python -m saar_mj.sweep SPEC ...`` (the same as ``saar-mj sweep``)."""
    parser = argparse.ArgumentParser(prog="saar-mj")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["sweep", *(sys.argv[1:] if argv is None else argv)])
    try:
        return cmd_sweep(args)
    except SaarError as err:
        print(f"saar-mj: error: {err}", file=sys.stderr)
        return err.exit_status
