"""Build the MuJoCo scene of a scenario: the arena, one body per agent, shells and sensors.

The arena (``scenes/arena.xml``: floor, lights, cameras) is loaded as an :class:`mujoco.MjSpec`
and every agent's model file from ``assets/`` is attached to it with a per-agent prefix:
followers ``f1/``, ``f2/``, ... (``assets/pointmass.xml`` or ``assets/quadrotor.xml``), leaders
``l1/``, ``l2/``, ... (``assets/leader.xml``, mocap bodies).  Agents are numbered from 1 in the
scene's order.  Each follower body gets a safety shell, a sphere of radius ``d_s / 2`` named
``fK/shell``, so two shells touch exactly when the body centres are closer than ``d_s``.

Contact bits (a pair of geoms is tested when ``contype`` of one and ``conaffinity`` of the other
share a bit):

=================  =======  ===========  ==============================================
geom               contype  conaffinity  collides with
=================  =======  ===========  ==============================================
floor              1        1            body geoms (with force)
body collision     1        1            floor and other bodies' collision geoms (with force)
shell              2        2            other shells (report only)
visual, leaders    0        0            nothing
=================  =======  ===========  ==============================================

and one explicit contact pair (``<pair>``, named ``shell_floor_K``) per shell and the floor.

Shells only report, they never push.  MuJoCo (>= 3.9) creates a contact for ``dist < margin +
gap`` and gives it constraint rows, and so force, only for ``dist < margin`` (both summed over
the two geoms, or the pair's own values).  A shell has ``margin = -2 d_s`` and ``gap = 2 d_s``:
two shells' contact appears in ``mjData.contact`` the moment they overlap (``dist < 0``) and
would need an overlap of ``4 d_s`` to push, while two spheres of diameter ``d_s`` overlap by
``d_s`` at most.  Against the floor, whose overlap has no such bound (a body driven below the
floor), the shell-floor pair has ``margin = -FLOOR_REACH`` and ``gap = FLOOR_REACH`` (1000 km).
The ``contact`` sensors and the contact list also match such inactive contacts.  Physical
pushing would hide the very violations the shells are there to count and would add forces that
the tracking model does not know.  Releases before 3.9 created contacts only for ``dist <
margin``: shells there would never report, and "zero contacts" would hold trivially.  So
:func:`build_spec` first runs :func:`check_shells_report_only` (once per process and d_s): two
overlapping shells and a shell deep below the floor must give exactly one contact each and no
constraint rows, or the build stops with an error naming the installed MuJoCo version.

Follower-follower contacts are those between any geoms of two followers' bodies: shells, and
the bodies' collision geoms, which collide with force (with a d_s below the body size the
bodies would touch before their shells); both are counted for the pair.

Two ways to count the shells' contacts (``[physics] contact_check``), which read the same list:

* ``"sensors"``: ``contact`` sensors (``data="found dist"``, ``num=1``, ``reduce="mindist"``),
  ``pair_i_j`` between the bodies of followers i < j (every geom: shells and collision geoms)
  and ``floor_i`` between follower i's body and the floor; ``found`` (first value) is the number of matching contacts.  Each sensor scans
  ``mjData.contact`` on its own, so the P = N (N - 1) / 2 pair sensors cost little at N = 10
  (about 1 us of a 15 us point-mass step) but make a step 2.6 times slower at N = 100 when no
  shells touch, and 19 times slower when many do (each sensor scans every contact).
* ``"contact-list"``: no sensors; the contacts MuJoCo found (``mjData.ncon``,
  ``mjData.contact.geom``, after the same contype/conaffinity filtering the sensors see) are
  mapped through lookup tables from geom id to follower (``SceneModel.body_owner``) and from
  follower pair to pair number (``pair_index``).  A contact between geoms of two followers'
  bodies counts for their pair, a contact between the floor and any geom of a follower's body
  for that follower, exactly what the sensors match.  A step without contacts costs one integer read.

``"auto"`` (the default) takes the sensors up to ``AUTO_SENSORS_MAX_N`` followers and the
contact list above.  Either way the check depends on the shells' collision bits: shells with
``contype = conaffinity = 0`` produce no contacts, so both report none.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np

from ..errors import EngineError, InputError
from ..scenario import ASSETS_DIR, SCENES_DIR, Scenario

ARENA = SCENES_DIR / "arena.xml"
BODY_MODELS = {"pointmass": ASSETS_DIR / "pointmass.xml", "quadrotor": ASSETS_DIR / "quadrotor.xml"}
LEADER_MODEL = ASSETS_DIR / "leader.xml"

BODY_BIT, SHELL_BIT = 1, 2  # contact bits, see the module docstring
SHELL_RGBA = (0.2, 0.8, 0.3, 0.15)
SHELL_GROUP = 4  # geom group of the shells: hidden unless mjvOption.geomgroup[4] is set
FLOOR_REACH = 1e6  # m: a shell would push against the floor only this far below it

# Contact sensor parameters: intprm = (data fields bit mask, reduce mode, num).
_CONTACT_DATA = (1 << int(mujoco.mjtConDataField.mjCONDATA_FOUND)) | (1 << int(mujoco.mjtConDataField.mjCONDATA_DIST))
_REDUCE_MINDIST = 1

CONTACT_MODES = ("sensors", "contact-list")  # what "auto" resolves to
AUTO_SENSORS_MAX_N = 10  # "auto": pair sensors up to this many followers, the contact list above


def follower_prefix(i: int) -> str:
    """Name prefix of follower ``i`` (0-based index): ``f1/``, ``f2/``, ..."""
    return f"f{i + 1}/"


def leader_prefix(r: int) -> str:
    """Name prefix of leader ``r`` (0-based index): ``l1/``, ``l2/``, ..."""
    return f"l{r + 1}/"


def contact_mode(sc: Scenario, contact_check: str | None = None) -> str:
    """The counting mode, "sensors" or "contact-list", of ``contact_check`` (default: the scene's
    ``physics.contact_check``); "auto" means sensors for at most ``AUTO_SENSORS_MAX_N`` followers."""
    mode = sc.physics.contact_check if contact_check is None else contact_check
    if mode == "auto":
        return "sensors" if sc.N <= AUTO_SENSORS_MAX_N else "contact-list"
    if mode not in CONTACT_MODES:
        raise InputError(f"contact_check: must be one of auto, {', '.join(CONTACT_MODES)}; got {mode!r}")
    return mode


def build_spec(sc: Scenario, body: str, contact_check: str | None = None) -> mujoco.MjSpec:
    """The scene of ``sc`` with followers of type ``body`` ("pointmass" or "quadrotor").

    Bodies start at their initial world positions ``sc.origin + x0`` (followers) and
    ``sc.origin + leaders_x0`` (leaders), so the compiled model's default state is the scene's
    initial state.  The timestep is ``sc.physics.timestep``.  The contact sensors are added
    only when :func:`contact_mode` of ``contact_check`` (default: the scene's) is "sensors".
    The caller may edit the returned spec (tests switch the shells' contact bits off this way)
    before :func:`resolve`.
    """
    if body not in BODY_MODELS:
        raise InputError(f"body: must be one of {', '.join(BODY_MODELS)}; got {body!r}")
    mode = contact_mode(sc, contact_check)
    check_shells_report_only(sc.d_s)
    spec = mujoco.MjSpec.from_file(str(ARENA))
    spec.option.timestep = sc.physics.timestep
    floor = spec.geom("floor")
    floor.contype, floor.conaffinity = BODY_BIT, BODY_BIT
    spec.frame("stage").pos = sc.origin

    for i in range(sc.N):
        child = mujoco.MjSpec.from_file(str(BODY_MODELS[body]))
        frame = spec.worldbody.add_frame(pos=sc.origin + sc.x0[i])
        b = frame.attach_body(child.body(body), follower_prefix(i), "")
        for g in b.geoms:
            if g.contype or g.conaffinity:  # the model's collision geoms
                g.contype, g.conaffinity = BODY_BIT, BODY_BIT
        _add_shell(spec, b, f"{follower_prefix(i)}shell", sc.d_s, f"shell_floor_{i + 1}")

    for r in range(sc.M):
        child = mujoco.MjSpec.from_file(str(LEADER_MODEL))
        frame = spec.worldbody.add_frame(pos=sc.origin + sc.leaders_x0[r])
        frame.attach_body(child.body("leader"), leader_prefix(r), "")

    for i in range(sc.N if mode == "sensors" else 0):
        for j in range(i + 1, sc.N):
            _contact_sensor(spec, f"pair_{i + 1}_{j + 1}", mujoco.mjtObj.mjOBJ_BODY, f"{follower_prefix(i)}{body}",
                            mujoco.mjtObj.mjOBJ_BODY, f"{follower_prefix(j)}{body}")
        _contact_sensor(spec, f"floor_{i + 1}", mujoco.mjtObj.mjOBJ_BODY, f"{follower_prefix(i)}{body}",
                        mujoco.mjtObj.mjOBJ_GEOM, "floor")
    return spec


def _add_shell(spec: mujoco.MjSpec, body, name: str, d_s: float, floor_pair: str,
               margin: float | None = None, gap: float | None = None) -> None:
    """Give ``body`` a report-only shell of diameter ``d_s`` named ``name``, and its explicit
    contact pair ``floor_pair`` with the geom "floor" (see the module docstring).  ``margin``
    and ``gap``, where given, replace both the shell's (-2 d_s, 2 d_s) and the pair's
    (-FLOOR_REACH, FLOOR_REACH): the self-test's failing cases."""
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[d_s / 2, 0, 0], contype=SHELL_BIT,
                  conaffinity=SHELL_BIT, margin=-2 * d_s if margin is None else margin,
                  gap=2 * d_s if gap is None else gap, density=0, group=SHELL_GROUP, rgba=SHELL_RGBA)
    spec.add_pair(name=floor_pair, geomname1=name, geomname2="floor",
                  margin=-FLOOR_REACH if margin is None else margin, gap=FLOOR_REACH if gap is None else gap)


@functools.cache
def check_shells_report_only(d_s: float, margin: float | None = None, gap: float | None = None) -> None:
    """The installed MuJoCo's contact rule as the shells rely on it, on a model of three shells.

    Two shells of diameter ``d_s`` overlapping by half a diameter must give exactly one contact,
    and a shell ``1000 d_s`` below the floor exactly one with the floor, and neither any
    constraint row (so no force).  EngineError otherwise, naming the MuJoCo version.  ``margin``
    and ``gap`` override the shells' values (tests use them to show what a different rule does).
    Cached: it runs once per process and set of arguments.
    """
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 1],
                            contype=BODY_BIT, conaffinity=BODY_BIT)
    for k, pos in enumerate([(0, 0, 2 * d_s), (0, 0.5 * d_s, 2 * d_s), (10 * d_s, 0, -1000 * d_s)]):
        b = spec.worldbody.add_body(name=f"b{k}", pos=pos)
        b.add_freejoint()
        b.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01 * d_s, 0, 0], mass=1.0, contype=0, conaffinity=0)
        _add_shell(spec, b, f"shell{k}", d_s, f"shell_floor_{k}", margin, gap)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    names = sorted(tuple(sorted(model.geom(int(g)).name for g in pair)) for pair in data.contact.geom[:data.ncon])
    expected = [("floor", "shell2"), ("shell0", "shell1")]
    if names != expected or data.nefc != 0:
        raise EngineError(
            f"MuJoCo {mujoco.__version__} does not create the shells' report-only contacts as saar-mj needs "
            f"(a contact for dist < margin + gap, force only for dist < margin; MuJoCo >= 3.9): two overlapping "
            f"shells and a shell below the floor gave the contacts {names or 'none'} with {data.nefc} constraint "
            f"rows, expected {expected} with none.  Install a MuJoCo release in the range pyproject.toml allows.")


def _contact_sensor(spec: mujoco.MjSpec, name: str, type1, name1: str, type2, name2: str) -> None:
    spec.add_sensor(name=name, type=mujoco.mjtSensor.mjSENS_CONTACT, objtype=type1, objname=name1,
                    reftype=type2, refname=name2, intprm=[_CONTACT_DATA, _REDUCE_MINDIST, 1])


@dataclass(frozen=True)
class SceneModel:
    """A compiled scene and the ids of everything the simulation and the recorders touch.

    Placing a recorded state (what the video module does), for follower i and leader r::

        data.qpos[scene.qpos_adr[i]:scene.qpos_adr[i] + 3] = body_pos[k, i]   # world frame, m
        data.qpos[scene.qpos_adr[i] + 3:scene.qpos_adr[i] + 7] = body_quat[k, i]  # w, x, y, z
        data.mocap_pos[scene.leader_mocap[r]] = sc.origin + leaders[k, r]
        mujoco.mj_forward(scene.model, data)

    ``body_pos``/``body_quat`` are :class:`~saar_mj.sim.physics.BodyRun` arrays and ``leaders``
    the reference layer's leader states.  Geom groups: 2 visual, 3 collision, 4 (``SHELL_GROUP``)
    the translucent shells, drawn only with ``mjvOption.geomgroup[4] = 1``.  Cameras (in the
    arena's "stage" frame, at the state origin): "swarm", "close", "top".  Shapes: N followers, M leaders, P = N (N - 1) / 2
    follower pairs (i < j, in the order of ``pairs``), ``nu`` actuators per follower (3 for the
    point mass, 4 for the quadrotor), G geoms.

    The contact-list lookup tables are built in both modes; the sensor addresses are empty
    in "contact-list" mode (the model has no contact sensors then).  The owner tables have
    G + 1 entries, the last one -1, so that an index of -1 maps to "no follower".
    """

    model: mujoco.MjModel
    body: str  # "pointmass" or "quadrotor"
    follower_body: np.ndarray  # [N] body ids
    qpos_adr: np.ndarray  # [N] first qpos index of each follower's free joint (3 position + 4 quaternion)
    qvel_adr: np.ndarray  # [N] first qvel index (3 linear world-frame + 3 angular body-frame)
    leader_mocap: np.ndarray  # [M] mocap ids (rows of mjData.mocap_pos)
    actuators: np.ndarray  # [N, nu] actuator ids, in the model file's order
    pairs: np.ndarray  # [P, 2] follower indices (i, j), i < j
    pair_sensor_adr: np.ndarray  # [P] sensordata index of each pair sensor's ``found`` value
    floor_sensor_adr: np.ndarray  # [N] sensordata index of each floor sensor's ``found`` value
    contact_check: str = "sensors"  # "sensors" or "contact-list": how contacts are counted
    shell_owner: np.ndarray | None = None  # [G + 1] follower index of each shell geom, else -1
    body_owner: np.ndarray | None = None  # [G + 1] follower index of each geom of a follower body, else -1
    floor_geom: int = -1  # geom id of the floor
    pair_index: np.ndarray | None = None  # [N, N] pair number of (i, j) and (j, i) (rows of ``pairs``), -1 for i = j

    @property
    def N(self) -> int:
        return len(self.follower_body)


def resolve(model: mujoco.MjModel, sc: Scenario, body: str) -> SceneModel:
    """Look up, once, the ids of a model compiled from :func:`build_spec` (possibly edited).

    The counting mode is the model's: "sensors" when it has the contact sensors (``floor_1``),
    "contact-list" otherwise.
    """
    def obj_id(kind, name: str) -> int:
        k = mujoco.mj_name2id(model, kind, name)
        if k < 0:
            raise InputError(f"the scene model has no {kind.name[6:].lower()} named {name!r}")
        return k

    N = sc.N
    sensors = N > 0 and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "floor_1") >= 0
    fbody, qpos, qvel, acts, floor_adr = [], [], [], [], []
    shell_owner = np.full(model.ngeom + 1, -1, dtype=np.intp)
    body_owner = np.full(model.ngeom + 1, -1, dtype=np.intp)
    for i in range(N):
        p = follower_prefix(i)
        b = obj_id(mujoco.mjtObj.mjOBJ_BODY, f"{p}{body}")
        fbody.append(b)
        joint = obj_id(mujoco.mjtObj.mjOBJ_JOINT, f"{p}root")
        qpos.append(model.jnt_qposadr[joint])
        qvel.append(model.jnt_dofadr[joint])
        acts.append([a for a in range(model.nu) if model.actuator(a).name.startswith(p)])
        if sensors:
            floor_adr.append(model.sensor_adr[obj_id(mujoco.mjtObj.mjOBJ_SENSOR, f"floor_{i + 1}")])
        shell_owner[obj_id(mujoco.mjtObj.mjOBJ_GEOM, f"{p}shell")] = i
        body_owner[:-1][model.geom_bodyid == b] = i
    pairs = [(i, j) for i in range(N) for j in range(i + 1, N)]
    pair_adr = [model.sensor_adr[obj_id(mujoco.mjtObj.mjOBJ_SENSOR, f"pair_{i + 1}_{j + 1}")] for i, j in pairs] \
        if sensors else []
    pair_index = np.full((N, N), -1, dtype=np.intp)
    for k, (i, j) in enumerate(pairs):
        pair_index[i, j] = pair_index[j, i] = k
    mocap = [model.body_mocapid[obj_id(mujoco.mjtObj.mjOBJ_BODY, f"{leader_prefix(r)}leader")] for r in range(sc.M)]
    fbody, qpos, qvel, mocap, acts, pair_adr, floor_adr = (np.array(v, dtype=int) for v in
                                                           (fbody, qpos, qvel, mocap, acts, pair_adr, floor_adr))
    return SceneModel(model=model, body=body, follower_body=fbody, qpos_adr=qpos, qvel_adr=qvel, leader_mocap=mocap,
                      actuators=acts, pairs=np.array(pairs, dtype=int).reshape(-1, 2), pair_sensor_adr=pair_adr,
                      floor_sensor_adr=floor_adr, contact_check="sensors" if sensors else "contact-list",
                      shell_owner=shell_owner, body_owner=body_owner,
                      floor_geom=obj_id(mujoco.mjtObj.mjOBJ_GEOM, "floor"), pair_index=pair_index)


def build_model(sc: Scenario, body: str, contact_check: str | None = None) -> SceneModel:
    """Compile the scene of ``sc`` with followers of type ``body`` and resolve its ids
    (``contact_check`` as in :func:`build_spec`)."""
    return resolve(build_spec(sc, body, contact_check).compile(), sc, body)


def listed_contacts(scene: SceneModel, geom: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs and followers in contact among the contacts ``geom`` [ncon, 2] (``mjData.contact.geom``).

    Returns ``(pair numbers, follower indices)``: the rows of ``scene.pairs`` whose bodies
    touch (shells or collision geoms), and the followers whose body touches the floor, each
    sorted and without repeats.
    """
    owner = scene.body_owner[geom]
    both = (owner[:, 0] >= 0) & (owner[:, 1] >= 0) & (owner[:, 0] != owner[:, 1])
    pairs = np.unique(scene.pair_index[owner[both, 0], owner[both, 1]]) if both.any() else _NONE
    on_floor = geom == scene.floor_geom
    if not on_floor.any():
        return pairs, _NONE
    other = np.where(on_floor[:, 0], geom[:, 1], np.where(on_floor[:, 1], geom[:, 0], -1))
    who = scene.body_owner[other]
    return pairs, np.unique(who[who >= 0])


_NONE = np.zeros(0, dtype=np.intp)


def contact_counts(scene: SceneModel, data: mujoco.MjData | np.ndarray,
                   mode: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Contacts in one state: ``(pairs [P], floor [N])``, numbers of contacts per pair and follower.

    ``data`` is the ``mjData`` after ``mj_forward`` (or ``mj_step1``); a plain array is taken
    as its ``sensordata``.  ``mode`` (default: the scene's ``contact_check``) picks the sensors'
    ``found`` values or the contact list; the contact list counts each touching pair (follower)
    once, the sensors every matching contact, so compare them as ``> 0``.  "sensors" needs a
    model built with the sensors.
    """
    if isinstance(data, np.ndarray):
        sensordata, mode = data, "sensors"
    else:
        sensordata, mode = data.sensordata, mode or scene.contact_check
    if mode == "sensors":
        if scene.contact_check != "sensors":
            raise InputError("this scene model was built without contact sensors (contact_check = contact-list)")
        return sensordata[scene.pair_sensor_adr], sensordata[scene.floor_sensor_adr]
    pairs, floor = np.zeros(len(scene.pairs), dtype=int), np.zeros(scene.N, dtype=int)
    if data.ncon:
        p, f = listed_contacts(scene, data.contact.geom)
        pairs[p], floor[f] = 1, 1
    return pairs, floor
