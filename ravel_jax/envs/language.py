"""Language instructions, built on the host from an episode's referring-expression codes.

DOM-style templates: a verb from a fixed list, the target's description built only from an
attribute unique to it (see sampling.py for the codes), and for place tasks a phrase for the
bin. The verb is chosen by the episode's seed-derived target/colour codes, so one episode
always gets the same sentence.
"""

from __future__ import annotations

import numpy as np

from ravel_jax.envs.sampling import MOTION_REFS, SPATIAL_REFS, Episode
from ravel_jax.envs.tasks import SHAPE_WORDS, TaskSpec

PICK_VERBS = ("pick up", "grasp", "catch", "grab", "get hold of")
PLACE_PHRASES = ("and put it in the bin", "and place it in the bin", "and deposit it in the bin")
SPATIAL_WORDS = {
    "leftmost": "the leftmost {}", "rightmost": "the rightmost {}",
    "nearest": "the {} nearest to you", "farthest": "the {} farthest from you",
}
MOTION_WORDS = {
    "stationary": "the {} that is standing still", "fastest": "the fastest {}",
    "slowest": "the slowest {}", "left": "the {} moving to your left",
    "right": "the {} moving to your right",
}


def instruction(task: TaskSpec, episode: Episode) -> str:
    """The instruction for one (unbatched) episode of `task`, as a Python string."""
    target = int(np.asarray(episode.target))
    ref = int(np.asarray(episode.ref_kind))
    colour_ids = np.asarray(episode.colour_id)
    verb = PICK_VERBS[int(colour_ids.sum() + target) % len(PICK_VERBS)]
    colour = task.visual.palette[int(colour_ids[target])][0]
    shape = SHAPE_WORDS[task.scene.objects[target].shape]
    if task.all_targets:
        noun = "all the balls" if task.n_objects > 1 else f"the {shape}"
        return f"{verb} {noun} one by one and put them in the bin"
    if task.grounding == "visual":
        noun = (f"the {colour} object", f"the {shape}", f"the {colour} {shape}")[ref]
    elif task.grounding == "spatial":
        noun = SPATIAL_WORDS[SPATIAL_REFS[ref]].format(shape)
    elif task.grounding == "motion":
        noun = MOTION_WORDS[MOTION_REFS[ref]].format(shape)
    else:
        noun = f"the {colour} {shape}"
    if task.goal == "place":
        return f"{verb} {noun} {PLACE_PHRASES[target % len(PLACE_PHRASES)]}"
    return f"{verb} {noun}"
