"""Task families, their splits, and the registry that names them.

A task is a frozen `TaskSpec`: a scene, a motion distribution, a goal (pick or place), an
optional grounding (which attribute names the target), a timeout in 25 Hz ticks and the
visual distribution. `TASKS` maps "family/split" to its spec; `make_task(family, split)` looks
one up and raises `TaskNotFoundError` naming the known ones.

Families and the DOM dimension each covers (reference/dom-rtc-eval.md, Part C.5):

| family            | DOM dimension           | what moves                                        |
| ----------------- | ----------------------- | ------------------------------------------------- |
| intercept_pick    | Closed-loop Reactivity  | one ball launched at 0.15-0.45 m/s, slowing       |
| adapt_pick        | Dynamic Adaptation      | turns, stop-and-go, curved paths, rim bounces;    |
|                   |                         | a static distractor                               |
| catch_place       | (place base task)       | a moving ball to be put into the bin              |
| sequential_place  | Long-horizon Sequencing | two moving balls, both into the bin               |
| grounded_visual   | Visual Understanding    | ball, cube, capsule; target named by colour/shape |
| grounded_spatial  | Spatial Reasoning       | three alike balls; leftmost/rightmost/near/far    |
| grounded_motion   | Motion Perception       | three alike balls; still/fastest/slowest/left/right|
| disturbed_pick    | Disturbance Robustness  | random kicks every ~0.75 s while on the table     |
| conveyor_pick     | (conveyor motion, M8)   | a cube riding a belt at 0.1-0.25 m/s              |

Splits: `train`, `val`, `test` share a distribution and differ by seed stream (see `env.py`);
`visual_ood` (Visual Generalization: held-out palette, light outside the training range, camera
jitter, other table colour) exists for intercept_pick, catch_place and grounded_visual;
`motion_ood` (Motion Generalization: 0.45-0.75 m/s launches plus curved paths) for
intercept_pick, adapt_pick and catch_place.
"""

from __future__ import annotations

import dataclasses
import math

from ravel_jax.envs.scene import ObjectSpec, SceneSpec
from ravel_jax.errors import TaskNotFoundError

BALL = ObjectSpec("sphere", (0.03,))
CUBE = ObjectSpec("box", (0.024, 0.024, 0.024))
CAPSULE = ObjectSpec("capsule", (0.022, 0.035))

TRAIN_PALETTE = (
    ("red", (0.85, 0.15, 0.12)),
    ("green", (0.15, 0.7, 0.2)),
    ("blue", (0.15, 0.3, 0.9)),
    ("yellow", (0.92, 0.85, 0.15)),
    ("purple", (0.55, 0.2, 0.75)),
    ("orange", (0.95, 0.5, 0.1)),
)
HELDOUT_PALETTE = (
    ("cyan", (0.1, 0.85, 0.85)),
    ("pink", (0.95, 0.5, 0.7)),
    ("white", (0.95, 0.95, 0.95)),
    ("brown", (0.45, 0.28, 0.12)),
)
SHAPE_WORDS = {"sphere": "ball", "box": "cube", "capsule": "capsule"}

SPLITS = ("train", "val", "test", "visual_ood", "motion_ood")
SEED_SPLITS = ("train", "val", "test")


@dataclasses.dataclass(frozen=True)
class MotionSpec:
    """Distribution of motion profiles (see motion.py). Ranges are (lo, hi), sampled uniformly.

    `profiles` lists the profiles an episode draws from, uniformly: "straight" (speed decay
    only), "turn" (one heading change of |turn_angle| at turn_time), "stop_go", "curve"
    (constant turn rate of |turn_rate|). Signs of turns and curves are random.
    """

    speed: tuple[float, float] = (0.15, 0.45)
    decay: tuple[float, float] = (0.0, 0.0)
    profiles: tuple[str, ...] = ("straight",)
    turn_time: tuple[float, float] = (0.8, 2.5)
    turn_angle: tuple[float, float] = (math.pi / 4, 3 * math.pi / 4)
    turn_rate: tuple[float, float] = (0.3, 1.0)
    go_time: tuple[float, float] = (0.5, 1.2)
    stop_time: tuple[float, float] = (0.3, 1.0)
    kick_interval: float = math.inf
    kick_dv: tuple[float, float] = (0.05, 0.2)
    belt_speed: tuple[float, float] = (0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class VisualSpec:
    """Colour and lighting distribution for the cameras (ranges (lo, hi))."""

    palette: tuple[tuple[str, tuple[float, float, float]], ...] = TRAIN_PALETTE
    light_elevation: tuple[float, float] = (0.9, 1.3)  # radians above the horizon
    light_intensity: tuple[float, float] = (0.75, 1.0)
    ambient: tuple[float, float] = (0.3, 0.4)
    colour_jitter: float = 0.05
    table_rgb: tuple[float, float, float] = (0.55, 0.5, 0.45)
    camera_jitter: float = 0.0  # metres, uniform per axis, scene camera only


HELDOUT_VISUAL = VisualSpec(
    palette=HELDOUT_PALETTE,
    light_elevation=(0.45, 0.7),
    light_intensity=(1.05, 1.3),
    ambient=(0.15, 0.25),
    colour_jitter=0.08,
    table_rgb=(0.3, 0.35, 0.45),
    camera_jitter=0.02,
)


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """One task: a family in one split.

    goal: "pick" (lift the target and bring it to the retract pose) or "place" (put every
    target into the bin). grounding: None, "visual", "spatial" or "motion" (how the
    instruction names the target among look-alikes). `targets` is the number of objects that
    must be handled (1, or all objects for sequential placing); object slot 0 is the target
    unless grounding chooses one. Distractors move only if `distractors_move`.
    """

    family: str
    split: str
    dimension: str
    scene: SceneSpec
    goal: str
    timeout: int
    motion: MotionSpec
    visual: VisualSpec = VisualSpec()
    grounding: str | None = None
    all_targets: bool = False
    distractors_move: bool = True

    @property
    def name(self) -> str:
        return f"{self.family}/{self.split}"

    @property
    def n_objects(self) -> int:
        return len(self.scene.objects)


_MOTION_OOD = dict(speed=(0.45, 0.75), profiles=("straight", "curve"), decay=(0.1, 0.3))

_FAMILIES = (
    TaskSpec(
        family="intercept_pick", split="train", dimension="closed_loop_reactivity",
        scene=SceneSpec((BALL,)), goal="pick", timeout=250,
        motion=MotionSpec(speed=(0.15, 0.45), decay=(0.0, 0.3)),
    ),
    TaskSpec(
        family="adapt_pick", split="train", dimension="dynamic_adaptation",
        scene=SceneSpec((BALL, CAPSULE)), goal="pick", timeout=250,
        motion=MotionSpec(speed=(0.15, 0.4), profiles=("turn", "stop_go", "curve")),
        distractors_move=False,
    ),
    TaskSpec(
        family="catch_place", split="train", dimension="place",
        scene=SceneSpec((BALL,), bin=True), goal="place", timeout=300,
        motion=MotionSpec(speed=(0.15, 0.4), decay=(0.0, 0.3)),
    ),
    TaskSpec(
        family="sequential_place", split="train", dimension="long_horizon_sequencing",
        scene=SceneSpec((BALL, BALL), bin=True), goal="place", timeout=500,
        motion=MotionSpec(speed=(0.1, 0.3), decay=(0.0, 0.3)), all_targets=True,
    ),
    TaskSpec(
        family="grounded_visual", split="train", dimension="visual_understanding",
        scene=SceneSpec((BALL, CUBE, CAPSULE)), goal="pick", timeout=250,
        motion=MotionSpec(speed=(0.08, 0.25)), grounding="visual",
    ),
    TaskSpec(
        family="grounded_spatial", split="train", dimension="spatial_reasoning",
        scene=SceneSpec((BALL, BALL, BALL)), goal="pick", timeout=250,
        motion=MotionSpec(speed=(0.05, 0.15)), grounding="spatial",
    ),
    TaskSpec(
        family="grounded_motion", split="train", dimension="motion_perception",
        scene=SceneSpec((BALL, BALL, BALL)), goal="pick", timeout=250,
        motion=MotionSpec(speed=(0.08, 0.3)), grounding="motion",
    ),
    TaskSpec(
        family="disturbed_pick", split="train", dimension="disturbance_robustness",
        scene=SceneSpec((BALL,)), goal="pick", timeout=250,
        motion=MotionSpec(speed=(0.1, 0.3), kick_interval=0.75),
    ),
    TaskSpec(
        family="conveyor_pick", split="train", dimension="conveyor",
        scene=SceneSpec((CUBE,), belt=True), goal="pick", timeout=250,
        motion=MotionSpec(speed=(0.0, 0.0), belt_speed=(0.1, 0.25)),
    ),
)

FAMILIES = tuple(t.family for t in _FAMILIES)
VISUAL_OOD_FAMILIES = ("intercept_pick", "catch_place", "grounded_visual")
MOTION_OOD_FAMILIES = ("intercept_pick", "adapt_pick", "catch_place")


def _registry() -> dict[str, TaskSpec]:
    tasks = {}
    for base in _FAMILIES:
        for split in SEED_SPLITS:
            tasks[f"{base.family}/{split}"] = dataclasses.replace(base, split=split)
        if base.family in VISUAL_OOD_FAMILIES:
            tasks[f"{base.family}/visual_ood"] = dataclasses.replace(
                base, split="visual_ood", visual=HELDOUT_VISUAL
            )
        if base.family in MOTION_OOD_FAMILIES:
            tasks[f"{base.family}/motion_ood"] = dataclasses.replace(
                base, split="motion_ood", motion=dataclasses.replace(base.motion, **_MOTION_OOD)
            )
    return tasks


TASKS: dict[str, TaskSpec] = _registry()


def make_task(family: str, split: str = "train") -> TaskSpec:
    """The registered TaskSpec for `family` in `split`."""
    name = f"{family}/{split}"
    if name not in TASKS:
        raise TaskNotFoundError(f"task {name!r} is not registered; known tasks: {sorted(TASKS)}")
    return TASKS[name]
