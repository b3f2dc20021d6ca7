"""MJCF scenes built from primitive geometry: a table, a floating parallel-jaw gripper, objects.

World frame: metres, z up, the table top is the plane z = 0 spanning |x| <= 0.6, |y| <= 0.4.
The robot stands at the y = -0.4 edge facing +y; "left" in robot terms is -x, "forward" is +y.

The gripper is a floating Cartesian hand: slide joints x, y, z, a yaw hinge, and two finger
slides. Its joint origin is the grasp point (between the finger pads, halfway up the fingers),
so `qpos[gripper x, y, z]` is the grasp point in world coordinates. Position actuators drive
x, y, z, yaw and each finger; gravity is compensated on the gripper bodies.

Objects are free bodies (sphere, box or capsule lying along its body x axis). Collisions are
explicit `<pair>`s only (MJX has no broadphase): object-table, object-fingers, object-palm,
object-object, object-bin walls and object-belt. Object-table friction is low (objects glide
and their motion is set by a velocity servo, see `motion.py`); finger friction is high.

Optional parts: an open bin of four thin walls standing on the table (place tasks), and a
conveyor belt (a thin slab on an x slide joint driven by a velocity actuator).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from ravel_jax.errors import SceneError

TABLE_HALF = (0.6, 0.4)
RETRACT_POS = (0.0, -0.3, 0.25)
GRIPPER_RANGE = ((-0.55, 0.55), (-0.45, 0.45), (0.0, 0.45))
FINGER_OPEN = 0.045
FINGER_HALF = (0.008, 0.025, 0.03)
FINGER_Z = 0.01
PALM_HALF = (0.055, 0.03, 0.01)
PALM_Z = 0.05
BIN_CENTER = (0.32, -0.2)
BIN_INNER_HALF = 0.085
BIN_WALL_HEIGHT = 0.06
BIN_WALL_THICK = 0.006
BELT_Y = 0.08
BELT_HALF = (1.8, 0.08, 0.004)
OBJECT_MASS = 0.05
SHAPES = ("sphere", "box", "capsule")
SIM_DT = 0.005
N_SUBSTEPS = 8
CONTROL_DT = SIM_DT * N_SUBSTEPS
SCENE_CAMERA = "scene"
WRIST_CAMERA = "wrist"
CAMERAS = (SCENE_CAMERA, WRIST_CAMERA)


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One object slot. `size` is MuJoCo's: sphere (r,), box (hx, hy, hz), capsule (r, half_len)."""

    shape: str
    size: tuple[float, ...]

    def __post_init__(self):
        expected = {"sphere": 1, "box": 3, "capsule": 2}
        if self.shape not in expected:
            raise SceneError(f"object shape {self.shape!r}: expected one of {SHAPES}")
        if len(self.size) != expected[self.shape]:
            raise SceneError(
                f"object {self.shape} size {self.size}: expected {expected[self.shape]} numbers"
            )

    @property
    def rest_height(self) -> float:
        """Height of the centre above the surface it rests on (capsules lie on their side)."""
        return self.size[2] if self.shape == "box" else self.size[0]


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """What a task's scene holds: object slots in order, and whether there is a bin or a belt."""

    objects: tuple[ObjectSpec, ...]
    bin: bool = False
    belt: bool = False


@dataclasses.dataclass(frozen=True)
class Scene:
    """A compiled scene and the indices the env, renderer and expert need (all numpy ints).

    `object_qpos[i]` is the qpos address of object i's free joint (7 numbers: xyz, quat wxyz),
    `object_qvel[i]` its qvel address (6 numbers: linear, angular), `object_geom[i]` its geom id.
    `gripper_qpos` holds the qpos addresses of (x, y, z, yaw, finger_a, finger_b).
    """

    spec: SceneSpec
    xml: str
    mj_model: mujoco.MjModel
    object_body: np.ndarray
    object_qpos: np.ndarray
    object_qvel: np.ndarray
    object_geom: np.ndarray
    gripper_qpos: np.ndarray
    gripper_qvel: np.ndarray
    finger_geom: np.ndarray
    belt_qvel: int
    camera_ids: np.ndarray
    surface_height: float

    @property
    def n_objects(self) -> int:
        return len(self.spec.objects)


def _look_at_xyaxes(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF `xyaxes` for a camera at `eye` looking at `target` (cameras look along their -z)."""
    back = eye - target
    back = back / np.linalg.norm(back)
    x_axis = np.cross(np.asarray(up), back)
    x_axis = x_axis / np.linalg.norm(x_axis)
    y_axis = np.cross(back, x_axis)
    return " ".join(f"{v:.6f}" for v in (*x_axis, *y_axis))


def _fmt(values) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _object_xml(index: int, obj: ObjectSpec) -> str:
    park = (-0.45 + 0.3 * index, 0.3, obj.rest_height + 0.001)
    size = _fmt(obj.size)
    euler = ' euler="0 1.5707963 0"' if obj.shape == "capsule" else ""
    return (
        f'<body name="obj{index}" pos="{_fmt(park)}"><freejoint name="obj{index}"/>'
        f'<geom name="obj{index}" type="{obj.shape}" size="{size}" mass="{OBJECT_MASS}"{euler}'
        f' rgba="0.8 0.2 0.2 1"/></body>'
    )


def _bin_xml() -> str:
    cx, cy = BIN_CENTER
    half_z = BIN_WALL_HEIGHT / 2
    reach = BIN_INNER_HALF + BIN_WALL_THICK
    walls = [
        ("bin_n", (cx, cy + reach, half_z), (reach + BIN_WALL_THICK, BIN_WALL_THICK, half_z)),
        ("bin_s", (cx, cy - reach, half_z), (reach + BIN_WALL_THICK, BIN_WALL_THICK, half_z)),
        ("bin_e", (cx + reach, cy, half_z), (BIN_WALL_THICK, BIN_INNER_HALF, half_z)),
        ("bin_w", (cx - reach, cy, half_z), (BIN_WALL_THICK, BIN_INNER_HALF, half_z)),
    ]
    return "".join(
        f'<geom name="{n}" type="box" pos="{_fmt(p)}" size="{_fmt(s)}" rgba="0.35 0.3 0.25 1"/>'
        for n, p, s in walls
    )


def _belt_xml() -> str:
    return (
        f'<body name="belt" pos="0 {BELT_Y} {BELT_HALF[2]}">'
        '<joint name="belt" type="slide" axis="1 0 0" damping="0"/>'
        f'<geom name="belt" type="box" size="{_fmt(BELT_HALF)}" mass="5" rgba="0.15 0.15 0.17 1"/>'
        "</body>"
    )


def _gripper_xml() -> str:
    wrist_eye = np.array([0.0, -0.1, 0.065])
    wrist_xyaxes = _look_at_xyaxes(wrist_eye, np.array([0.0, 0.03, -0.03]))
    lo = [r[0] for r in GRIPPER_RANGE]
    hi = [r[1] for r in GRIPPER_RANGE]
    fingers = "".join(
        f'<body name="finger_{s}" pos="0 0 {FINGER_Z}" gravcomp="1">'
        f'<joint name="finger_{s}" type="slide" axis="{sign} 0 0" range="0 {FINGER_OPEN}"'
        ' armature="0.01" damping="2"/>'
        f'<geom name="finger_{s}" type="box" pos="{sign * FINGER_HALF[0]} 0 0"'
        f' size="{_fmt(FINGER_HALF)}" mass="0.03" rgba="0.25 0.25 0.3 1"/></body>'
        for s, sign in (("a", 1), ("b", -1))
    )
    return (
        '<body name="gripper" pos="0 0 0" gravcomp="1">'
        f'<joint name="gx" type="slide" axis="1 0 0" range="{lo[0]} {hi[0]}" armature="0.05"/>'
        f'<joint name="gy" type="slide" axis="0 1 0" range="{lo[1]} {hi[1]}" armature="0.05"/>'
        f'<joint name="gz" type="slide" axis="0 0 1" range="{lo[2]} {hi[2]}" armature="0.05"/>'
        '<joint name="gyaw" type="hinge" axis="0 0 1" range="-3.2 3.2" armature="0.005"/>'
        f'<geom name="palm" type="box" pos="0 0 {PALM_Z}" size="{_fmt(PALM_HALF)}" mass="0.4"'
        ' rgba="0.3 0.3 0.35 1"/>'
        f'<camera name="{WRIST_CAMERA}" pos="{_fmt(wrist_eye)}" xyaxes="{wrist_xyaxes}" fovy="80"/>'
        f"{fingers}</body>"
    )


def _contact_xml(spec: SceneSpec) -> str:
    pairs = []
    finger = 'friction="2 2 0.005 0.0001 0.0001" solref="0.01 1"'
    for i in range(len(spec.objects)):
        pairs.append(f'<pair geom1="table" geom2="obj{i}" friction="0.05 0.05 0.005 0.0001 0.0001"/>')
        pairs += [f'<pair geom1="finger_{s}" geom2="obj{i}" {finger}/>' for s in "ab"]
        pairs.append(f'<pair geom1="palm" geom2="obj{i}"/>')
        for j in range(i + 1, len(spec.objects)):
            pairs.append(f'<pair geom1="obj{i}" geom2="obj{j}" friction="0.3 0.3 0.005 0.0001 0.0001"/>')
        if spec.bin:
            pairs += [f'<pair geom1="bin_{w}" geom2="obj{i}" friction="0.3 0.3 0.005 0.0001 0.0001"/>'
                      for w in "nsew"]
        if spec.belt:
            pairs.append(f'<pair geom1="belt" geom2="obj{i}" friction="1.5 1.5 0.005 0.0001 0.0001"/>')
    return "<contact>" + "".join(pairs) + "</contact>"


def scene_xml(spec: SceneSpec) -> str:
    """The MJCF text of `spec` (see the module docstring for frames and conventions)."""
    if not spec.objects:
        raise SceneError("SceneSpec.objects is empty: a scene needs at least one object")
    scene_eye = np.array([0.0, 0.85, 0.7])
    scene_xyaxes = _look_at_xyaxes(scene_eye, np.array([0.0, -0.08, 0.0]))
    objects = "".join(_object_xml(i, obj) for i, obj in enumerate(spec.objects))
    belt_act = '<velocity name="belt" joint="belt" kv="400"/>' if spec.belt else ""
    return f"""<mujoco model="ravel_dynamic">
<compiler angle="radian"/>
<option timestep="{SIM_DT}" iterations="4" ls_iterations="8" integrator="implicitfast"
        cone="elliptic" solver="Newton"><flag eulerdamp="disable"/></option>
<default><geom contype="0" conaffinity="0" condim="3"/></default>
<worldbody>
<light name="sun" pos="0 0 2" dir="0.3 0.4 -1" directional="true"/>
<geom name="table" type="plane" size="{TABLE_HALF[0]} {TABLE_HALF[1]} 0.05" rgba="0.55 0.5 0.45 1"/>
<camera name="{SCENE_CAMERA}" pos="{_fmt(scene_eye)}" xyaxes="{scene_xyaxes}" fovy="60"/>
{_bin_xml() if spec.bin else ""}
{_belt_xml() if spec.belt else ""}
{_gripper_xml()}
{objects}
</worldbody>
{_contact_xml(spec)}
<actuator>
<position name="gx" joint="gx" kp="2000" kv="80"/>
<position name="gy" joint="gy" kp="2000" kv="80"/>
<position name="gz" joint="gz" kp="2000" kv="80"/>
<position name="gyaw" joint="gyaw" kp="3" kv="0.15"/>
<position name="finger_a" joint="finger_a" kp="300" forcerange="-15 15"/>
<position name="finger_b" joint="finger_b" kp="300" forcerange="-15 15"/>
{belt_act}
</actuator>
</mujoco>"""


def build_scene(spec: SceneSpec) -> Scene:
    """Compile `spec` into a MuJoCo model and collect the indices the env needs."""
    xml = scene_xml(spec)
    model = mujoco.MjModel.from_xml_string(xml)

    def joint(name: str) -> int:
        return model.joint(name).id

    n = len(spec.objects)
    object_joint = [joint(f"obj{i}") for i in range(n)]
    gripper_joint = [joint(j) for j in ("gx", "gy", "gz", "gyaw", "finger_a", "finger_b")]
    return Scene(
        spec=spec,
        xml=xml,
        mj_model=model,
        object_body=np.array([model.body(f"obj{i}").id for i in range(n)]),
        object_qpos=np.array([model.jnt_qposadr[j] for j in object_joint]),
        object_qvel=np.array([model.jnt_dofadr[j] for j in object_joint]),
        object_geom=np.array([model.geom(f"obj{i}").id for i in range(n)]),
        gripper_qpos=np.array([model.jnt_qposadr[j] for j in gripper_joint]),
        gripper_qvel=np.array([model.jnt_dofadr[j] for j in gripper_joint]),
        finger_geom=np.array([model.geom(f"finger_{s}").id for s in "ab"]),
        belt_qvel=int(model.jnt_dofadr[joint("belt")]) if spec.belt else -1,
        camera_ids=np.array([model.camera(c).id for c in CAMERAS]),
        surface_height=2 * BELT_HALF[2] if spec.belt else 0.0,
    )
