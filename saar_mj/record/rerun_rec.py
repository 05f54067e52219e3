"""Rerun recording of a finished run: a 3D view of the swarm and the run's time series.

The run is logged *after* it has been computed, straight from its arrays: every time series is
one ``send_columns`` call on the ``sim_time`` timeline (seconds), the 3D content is sampled at
``decimate_3d_hz`` and sent as batched columns (one entity for the whole swarm, not one per
drone), and styling (colours, names, radii) is logged once as static data.  World frame, z up;
the world position of a reference state is ``origin + x``.

Entity paths (N followers f1..fN, M leaders l1..lM, pairs "fi-fj" with i < j):

===================================  ===========================================================
path                                 what it shows
===================================  ===========================================================
``world``                            view coordinates (right-handed, z up), static
``world/leaders``                    leaders' positions origin + x_r (points, labelled)
``world/hull``                       convex hull of the leaders (translucent mesh, scipy Qhull)
``world/followers``                  followers: MuJoCo body centres when bodies were simulated,
                                     otherwise the reference positions (points, labelled)
``world/followers/shells``           safety shells, spheres of radius d_s/2 (translucent)
``world/followers/body``             quadrotor bodies: one mesh instanced by per-frame poses
                                     (``InstancePoses3D`` from ``body_quat``); quadrotors only
``world/followers/trails``           the last 2 s of each follower (line strips)
``world/reference``                  reference positions origin + x_i (small points)
``world/observer``                   observer estimates origin + zeta_i (small points)
``world/graph/followers``            follower edges j -> i wherever a_ij > 0 (arrows)
``world/graph/pinning``              pinning edges leader r -> follower i wherever g_ir > 0
``world/contacts/pairs``             midpoints of the follower pairs in contact (bodies only)
``world/contacts/floor``             floor points below the followers touching the floor
``world/body_filter``                rings on the bodies whose body certificate acted since the last
                                     3D frame (bodies only)
``series/containment/norm``          norm of the stacked containment error e_c
``series/containment/followers``     ||e_c,i|| per follower
``series/ec_components/f<i>``        components x, y, z of e_c,i (one entity per follower; up to
                                     ``COMPONENT_SERIES_MAX_N`` followers)
``series/distance/reference``        d_ij = ||x_i - x_j|| per pair (reference states); above
                                     ``PAIR_SERIES_MAX`` pairs each follower's nearest-neighbour
                                     distance min_j d_ij instead, one line per follower
``series/distance/body``             the same for the body centres (bodies only)
``series/distance/min``              the smallest pair distance of the swarm (reference; and
                                     bodies with bodies), one or two lines
``series/distance/d_s``              the safety distance d_s (constant line)
``series/distance/d_s_reference``    the distance the CBF enforced (constant line)
``series/gains/theta``               observer gains theta_i
``series/gains/rhohat``              compensator parameters rhohat_i
``series/attack/gamma_a``            ||gamma^a_i|| (actuator attack)
``series/attack/gamma_ol``           ||gamma^ol_i|| (observer-layer attack)
``series/attack/gammahat``           ||gammahat_i|| (compensational signal)
``series/cbf/active``                1 where the CBF constraint of pair fi-fj is active, else 0;
                                     above ``PAIR_SERIES_MAX`` pairs the number of active pair
                                     constraints of each follower
``series/contacts/pairs``            follower pairs in contact per sample (bodies only)
``series/contacts/floor``            followers touching the floor per sample (bodies only)
``series/tracking/error``            body tracking error per follower, m (bodies only)
``series/body_filter/override``      ||a - a_nominal|| of the body certificate per follower, m/s^2
``series/<panel>/attack_onset``      vertical line at the attack onset in the panels
                                     containment, distance, gains and attack
``events``                           text log: the attack onset
``summary``                          the run's summary (summary.json) as markdown, static
===================================  ===========================================================

A multi-column series is one entity (``Scalars`` with one column per follower or pair); its
line names ("f1", "f1-f2", ...) and colours are in the entity's static ``SeriesLines``.
Follower colours are the same in the 3D view and in the series.

Size at scale.  The series share a budget of ``SERIES_SCALARS_PER_S`` scalars per simulated
second: where all their columns at the sample rate would exceed it (at 1 kHz, from about a
dozen followers on), every series is reduced to windows of equal length, each window one point
that keeps what matters in it: the smallest value for distances, the largest for norms, gains,
counts and errors, and the first sample for signed components.  Pair panels grow as N^2, so
above ``PAIR_SERIES_MAX`` pairs they show per-follower reductions.  The 3D trails hold at most
``TRAIL_POINTS`` points per frame for the whole swarm.  So a recording grows with N and the run
length, not with N^2 or the sample rate (sizes measured by ``saar-mj bench``, see the README).
"""

from __future__ import annotations

import colorsys
import json
import math
import socket
import time
import urllib.parse
from collections.abc import Mapping
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import scipy.spatial

from ..errors import SaarError

TIMELINE = "sim_time"
DEFAULT_PORT = 9876
TRAIL_S = 2.0  # length of the 3D trails, s
TRAIL_POINTS = 1200  # points of all followers' trails together in one 3D frame, at most
SERIES_SCALARS_PER_S = 1e5  # scalars per simulated second of all time series together, at most
PAIR_SERIES_MAX = 45  # pair panels show every pair up to this many (N = 10), per-follower reductions above
COMPONENT_SERIES_MAX_N = 10  # the e_c component panel (3 lines per follower) up to this many followers
PANELS = ("containment", "distance", "gains", "attack")  # the panels that mark the attack onset

_LEADER_COLOR = (40, 40, 40)
_HULL_COLOR = (250, 200, 60, 70)
_ONSET_COLOR = (220, 30, 30)
_DS_COLOR = (200, 0, 0)
_DS_REF_COLOR = (255, 140, 0)
_TAB10 = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
          (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
_QUADROTOR_OBJ = Path(__file__).resolve().parents[2] / "assets" / "quadrotor.obj"
# The fallback quadrotor silhouette (two crossed arms and four rotor discs), m.
_ARM_SPAN, _ROTOR_R, _ROTOR_AT = 0.13, 0.023, 0.0325


class ViewerUnreachable(SaarError):
    """No rerun viewer answered at the gRPC address (``spawn`` or ``connect``).  Raised at the
    end, after the other sinks (an .rrd file) were written."""


# ---------------------------------------------------------------------------------------------
# small helpers (public: tested on their own)


def palette(k: int, alpha: int | None = None) -> np.ndarray:
    """``k`` distinct colours, uint8 [k, 3] (or [k, 4] with ``alpha``); tab10 first, then golden-ratio hues."""
    cols = [_TAB10[i] if i < 10 else tuple(int(255 * c) for c in colorsys.hsv_to_rgb((i * 0.618) % 1, 0.7, 0.9))
            for i in range(k)]
    arr = np.array(cols, dtype=np.uint8).reshape(k, 3)
    return arr if alpha is None else np.hstack([arr, np.full((k, 1), alpha, np.uint8)])


def frame_indices(t: np.ndarray, hz: float) -> np.ndarray:
    """Indices of the 3D frames in the uniform samples ``t``: about ``hz`` per second, always
    including the first and the last sample.  ``hz <= 0`` keeps every sample."""
    T = len(t)
    if T < 2 or hz <= 0:
        return np.arange(T)
    step = max(1, int(round(1.0 / (hz * float(t[1] - t[0])))))
    k = np.arange(0, T, step)
    return k if k[-1] == T - 1 else np.append(k, T - 1)


def series_windows(T: int, dt: float, columns: int, hz: float | None = None) -> np.ndarray:
    """First sample of each series window: every sample where ``columns`` series columns at the
    sample period ``dt`` fit ``SERIES_SCALARS_PER_S``, else windows of equal length that do;
    ``hz`` > 0 asks for about that many windows per second, 0 for every sample."""
    if hz is None:
        rate = 1.0 / dt if T > 1 and dt > 0 else 1.0
        step = max(1, math.ceil(columns * rate / SERIES_SCALARS_PER_S)) if columns else 1
    else:
        step = 1 if hz <= 0 or T < 2 else max(1, int(round(1.0 / (hz * dt))))
    return np.arange(0, T, step)


def reduce_windows(values: np.ndarray, starts: np.ndarray, how: str) -> np.ndarray:
    """``values`` [T, ...] as one row per window (windows begin at ``starts``, the last one runs
    to the end): "min" or "max" of the window (NaN ignored), or its "first" sample."""
    if len(starts) == len(values):
        return values
    if how == "first":
        return values[starts]
    return (np.fmin if how == "min" else np.fmax).reduceat(values, starts, axis=0)


def nearest_neighbour(p: np.ndarray) -> np.ndarray:
    """Each follower's distance to its nearest other follower, ``min_{j != i} ||p_i - p_j||``
    [T, N], for positions ``p`` [T, N, 3] (inf for a single follower): a k-d tree per sample
    (scipy), N log N instead of the N^2 pair distances."""
    T, N = p.shape[:2]
    if N < 2:
        return np.full((T, N), np.inf)
    return np.array([scipy.spatial.cKDTree(q).query(q, k=2)[0][:, 1] for q in p]).reshape(T, N)


def hull_triangles(points: np.ndarray) -> np.ndarray:
    """Triangles [k, 3, 3] of the convex hull of ``points`` [M, 3], wound counter-clockwise seen
    from outside (so ``cross(b - a, c - a)`` points out).

    scipy's Qhull for M >= 4; three points give their triangle; fewer, flat or non-finite sets
    give no triangles.
    """
    if not np.all(np.isfinite(points)) or len(points) < 3:
        return np.empty((0, 3, 3))
    if len(points) == 3:
        return points[None].copy()
    try:
        hull = scipy.spatial.ConvexHull(points)
    except scipy.spatial.QhullError:
        return np.empty((0, 3, 3))
    tri = points[hull.simplices]  # Qhull does not orient the simplices
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ki,ki->k", normal, hull.equations[:, :3]) < 0  # equations hold outward normals
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


def quadrotor_mesh() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A Crazyflie-sized quadrotor in its body frame (x forward, z up): vertices [V, 3] (m),
    triangles [F, 3] and vertex normals [V, 3].

    The MuJoCo model's visual mesh ``assets/quadrotor.obj`` when it is there (a source checkout),
    otherwise a simpler silhouette built with trimesh.
    """
    import trimesh

    if _QUADROTOR_OBJ.is_file():
        mesh = trimesh.load(_QUADROTOR_OBJ, force="mesh")
        return np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.vertex_normals)
    parts = []
    for yaw in (np.pi / 4, -np.pi / 4):
        arm = trimesh.creation.box(extents=(_ARM_SPAN, 0.012, 0.006))
        arm.apply_transform(trimesh.transformations.rotation_matrix(yaw, (0, 0, 1)))
        parts.append(arm)
    for sx in (-1, 1):
        for sy in (-1, 1):
            disc = trimesh.creation.cylinder(radius=_ROTOR_R, height=0.003, sections=16)
            disc.apply_translation((sx * _ROTOR_AT, sy * _ROTOR_AT, 0.005))
            parts.append(disc)
    mesh = trimesh.util.concatenate(parts)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.vertex_normals)


def grpc_url(address: str) -> str:
    """A viewer address as rerun's gRPC URL: ``host:port`` -> ``rerun+http://host:port/proxy``;
    a full URL (``rerun+http://...``) passes unchanged."""
    return address if "://" in address else f"rerun+http://{address}/proxy"


def viewer_reachable(address: str, timeout_s: float = 1.0) -> bool:
    """Whether something listens at a viewer address (``host:port`` or gRPC URL): a cheap check
    before a long run so that ``connect`` can fail fast."""
    netloc = urllib.parse.urlsplit(grpc_url(address)).netloc
    host, _, port = netloc.rpartition(":")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port or DEFAULT_PORT)), timeout=timeout_s):
            return True
    except (OSError, ValueError):
        return False


def default_blueprint(*, bodies: bool, eye_position=None, look_target=None) -> rrb.Blueprint:
    """The default layout: the 3D swarm on the left; on the right the containment, distance,
    gain and attack panels and tabs for CBF activity, contacts and tracking (with bodies), the
    e_c components, the summary and the event log."""
    eye = None if eye_position is None else rrb.EyeControls3D(position=eye_position, look_target=look_target,
                                                              eye_up=(0.0, 0.0, 1.0))
    tabs = [rrb.TimeSeriesView(name="CBF active (0/1)", origin="/series/cbf")]
    if bodies:
        tabs += [rrb.TimeSeriesView(name="contacts", origin="/series/contacts"),
                 rrb.TimeSeriesView(name="tracking error [m]", origin="/series/tracking"),
                 rrb.TimeSeriesView(name="body certificate override [m/s^2]", origin="/series/body_filter")]
    tabs += [rrb.TimeSeriesView(name="e_c components [m]", origin="/series/ec_components"),
             rrb.TextDocumentView(name="summary", origin="/summary"),
             rrb.TextLogView(name="events", origin="/events")]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="swarm (world, z up)", origin="/world", eye_controls=eye),
            rrb.Vertical(
                rrb.TimeSeriesView(name="containment error ||e_c|| [m]", origin="/series/containment"),
                rrb.TimeSeriesView(name="pair distances [m]", origin="/series/distance"),
                rrb.TimeSeriesView(name="adaptive gains theta, rhohat", origin="/series/gains"),
                rrb.TimeSeriesView(name="attacks and compensation (norms)", origin="/series/attack"),
                rrb.Tabs(*tabs),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=TIMELINE, state="expanded"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


# ---------------------------------------------------------------------------------------------
# the recorder


class _Logger:
    """One RecordingStream plus what was written: entity paths, and each panel's value range."""

    def __init__(self, rec: rr.RecordingStream):
        self.rec = rec
        self.paths: set[str] = set()
        self.ranges: dict[str, tuple[float, float]] = {}  # panel -> (min, max), 0 included

    def static(self, path: str, archetype) -> None:
        self.paths.add(path)
        self.rec.log(path, archetype, static=True)

    def columns(self, path: str, times, columns) -> None:
        self.paths.add(path)
        self.rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(times, float))],
                              columns=columns)

    def frames(self, path: str, times, values: np.ndarray, column) -> None:
        """Per-frame batches: ``values`` [F, K, d] sent as ``column(flat)`` in F rows of K."""
        F, K = values.shape[:2]
        self.columns(path, times, column(values.reshape(F * K, -1)).partition([K] * F))

    def series(self, path: str, times, values, names, colors=None, width: float = 1.5, **style) -> None:
        """One series entity: ``values`` [T] or [T, k], one named line per column."""
        values = np.asarray(values, dtype=float).reshape(len(times), -1)
        self.columns(path, times, rr.Scalars.columns(scalars=values))
        names = [names] if isinstance(names, str) else list(names)
        self.static(path, rr.SeriesLines(names=names, colors=colors, widths=[width] * len(names), **style))
        finite = values[np.isfinite(values)]
        if finite.size:
            panel = path.split("/")[1]
            lo, hi = self.ranges.get(panel, (0.0, 0.0))
            self.ranges[panel] = (min(lo, float(finite.min())), max(hi, float(finite.max())))


@dataclass
class _Run:
    """The arrays of one run as the recorder needs them (world frame, float)."""

    traj: Mapping[str, Any]
    summary: dict
    t: np.ndarray  # [T] s
    x: np.ndarray  # [T, N, 3] reference states
    origin: np.ndarray  # [3]
    leaders_w: np.ndarray  # [T, M, 3] world
    shown: np.ndarray  # [T, N, 3] world positions the follower markers show
    body_pos: np.ndarray | None  # [T, N, 3] world, or None without bodies
    d_s: float | None
    d_s_reference: float | None
    attack_start: float | None
    fnames: list[str]
    pairs: list[tuple[int, int]]
    pnames: list[str]
    fcol: np.ndarray
    pcol: np.ndarray

    @classmethod
    def from_mapping(cls, traj: Mapping[str, Any], summary: Mapping[str, Any] | None) -> "_Run":
        summary = dict(summary or {})
        t = np.asarray(traj["t"], float)
        x = np.asarray(traj["x"], float)
        N = x.shape[1]
        origin = np.asarray(_get(traj, "origin", np.zeros(3)), float)
        body_pos = _get(traj, "body_pos")
        body_pos = None if body_pos is None else np.asarray(body_pos, float)
        d_s = _scalar(traj, summary, "d_s")
        pairs = list(combinations(range(N), 2))
        fnames = [f"f{i + 1}" for i in range(N)]
        return cls(traj=traj, summary=summary, t=t, x=x, origin=origin,
                   leaders_w=origin + np.asarray(traj["leaders"], float),
                   shown=origin + x if body_pos is None else body_pos, body_pos=body_pos, d_s=d_s,
                   d_s_reference=_scalar(traj, summary, "d_s_reference", d_s),
                   attack_start=_scalar(traj, summary, "attack_start"), fnames=fnames, pairs=pairs,
                   pnames=[f"{fnames[i]}-{fnames[j]}" for i, j in pairs], fcol=palette(N),
                   pcol=palette(len(pairs)))

    def array(self, key: str) -> np.ndarray | None:
        v = _get(self.traj, key)
        return None if v is None else np.asarray(v)

    def pair_distances(self, p: np.ndarray) -> np.ndarray:
        """||p_i - p_j|| [T, P] for positions ``p`` [T, N, 3], pairs in ``self.pairs`` order."""
        i, j = np.array(self.pairs).T
        return np.linalg.norm(p[:, i] - p[:, j], axis=-1)


def _get(traj: Mapping, key: str, default=None):
    v = traj[key] if key in traj else None
    return default if v is None else v


def _scalar(traj: Mapping, summary: Mapping, key: str, default=None) -> float | None:
    v = _get(traj, key, summary.get(key, default))
    return None if v is None else float(np.asarray(v))


def record_rerun(traj: Mapping[str, Any], summary: Mapping[str, Any] | None = None, *,
                 rrd_path: str | Path | None = None, spawn: bool = False, connect: str | None = None,
                 application_id: str = "saar_mj", decimate_3d_hz: float = 30.0,
                 series_hz: float | None = None, blueprint: bool = True) -> dict:
    """Log a finished run into a rerun recording.

    ``traj`` maps the names of ``trajectory.npz`` to arrays (``dict(np.load(path))`` works);
    needed are ``t``, ``x`` and ``leaders``, and every other key is optional: the body keys
    (``body_pos``, ``body_quat``, ``tracking_error``, ``contacts_pair_steps``,
    ``contacts_floor_steps``) only exist for runs with bodies, and the entities of a missing key
    are skipped.  ``summary`` is the run's summary.json content (shown as a document, and the
    fallback for ``d_s``, ``d_s_reference``, ``attack_start``; ``body == "pointmass"`` hides the
    quadrotor mesh).

    Sinks, any combination, at least one: ``rrd_path`` writes an .rrd file (headless);
    ``spawn=True`` starts a viewer (port 9876; an existing one there is reused) and streams to
    it; ``connect`` streams to a running viewer at a gRPC URL
    (``rerun+http://127.0.0.1:9876/proxy``) or ``host:port``.  The 3D content is sampled at
    about ``decimate_3d_hz`` frames per second of simulated time.  The series keep every sample
    while their columns fit ``SERIES_SCALARS_PER_S``, else they are reduced over windows (see
    the module docstring); ``series_hz`` > 0 asks for about that many windows per second instead,
    0 for every sample.  ``blueprint`` sends :func:`default_blueprint` as the default layout.

    Returns ``{"entities", "samples", "frames_3d", "series_points", "series_columns", "seconds",
    "rrd_path", "recording_id"}``: ``series_points`` is the number of points per series,
    ``series_columns`` the number of series columns, ``seconds`` the wall time spent, flushing the
    sinks included.  Raises ``ValueError``
    without a sink and :class:`ViewerUnreachable` when a gRPC sink never connects.
    """
    if rrd_path is None and not spawn and not connect:
        raise ValueError("record_rerun: give at least one sink: rrd_path, spawn=True or connect=URL")
    wall0 = time.perf_counter()
    run = _Run.from_mapping(traj, summary)
    k3 = frame_indices(run.t, decimate_3d_hz)

    rec = rr.RecordingStream(application_id)
    urls = []
    if spawn:
        rr.spawn(port=DEFAULT_PORT, connect=False, recording=rec)
        urls.append(f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy")
    if connect:
        urls.append(grpc_url(connect))
    urls = list(dict.fromkeys(urls))
    sinks = ([rr.FileSink(str(rrd_path))] if rrd_path is not None else []) + [rr.GrpcSink(u) for u in urls]
    rec.set_sinks(*sinks, default_blueprint=_blueprint_for(run, k3) if blueprint else None)

    log = _Logger(rec)
    try:
        _log_world(log, run, k3)
        points, columns = _log_series(log, run, series_hz)
        _log_events(log, run)
        rec.flush(timeout_sec=120.0)
    except RuntimeError as err:  # rerun raises this when a gRPC sink never connects
        if not urls:
            raise
        raise ViewerUnreachable(f"rerun: could not stream the recording to {', '.join(urls)}: {err}") from err
    finally:
        rec.disconnect()
    return {"entities": len(log.paths), "samples": len(run.t), "frames_3d": len(k3), "series_points": points,
            "series_columns": columns, "seconds": time.perf_counter() - wall0, "rrd_path": None if rrd_path is None else str(rrd_path),
            "recording_id": rec.get_recording_id()}


def _blueprint_for(run: _Run, k3: np.ndarray) -> rrb.Blueprint:
    """The default blueprint with the camera framing the followers' 99th-percentile reach."""
    dist = np.linalg.norm(run.shown[k3] - run.origin, axis=-1)
    dist = dist[np.isfinite(dist)]
    reach = float(np.clip(np.percentile(dist, 99), 1.5, 10.0)) if dist.size else 2.0
    return default_blueprint(bodies=run.body_pos is not None, look_target=run.origin,
                             eye_position=run.origin + reach * np.array([1.8, -1.8, 1.0]))


def _log_world(log: _Logger, run: _Run, k3: np.ndarray) -> None:
    """3D entities at the frame samples ``k3``: styling as static, positions as columns."""
    N, M = run.x.shape[1], run.leaders_w.shape[1]
    shell_r = 0.5 * (run.d_s if run.d_s is not None else 0.1)
    faint = palette(N, alpha=160)
    log.static("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP)
    log.static("world/leaders", rr.Points3D.from_fields(colors=[_LEADER_COLOR] * M, radii=[0.05] * M,
                                                        labels=[f"l{r + 1}" for r in range(M)], show_labels=True))
    log.static("world/hull", rr.Mesh3D.from_fields(albedo_factor=_HULL_COLOR))
    log.static("world/followers", rr.Points3D.from_fields(colors=run.fcol, radii=[0.03] * N, labels=run.fnames,
                                                          show_labels=True))
    log.static("world/followers/shells", rr.Ellipsoids3D.from_fields(
        half_sizes=[[shell_r] * 3] * N, colors=palette(N, alpha=50), fill_mode="solid"))
    log.static("world/followers/trails", rr.LineStrips3D.from_fields(colors=run.fcol, radii=[0.008] * N))
    log.static("world/reference", rr.Points3D.from_fields(colors=faint, radii=[0.015] * N))

    t3, shown, leaders = run.t[k3], run.shown[k3], run.leaders_w[k3]
    points = lambda p: rr.Points3D.columns(positions=p)  # noqa: E731
    log.frames("world/leaders", t3, leaders, points)
    log.frames("world/followers", t3, shown, points)
    log.frames("world/followers/shells", t3, shown, lambda p: rr.Ellipsoids3D.columns(centers=p))
    log.frames("world/reference", t3, run.origin + run.x[k3], points)
    zeta = run.array("zeta")
    if zeta is not None:
        log.static("world/observer", rr.Points3D.from_fields(colors=faint, radii=[0.012] * N))
        log.frames("world/observer", t3, run.origin + zeta[k3], points)

    # hull: three vertices per triangle (flat shading with the face normal)
    tris = [hull_triangles(p) for p in leaders]
    ntri = [len(tr) for tr in tris]
    flat = np.concatenate(tris) if sum(ntri) else np.empty((0, 3, 3))
    normal = np.cross(flat[:, 1] - flat[:, 0], flat[:, 2] - flat[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    tri_idx = np.concatenate([np.arange(3 * n, dtype=np.uint32).reshape(-1, 3) for n in ntri])
    log.columns("world/hull", t3, [
        *rr.Mesh3D.columns(vertex_positions=flat.reshape(-1, 3), vertex_normals=np.repeat(normal, 3, axis=0))
        .partition([3 * n for n in ntri]),
        *rr.Mesh3D.columns(triangle_indices=tri_idx).partition(ntri)])

    start = np.searchsorted(t3, t3 - TRAIL_S - 1e-9)
    every = max(1, math.ceil(N * (int(np.max(np.arange(len(k3)) - start, initial=0)) + 1) / TRAIL_POINTS))
    # each trail: every ``every``-th frame back from the current one (which it always ends at)
    strips = [shown[f - (f - start[f]) // every * every:f + 1:every, i] for f in range(len(k3)) for i in range(N)]
    log.columns("world/followers/trails", t3, rr.LineStrips3D.columns(strips=strips).partition([N] * len(k3)))

    _log_graph(log, run, shown, leaders, t3, shell_r)
    if run.body_pos is not None:
        _log_body_poses(log, run, k3)
        _log_contacts(log, run)
        _log_filter_markers(log, run, k3)


def _log_graph(log: _Logger, run: _Run, shown: np.ndarray, leaders: np.ndarray, t3: np.ndarray,
               shell_r: float) -> None:
    """The communication digraph as arrows sender -> receiver, the tips at the receiver's shell."""

    def arrows(path: str, color, radius: float, senders: np.ndarray, receivers: np.ndarray) -> None:
        E = senders.shape[1]
        vec = receivers - senders
        length = np.linalg.norm(vec, axis=-1, keepdims=True)
        vec = vec * np.clip(1.0 - shell_r / np.maximum(length, 1e-12), 0.0, 1.0)
        log.static(path, rr.Arrows3D.from_fields(colors=[color] * E, radii=[radius] * E))
        log.columns(path, t3, rr.Arrows3D.columns(origins=senders.reshape(-1, 3), vectors=vec.reshape(-1, 3))
                    .partition([E] * len(t3)))

    adjacency, pinning = run.array("adjacency"), run.array("pinning")
    if adjacency is not None and np.any(adjacency > 0):
        receiver, sender = np.nonzero(adjacency > 0)  # a_ij > 0: i receives from j
        arrows("world/graph/followers", (90, 90, 200), 0.006, shown[:, sender], shown[:, receiver])
    if pinning is not None and np.any(pinning > 0):
        receiver, leader = np.nonzero(pinning > 0)  # g_ir > 0: follower i hears leader r
        arrows("world/graph/pinning", (120, 120, 120), 0.004, leaders[:, leader], shown[:, receiver])


def _log_body_poses(log: _Logger, run: _Run, k3: np.ndarray) -> None:
    """Quadrotors: one static mesh, instanced by per-frame poses (positions and attitudes)."""
    quat = run.array("body_quat")
    if quat is None or run.summary.get("body") == "pointmass":
        return
    v, f, n = quadrotor_mesh()
    log.static("world/followers/body", rr.Mesh3D(vertex_positions=v, triangle_indices=f, vertex_normals=n,
                                                 albedo_factor=(60, 60, 60)))
    N = run.x.shape[1]
    xyzw = np.asarray(quat, float)[k3][..., [1, 2, 3, 0]]  # (w, x, y, z) -> rerun's (x, y, z, w)
    log.columns("world/followers/body", run.t[k3], rr.InstancePoses3D.columns(
        translations=run.body_pos[k3].reshape(-1, 3), quaternions=xyzw.reshape(-1, 4)).partition([N] * len(k3)))


def _log_contacts(log: _Logger, run: _Run) -> None:
    """Contact markers at the samples with a positive count, then one empty row when a burst
    ends.  With c pairs in contact, the c closest body pairs are the touching ones; with c
    followers on the floor, the c lowest ones (marked at z = 0)."""
    pos = run.body_pos
    marker_r = max(0.04, 0.25 * (run.d_s or 0.0))
    for key, path, color in (("contacts_pair_steps", "world/contacts/pairs", (255, 0, 0)),
                             ("contacts_floor_steps", "world/contacts/floor", (255, 0, 255))):
        counts = run.array(key)
        if counts is None or (key == "contacts_pair_steps" and not run.pairs):
            continue
        counts = counts.astype(int)
        log.static(path, rr.Points3D.from_fields(colors=[color], radii=[marker_r]))
        on = counts > 0
        rows = np.nonzero(on | np.r_[False, on[:-1]])[0]
        if not len(rows):
            continue
        pts = []
        for k in rows:
            c = counts[k]
            if c <= 0:
                pts.append(np.empty((0, 3)))
            elif key == "contacts_pair_steps":
                i, j = np.array(run.pairs)[np.argsort(run.pair_distances(pos[k:k + 1])[0])[:c]].T
                pts.append(0.5 * (pos[k, i] + pos[k, j]))
            else:
                pts.append(pos[k, np.argsort(pos[k, :, 2])[:c]] * np.array([1.0, 1.0, 0.0]))
        log.columns(path, run.t[rows], rr.Points3D.columns(positions=np.concatenate(pts))
                    .partition([len(p) for p in pts]))


def _log_filter_markers(log: _Logger, run: _Run, k3: np.ndarray) -> None:
    """A ring (a flat translucent ellipsoid) on each body at the 3D frames ``k3`` whose window (the
    samples since the previous frame) saw its body certificate change the commanded acceleration,
    then one empty frame when a burst ends."""
    override = run.array("body_filter_override")
    if override is None or not len(k3):
        return
    acted = np.maximum.reduceat(override > 0, np.r_[0, k3[:-1] + 1], axis=0) if len(k3) > 1 else override[:1] > 0
    acted[0] = override[:k3[0] + 1].any(axis=0)
    on = acted.any(axis=1)
    frames = np.nonzero(on | np.r_[False, on[:-1]])[0]
    if not len(frames):
        return
    r = 0.6 * (run.d_s or 0.3)
    log.static("world/body_filter", rr.Ellipsoids3D.from_fields(colors=[(255, 160, 0, 140)], fill_mode="solid"))
    centers = [run.body_pos[k3[f], acted[f]] for f in frames]
    log.columns("world/body_filter", run.t[k3[frames]], rr.Ellipsoids3D.columns(
        centers=np.concatenate(centers), half_sizes=np.tile([r, r, 0.2 * r], (sum(len(c) for c in centers), 1)))
        .partition([len(c) for c in centers]))


def _log_series(log: _Logger, run: _Run, hz: float | None) -> tuple[int, int]:
    """Every time series, one ``send_columns`` call each, reduced over windows where the budget
    asks for it (see the module docstring); returns (points per series, columns)."""
    t, T = run.t, len(run.t)
    todo = _series(run)
    columns = sum(v.shape[1] for _, v, _, _, _ in todo)
    starts = series_windows(T, float(t[1] - t[0]) if T > 1 else 0.0, columns, hz)
    for path, values, names, how, style in todo:
        log.series(path, t[starts], reduce_windows(values, starts, how), names, **style)
    ends = t[[0, -1]]
    if run.d_s is not None:
        log.series("series/distance/d_s", ends, [run.d_s] * 2, "d_s", colors=[_DS_COLOR], width=2.0)
    if run.d_s_reference is not None:
        log.series("series/distance/d_s_reference", ends, [run.d_s_reference] * 2, "d_s reference (CBF)",
                   colors=[_DS_REF_COLOR], width=1.0)
    return len(starts), columns


def _series(run: _Run) -> list[tuple]:
    """The series to log, in order: (path, values [T, k], names, how each window reduces, style)."""
    T = len(run.t)
    todo: list[tuple] = []

    def add(path, values, names, how, **style):
        todo.append((path, np.asarray(values, dtype=float).reshape(T, -1), names, how, style))

    for part in (_containment_series, _distance_series, _controller_series, _body_series):
        part(run, add)
    return todo


def _containment_series(run: _Run, add) -> None:
    """||e_c||, each follower's |e_c,i| and, for small swarms, its components."""
    fnames, fcol, T, N = run.fnames, run.fcol, len(run.t), run.x.shape[1]
    e_c = run.array("e_c")
    if e_c is not None:
        add("series/containment/norm", np.linalg.norm(e_c.reshape(T, -1), axis=1), "||e_c||", "max",
            colors=[(0, 0, 0)], width=2.5)
        add("series/containment/followers", np.linalg.norm(e_c, axis=-1), fnames, "max", colors=fcol)
        for i, name in enumerate(fnames if N <= COMPONENT_SERIES_MAX_N else ()):
            add(f"series/ec_components/{name}", e_c[:, i], [f"{name} {c}" for c in "xyz"], "first",
                colors=[fcol[i]] * 3)


def _distance_series(run: _Run, add) -> None:
    """Pair distances (or each follower's nearest neighbour in a large swarm) of the reference and
    the bodies, and the smallest of each."""
    fnames, fcol = run.fnames, run.fcol
    every_pair = len(run.pairs) <= PAIR_SERIES_MAX
    positions = [("reference", run.x, "", 1.5)] + ([] if run.body_pos is None else [("body", run.body_pos, " body", 1.0)])
    if run.pairs:
        lowest = []
        for key, p, suffix, width in positions:
            if every_pair:
                d = run.pair_distances(p)
                add(f"series/distance/{key}", d, [f"{q}{suffix}" for q in run.pnames], "min", colors=run.pcol,
                    width=width)
            else:
                d = nearest_neighbour(p)
                add(f"series/distance/{key}", d, [f"{n} nearest{suffix}" for n in fnames], "min", colors=fcol,
                    width=width)
            lowest.append(d.min(axis=1))
        add("series/distance/min", np.stack(lowest, axis=1), ["min d_ij", "min d_ij body"][:len(lowest)], "min",
            colors=[(0, 0, 0), (90, 90, 90)][:len(lowest)], width=2.0)


def _controller_series(run: _Run, add) -> None:
    """The adaptive gains, the attack signals and their estimate, and which CBF constraints bind."""
    fnames, fcol = run.fnames, run.fcol
    for key in ("theta", "rhohat"):
        if run.array(key) is not None:
            add(f"series/gains/{key}", run.array(key), [f"{key} {n}" for n in fnames], "max", colors=fcol)
    for key, label in (("gamma_a", "|gamma^a|"), ("gamma_ol", "|gamma^ol|"), ("gammahat", "|gammahat|")):
        if run.array(key) is not None:
            add(f"series/attack/{key}", np.linalg.norm(run.array(key), axis=-1), [f"{label} {n}" for n in fnames],
                "max", colors=fcol, width=1.0 if key == "gammahat" else 1.5)
    active = run.array("cbf_active")
    if active is not None and run.pairs:
        active = active.astype(bool)
        if len(run.pairs) <= PAIR_SERIES_MAX:
            i, j = np.array(run.pairs).T
            add("series/cbf/active", active[:, i, j] | active[:, j, i], run.pnames, "max", colors=run.pcol,
                interpolation_mode="StepAfter")
        else:
            add("series/cbf/active", (active | active.transpose(0, 2, 1)).sum(axis=2), fnames, "max", colors=fcol,
                interpolation_mode="StepAfter")


def _body_series(run: _Run, add) -> None:
    """Contacts, tracking errors and the body certificate's override (runs with bodies)."""
    for key, path, label in (("contacts_pair_steps", "series/contacts/pairs", "pairs in contact"),
                             ("contacts_floor_steps", "series/contacts/floor", "followers on the floor")):
        if run.array(key) is not None:
            add(path, run.array(key), label, "max", interpolation_mode="StepAfter")
    if run.array("tracking_error") is not None:
        add("series/tracking/error", run.array("tracking_error"), run.fnames, "max", colors=run.fcol)
    if run.array("body_filter_override") is not None:
        add("series/body_filter/override", run.array("body_filter_override"), run.fnames, "max", colors=run.fcol,
            interpolation_mode="StepAfter")


def _log_events(log: _Logger, run: _Run) -> None:
    """The attack onset (a vertical line in each panel, and a text-log entry) and the summary."""
    ta, t = run.attack_start, run.t
    if ta is not None and t[0] <= ta <= t[-1]:
        for panel in PANELS:
            lo, hi = log.ranges.get(panel, (0.0, 1.0))
            # two points at one instant draw a vertical segment; "Off" keeps both when zoomed out
            log.series(f"series/{panel}/attack_onset", [ta, ta], [lo, hi], "attack onset", colors=[_ONSET_COLOR],
                       aggregation_policy="Off")
        log.columns("events", [ta], rr.TextLog.columns(text=[f"attack onset at t = {ta:g} s"], level=["WARN"]))
    rows = "\n".join(f"| {k} | {v if isinstance(v, str) else json.dumps(v, default=str)} |"
                     for k, v in run.summary.items())
    text = f"# saar-mj run\n\n| field | value |\n| --- | --- |\n{rows}\n" if rows else "# saar-mj run\n\n(no summary)\n"
    log.static("summary", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))
