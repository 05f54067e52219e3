"""The paper's figures (Section V), reproduced from runs of the paper scene.

* Fig. 1 ``fig1_topology``: the communication digraph, followers 1..N, leaders N+1..N+M, an
  arrow j -> i for every a_ij > 0 and r -> i for every g_ir > 0.
* Fig. 2 ``fig2a_t0``, ``fig2b_standard_t15.08``, ``fig2c_saar_t15.08`` (MuJoCo snapshots, PNG),
  ``fig2_snapshots`` (the three side by side) and ``fig2_snapshots_3d`` (matplotlib 3D).
* Fig. 3 ``fig3_containment_errors``: the N*n components of e_c under standard (a) and SAAR (b).
* Fig. 4 ``fig4_pair_distances``: d_ij, i < j, under SAAR control, with the d_s line.
* ``video_standard.mp4``, ``video_saar.mp4``: both runs.

Plots are PNG and PDF.  The plotting functions take trajectories (trajectory.npz's keys) and
write files; :func:`make_figures` runs the scene and calls them.  matplotlib is an optional
dependency (``pip install 'saar-mj[figures]'``); figures are drawn on Agg canvases, without
pyplot, so no display and no global figure state are involved.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import numpy as np

from ..errors import InputError
from ..scenario import PAPER_SCENE

SNAPSHOT_TIMES = (0.0, 15.08)  # s, the paper's Fig. 2
MAX_POINTS = 4000  # per plotted curve (a stride keeps PDFs small; the data are those of the run)
PLOT_FORMATS = ("png", "pdf")
COMPONENTS = ("x", "y", "z")

MessageFn = Callable[[str], None]


class Plot(NamedTuple):
    """Files written and the artists drawn (so tests can check the curves against the data)."""

    paths: list[Path]
    lines: dict[str, Any]  # label -> matplotlib Line2D (or a list of them)
    extra: dict[str, Any]


def _mpl():
    """matplotlib's pieces, or InputError when it is not installed."""
    try:
        import matplotlib
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise InputError("figures need matplotlib: pip install 'saar-mj[figures]'") from None
    return matplotlib, Figure, FigureCanvasAgg


def _colors(n: int) -> np.ndarray:
    from .stage import follower_color

    return np.array([follower_color(i) for i in range(n)])


def _stride(n: int) -> int:
    return max(1, math.ceil(n / MAX_POINTS))


def publish(tmp: str | Path, path: str | Path) -> None:
    """Move a finished temporary file onto ``path`` with ordinary permissions (mkstemp makes 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def _save(fig: Any, stem: Path, formats: Sequence[str] = PLOT_FORMATS, dpi: int = 200) -> list[Path]:
    """Save ``fig`` as stem.png/stem.pdf, each written under a temporary name and renamed."""
    _, _, FigureCanvasAgg = _mpl()
    FigureCanvasAgg(fig)
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = []
    for fmt in formats:
        path = stem.with_name(f"{stem.name}.{fmt}")
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".{fmt}", dir=path.parent)
        os.close(fd)
        try:
            fig.savefig(tmp, format=fmt, dpi=dpi, bbox_inches="tight",
                        metadata={"Software": "saar-mj"} if fmt == "png" else {"Creator": "saar-mj"})
            publish(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        paths.append(path)
    return paths


def _attack_line(ax: Any, attack_start: float | None) -> None:
    if attack_start is not None and math.isfinite(attack_start):
        ax.axvline(attack_start, color="0.5", lw=0.8, ls=":", zorder=0)


# --------------------------------------------------------------------------------------------
# Fig. 1: topology


def topology_layout(adjacency: np.ndarray, pinning: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (followers [N, 2], leaders [M, 2]): followers on a unit circle (follower 1 at
    the top, counter-clockwise), each leader outside the followers it pins (circular mean of
    their angles), unpinned leaders spread over the remaining gap."""
    N, M = pinning.shape
    ang_f = math.pi / 2 + 2 * math.pi * np.arange(N) / N
    followers = np.stack([np.cos(ang_f), np.sin(ang_f)], axis=1)
    ang_l = np.full(M, np.nan)
    for r in range(M):
        pinned = np.flatnonzero(pinning[:, r] > 0)
        if len(pinned):
            s, c = np.sin(ang_f[pinned]).sum(), np.cos(ang_f[pinned]).sum()
            ang_l[r] = math.atan2(s, c) if abs(s) + abs(c) > 1e-9 else ang_f[pinned[0]]
    free = np.flatnonzero(np.isnan(ang_l))
    for k, r in enumerate(free):
        ang_l[r] = math.pi / 2 + math.pi / N + 2 * math.pi * (k + 0.5) / max(len(free), 1)
    # leaders sharing an angle are fanned out
    order = np.argsort(ang_l, kind="stable")
    for a, b in zip(order[:-1], order[1:]):
        if abs(ang_l[b] - ang_l[a]) < 0.25:
            ang_l[b] = ang_l[a] + 0.25
    radius = 2.0
    leaders = radius * np.stack([np.cos(ang_l), np.sin(ang_l)], axis=1)
    return followers, leaders


def plot_topology(adjacency: np.ndarray, pinning: np.ndarray, stem: str | Path, *,
                  formats: Sequence[str] = PLOT_FORMATS) -> Plot:
    """Fig. 1: the digraph; ``extra["edges"]`` lists (source, target, kind) with the paper's
    agent numbers (followers 1..N, leaders N+1..N+M; kind "a" for a_ij, "g" for g_ir)."""
    _, Figure, _ = _mpl()
    from matplotlib.patches import Circle, FancyArrowPatch

    adjacency, pinning = np.asarray(adjacency, float), np.asarray(pinning, float)
    N, M = pinning.shape
    pf, pl = topology_layout(adjacency, pinning)
    colors = _colors(N)
    fig = Figure(figsize=(4.2, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    ax.set_aspect("equal")
    ax.axis("off")
    node_r = 0.22
    edges: list[tuple[int, int, str]] = []
    arrows = []

    def arrow(p, q, color, style, rad):
        u = (q - p) / np.linalg.norm(q - p)
        a = FancyArrowPatch(p + 1.05 * node_r * u, q - 1.05 * node_r * u, arrowstyle="-|>", mutation_scale=13,
                            lw=1.3, color=color, ls=style, shrinkA=0, shrinkB=0,
                            connectionstyle=f"arc3,rad={rad}", zorder=1)
        ax.add_patch(a)
        arrows.append(a)

    for i in range(N):
        for j in range(N):
            if i != j and adjacency[i, j] > 0:  # follower i receives from j: arrow j -> i
                both = adjacency[j, i] > 0
                arrow(pf[j], pf[i], "0.15", "-", 0.18 if both else 0.0)
                edges.append((j + 1, i + 1, "a"))
    for i in range(N):
        for r in range(M):
            if pinning[i, r] > 0:
                arrow(pl[r], pf[i], "0.45", "--", 0.0)
                edges.append((N + r + 1, i + 1, "g"))
    for i in range(N):
        ax.add_patch(Circle(pf[i], node_r, facecolor=colors[i], edgecolor="k", lw=1.0, zorder=2))
        ax.text(*pf[i], str(i + 1), ha="center", va="center", color="white", fontsize=11, weight="bold", zorder=3)
    for r in range(M):
        ax.add_patch(Circle(pl[r], node_r, facecolor="0.2", edgecolor="k", lw=1.0, zorder=2))
        ax.text(*pl[r], str(N + r + 1), ha="center", va="center", color="white", fontsize=11, weight="bold",
                zorder=3)
    lim = np.abs(np.concatenate([pf, pl])).max() + 0.5
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim - 0.35, lim)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color="0.15", lw=1.3, label=r"$a_{ij}$: follower $j \to i$"),
               Line2D([], [], color="0.45", lw=1.3, ls="--", label=r"$g_{ir}$: leader $r \to i$")]
    ax.legend(handles=handles, loc="lower center", ncol=2, frameon=False, fontsize=8, bbox_to_anchor=(0.5, -0.04))
    ax.set_title(f"Communication topology (followers 1-{N}, leaders {N + 1}-{N + M})", fontsize=9)
    paths = _save(fig, Path(stem), formats)
    return Plot(paths, {}, {"edges": edges, "arrows": arrows, "follower_xy": pf, "leader_xy": pl})


# --------------------------------------------------------------------------------------------
# Fig. 3: containment errors


def plot_containment_errors(runs: Mapping[str, Mapping[str, Any]], stem: str | Path, *,
                            attack_start: float | None = None, formats: Sequence[str] = PLOT_FORMATS) -> Plot:
    """Fig. 3: every component e_c[:, i, k] against t, one panel per run.

    ``runs`` maps a panel title (e.g. "standard", "SAAR") to a trajectory with ``t`` and ``e_c``.
    ``lines[f"{title}/e_{i+1}{xyz}"]`` is the Line2D of follower i's component k.
    """
    _, Figure, _ = _mpl()
    n_panels = len(runs)
    fig = Figure(figsize=(6.4, 2.6 * n_panels))
    lines: dict[str, Any] = {}
    styles = ("-", "--", ":", "-.")
    for p, (title, traj) in enumerate(runs.items()):
        ax = fig.add_subplot(n_panels, 1, p + 1)
        t = np.asarray(traj["t"], float)
        e = np.asarray(traj["e_c"], float)
        s = _stride(len(t))
        N, n = e.shape[1], e.shape[2]
        colors = _colors(N)
        for i in range(N):
            for k in range(n):
                label = f"e_{i + 1}{COMPONENTS[k] if k < 3 else k + 1}"
                (ln,) = ax.plot(t[::s], e[::s, i, k], color=colors[i], ls=styles[k % len(styles)], lw=1.0,
                                label=f"$e_{{c,{i + 1}}}^{{{COMPONENTS[k] if k < 3 else k + 1}}}$")
                lines[f"{title}/{label}"] = ln
        _attack_line(ax, attack_start)
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_xlim(t[0], t[-1])
        ax.set_ylabel(r"$e_c$ [m]")
        ax.set_title(f"({chr(97 + p)}) {title}", fontsize=9, loc="left")
        ax.grid(alpha=0.3)
        if p == n_panels - 1:
            ax.set_xlabel("t [s]")
        if p == n_panels - 1:
            ax.legend(ncol=N, fontsize=6, loc="upper right", frameon=True, framealpha=0.85)
    fig.tight_layout()
    return Plot(_save(fig, Path(stem), formats), lines, {})


# --------------------------------------------------------------------------------------------
# Fig. 4: pairwise distances


def plot_pair_distances(traj: Mapping[str, Any], stem: str | Path, *, d_s: float | None = None,
                        attack_start: float | None = None, title: str = "SAAR",
                        formats: Sequence[str] = PLOT_FORMATS) -> Plot:
    """Fig. 4: d_ij(t) = ||x_i - x_j||, i < j, of the reference states, and the d_s line.

    With ``body_pos`` in ``traj`` the bodies' centre distances are drawn thin and dotted in the
    same colours.  ``lines["d12"]`` etc. are the reference curves, ``lines["body/d12"]`` the
    bodies', ``lines["d_s"]`` the safety distance.
    """
    _, Figure, _ = _mpl()
    from ..metrics import pair_distances, pair_indices

    t = np.asarray(traj["t"], float)
    x = np.asarray(traj["x"], float)
    d_s = float(np.asarray(traj["d_s"] if d_s is None else d_s))
    d = pair_distances(x)
    ii, jj = pair_indices(x.shape[1])
    s = _stride(len(t))
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    fig = Figure(figsize=(6.4, 3.2))
    ax = fig.add_subplot(1, 1, 1)
    lines: dict[str, Any] = {}
    has_body = "body_pos" in traj
    if has_body:
        db = pair_distances(np.asarray(traj["body_pos"], float))
    for p, (i, j) in enumerate(zip(ii, jj)):
        name = f"d{i + 1}{j + 1}" if x.shape[1] < 10 else f"d{i + 1}_{j + 1}"
        (ln,) = ax.plot(t[::s], d[::s, p], color=cmap(p % 10), lw=1.1, label=f"$d_{{{i + 1}{j + 1}}}$")
        lines[name] = ln
        if has_body:
            (lb,) = ax.plot(t[::s], db[::s, p], color=cmap(p % 10), lw=0.6, ls=":")
            lines[f"body/{name}"] = lb
    lines["d_s"] = ax.axhline(d_s, color="k", ls="--", lw=1.0, label=f"$d_s$ = {d_s:g} m")
    _attack_line(ax, attack_start)
    ax.set_xlim(t[0], t[-1])
    ax.set_ylim(0.0, None)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance [m]")
    ax.set_title(f"Pairwise distances ({title}); minimum {d.min():.3f} m"
                 + (f", bodies (dotted) {db.min():.3f} m" if has_body else ""), fontsize=9)
    ax.legend(ncol=4, fontsize=7, frameon=False, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return Plot(_save(fig, Path(stem), formats), lines, {"min_distance": float(d.min())})


# --------------------------------------------------------------------------------------------
# Fig. 2: snapshots


def _world(traj: Mapping[str, Any], k: int, use_bodies: bool) -> tuple[np.ndarray, np.ndarray]:
    origin = np.asarray(traj["origin"], float).reshape(3)
    leaders = origin + np.asarray(traj["leaders"], float)[k, :, :3]
    if use_bodies and "body_pos" in traj:
        return np.asarray(traj["body_pos"], float)[k], leaders
    return origin + np.asarray(traj["x"], float)[k, :, :3], leaders


def _nearest(traj: Mapping[str, Any], t: float) -> int:
    return int(np.argmin(np.abs(np.asarray(traj["t"], float) - t)))


def plot_snapshots_3d(panels: Sequence[tuple[str, Mapping[str, Any], float]], stem: str | Path, *,
                      use_bodies: bool = True, trail_s: float = 2.0, formats: Sequence[str] = PLOT_FORMATS) -> Plot:
    """Fig. 2 drawn with matplotlib 3D: per panel (title, trajectory, time) the leaders and their
    hull's edges, the followers (world frame, m) with the last ``trail_s`` s of their paths.
    ``lines[f"{p}/follower{i+1}"]`` holds follower i's marker in panel p (0-based)."""
    _, Figure, _ = _mpl()
    from .hull import hull_edges

    fig = Figure(figsize=(4.0 * len(panels), 4.0))
    lines: dict[str, Any] = {}
    for p, (title, traj, t) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), p + 1, projection="3d")
        k = _nearest(traj, t)
        fol, lead = _world(traj, k, use_bodies)
        tt = np.asarray(traj["t"], float)
        k0 = int(np.searchsorted(tt, tt[k] - trail_s))
        colors = _colors(len(fol))
        for a, b in hull_edges(lead):
            ax.plot(*np.stack([lead[a], lead[b]]).T, color="0.35", lw=1.0)
        ax.scatter(*lead.T, color="0.15", s=30, depthshade=False)
        for r, q in enumerate(lead):
            ax.text(*q, f" {len(fol) + r + 1}", fontsize=7)
        for i, q in enumerate(fol):
            if k > k0:
                step = max(1, (k - k0) // 100)
                path = np.stack([_world(traj, kk, use_bodies)[0][i] for kk in range(k0, k + 1, step)])
                ax.plot(*path.T, color=colors[i], lw=0.8, alpha=0.7)
            (ln,) = ax.plot([q[0]], [q[1]], [q[2]], "o", color=colors[i], ms=6)
            lines[f"{p}/follower{i + 1}"] = ln
            ax.text(*q, f" {i + 1}", fontsize=7, color=colors[i])
        pts = np.concatenate([fol, lead])
        c = pts.mean(axis=0)
        half = max(0.8, float(np.abs(pts - c).max()) * 1.1)
        ax.set_xlim(c[0] - half, c[0] + half)
        ax.set_ylim(c[1] - half, c[1] + half)
        ax.set_zlim(c[2] - half, c[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.set_xlabel("x [m]", fontsize=7)
        ax.set_ylabel("y [m]", fontsize=7)
        ax.set_zlabel("z [m]", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_title(f"({chr(97 + p)}) {title}, t = {tt[k]:.2f} s", fontsize=9)
    fig.tight_layout()
    return Plot(_save(fig, Path(stem), formats), lines, {})


def compose_images(images: Sequence[np.ndarray], titles: Sequence[str], stem: str | Path, *,
                   formats: Sequence[str] = PLOT_FORMATS) -> Plot:
    """Rendered snapshots side by side, captioned (a), (b), (c), ..."""
    _, Figure, _ = _mpl()
    h, w = images[0].shape[:2]
    fig = Figure(figsize=(3.4 * len(images), 3.4 * h / w + 0.4))
    for p, (img, title) in enumerate(zip(images, titles)):
        ax = fig.add_subplot(1, len(images), p + 1)
        ax.imshow(img)
        ax.set_axis_off()
        ax.set_title(f"({chr(97 + p)}) {title}", fontsize=9)
    fig.tight_layout()
    return Plot(_save(fig, Path(stem), formats, dpi=150), {}, {})


# --------------------------------------------------------------------------------------------
# All figures from given runs, and from fresh runs


def _reporter(progress: bool | MessageFn | None) -> MessageFn:
    if callable(progress):
        return progress
    if progress:
        return lambda msg: print(f"figures: {msg}", file=sys.stderr, flush=True)
    return lambda msg: None


def write_figures(out_dir: str | Path, sc: Any, runs: Mapping[str, Mapping[str, Any]], *, body: str,
                  video: bool = True, progress: bool | MessageFn | None = True,
                  snapshot_size: tuple[int, int] = (640, 480),
                  video_fps: float = 30.0, video_size: tuple[int, int] = (640, 480),
                  snapshot_times: tuple[float, float] = SNAPSHOT_TIMES) -> list[Path]:
    """Write every figure from the trajectories ``runs["standard"]`` and ``runs["saar"]``.

    Snapshots are taken at ``snapshot_times`` (the paper's 0 and 15.08 s), clipped to the runs'
    end.  Returns the paths written.
    """
    _mpl()
    say = _reporter(progress)
    from .video import render_snapshot, render_video

    missing = {"standard", "saar"} - set(runs)
    if missing:
        raise InputError(f"figures: missing runs: {', '.join(sorted(missing))}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    std, saar = runs["standard"], runs["saar"]
    attack_start = float(np.asarray(saar.get("attack_start", getattr(sc.attacks, "start", np.nan))))
    paths: list[Path] = []

    say("Fig. 1 communication topology")
    paths += plot_topology(saar.get("adjacency", sc.adjacency), saar.get("pinning", sc.pinning),
                           out / "fig1_topology").paths

    t0, t1 = snapshot_times
    t_end = min(float(np.asarray(std["t"])[-1]), float(np.asarray(saar["t"])[-1]))
    t1 = min(t1, t_end)
    tag = f"{t1:.2f}".rstrip("0").rstrip(".")
    panels = [("initial", saar, t0), ("standard", std, t1), ("SAAR", saar, t1)]
    names = ["fig2a_t0", f"fig2b_standard_t{tag}", f"fig2c_saar_t{tag}"]
    images = []
    for (title, traj, t), name in zip(panels, names):
        say(f"Fig. 2 snapshot {name} (MuJoCo, t = {t:g} s)")
        w, h = snapshot_size
        snap = render_snapshot(sc, traj, t, out / f"{name}.png", body=body, width=w, height=h)
        images.append(snap.image)
        paths.append(out / f"{name}.png")
    paths += compose_images(images, ["t = 0 s", f"standard, t = {t1:g} s", f"SAAR, t = {t1:g} s"],
                            out / "fig2_snapshots").paths
    say("Fig. 2 snapshots (matplotlib 3D)")
    paths += plot_snapshots_3d([("initial", saar, t0), ("standard", std, t1), ("SAAR", saar, t1)],
                               out / "fig2_snapshots_3d").paths

    say("Fig. 3 containment errors")
    paths += plot_containment_errors({"standard control": std, "SAAR control": saar}, out / "fig3_containment_errors",
                                     attack_start=attack_start).paths
    say("Fig. 4 pairwise distances")
    paths += plot_pair_distances(saar, out / "fig4_pair_distances", attack_start=attack_start).paths

    if video:
        for name, traj in (("standard", std), ("saar", saar)):
            say(f"video_{name}.mp4 ({video_size[0]}x{video_size[1]}, {video_fps:g} fps)")
            info = render_video(sc, traj, out / f"video_{name}.mp4", body=body, fps=video_fps,
                                width=video_size[0], height=video_size[1])
            say(f"video_{name}.mp4: {info['frames']} frames in {info['seconds']:.1f} s")
            paths.append(info["path"])
    return paths


def make_figures(out_dir: str | Path, *, scene: str | Path | Any = PAPER_SCENE, body: str = "pointmass",
                 progress: bool | MessageFn | None = True, video: bool = True, duration: float | None = None,
                 save_runs: bool = True, video_fps: float = 30.0, video_size: tuple[int, int] = (640, 480),
                 snapshot_size: tuple[int, int] = (640, 480), loop: str | None = None) -> list[Path]:
    """Run ``scene`` under standard and SAAR control (bodies ``body``) and write the figures.

    ``loop`` ("reference" or "closed"; None: the scene's ``physics.loop``) chooses whether the
    bodies follow the integrated reference or the controller runs on them.

    The runs' summary.json and trajectory.npz go to ``out_dir/runs/<scene>-<controller>-<body>``
    (``save_runs``), a ``manifest.json`` lists the figures and the runs' key numbers.  Progress
    is printed to stderr (``progress=True``), passed to a callable as text, or silent.
    """
    _mpl()  # fail before running anything when matplotlib is missing
    from . import video as _video  # noqa: F401  (selects the offscreen GL backend before mujoco is imported)
    from ..runner import resolve_scene, run_scene
    from ..saar.reference import ControllerOptions

    say = _reporter(progress)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    if body not in ("none", "pointmass", "quadrotor"):
        raise InputError(f"--body: must be one of none, pointmass, quadrotor; got {body!r}")
    if video:
        _video.check_video_options(out / "video_saar.mp4", *video_size, video_fps)
    sc = resolve_scene(scene)
    if loop is not None:
        from dataclasses import replace

        sc = sc.with_(physics=replace(sc.physics, loop=loop))
    wall0 = time.perf_counter()
    results = {}
    for name, opts in (("standard", ControllerOptions.from_flags("standard")), ("saar", ControllerOptions())):
        say(f"running {sc.name} under {name} control, body {body}")
        run_dir = out / "runs" / f"{sc.name}-{name}-{body}" if save_runs else None
        res = run_scene(sc, opts, body=body, duration=duration, out_dir=run_dir,
                        progress=None if progress is True else False)
        s = res.summary
        say(f"{name}: status {s['status']}, |e_c| tail max {s['ec_norm_tail_max']:.3g} m, "
            f"min pair distance {s['min_pair_distance']:.3f} m, {s['wall_s']:.1f} s wall")
        results[name] = res
    runs = {k: r.trajectory for k, r in results.items()}
    paths = write_figures(out, results["saar"].scenario, runs, body=body, video=video, progress=progress,
                          video_fps=video_fps, video_size=video_size, snapshot_size=snapshot_size)
    keys = ("status", "ec_norm_final", "ec_norm_tail_max", "min_pair_distance", "min_pair_distance_body",
            "contacts_pairs", "contacts_floor", "max_tracking_error", "qp_infeasible", "wall_s")
    manifest = {"scene": sc.name, "body": body, "loop": sc.physics.loop, "files": [p.name for p in paths],
                "runs": {k: {key: r.summary.get(key) for key in keys} | (
                    {"out_dir": str(r.out_dir)} if r.out_dir else {}) for k, r in results.items()},
                "wall_s": time.perf_counter() - wall0}
    mpath = out / "manifest.json"
    fd, tmp = tempfile.mkstemp(prefix=".manifest.", suffix=".json", dir=out)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(manifest, fh, indent=2, default=lambda v: None)
            fh.write("\n")
        publish(tmp, mpath)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    paths.append(mpath)
    say(f"wrote {len(paths)} files to {out} in {time.perf_counter() - wall0:.1f} s")
    return paths
