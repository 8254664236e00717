"""Why an episode failed, read from the privileged simulator state while it ran.

LIBERO-Spatial scenes hold two identical bowls and only the instruction says which one to move, so a failure
is either the language (the policy went for the other bowl) or the manipulation (right bowl, bad grasp or
place). `OutcomeTracker` follows the goal's object (`on(obj, target)`: obj) and every other object of the
same category (the other bowl) from the first policy observation to the last, using the `<name>_pos`
entries of the privileged observation (world frame, m); at the end the episode adds two facts that need the
simulator: whether the hand still grasps the object (robosuite's `_check_grasp`: both finger pads touch it)
and whether another object of its category now satisfies the goal (`on(other bowl, plate)`, LIBERO's own
predicate).

Classes of a failed episode, tested in this order:

| class               | meaning                                                                                |
|---------------------|----------------------------------------------------------------------------------------|
| `error`             | the episode stopped on an error (policy raised, bad output, worker died)               |
| `timed_out`         | the hand still grasps the object when the step limit ends the episode                  |
| `placed_off_target` | the object was lifted and now rests within `PLACE_RADIUS_M` of the target, not on it   |
| `dropped`           | the object was lifted and now rests farther from the target (fell on the way)          |
| `moved_other`       | the object was never lifted and another object of its category was lifted or moved     |
| `grasped_nothing`   | the object was never lifted and no other object of its category moved                  |
| `unclassified`      | a goal this analysis does not follow (not `pred(obj, target)` over two posed objects)  |

`moved_other` is "language not read"; the four manipulation classes are "manipulation failed". Every episode
(successes too) also records whether another object of the category moved (`other_moved`) and ended on the
target (`other_on_target`): under another task's instruction (`sim_eval/run.py --instruction-shift`) these
say how often the policy followed the instruction it was given.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

LIFT_M = 0.03  # an object counts as lifted once it rose this far above where it started
MOVE_M = 0.03  # ... and as moved once lifted or this far (in xy) from where it started
# a lifted object resting within this xy distance of the target's centre was put down by it: the plate's radius
# (0.067 m) + the bowl's (0.056 m, both from their collision geoms) + 2.5 cm
PLACE_RADIUS_M = 0.15

FAILURE_CLASSES = (
    "error",
    "timed_out",
    "placed_off_target",
    "dropped",
    "moved_other",
    "grasped_nothing",
    "unclassified",
)
LANGUAGE_CLASSES = ("moved_other",)
MANIPULATION_CLASSES = ("timed_out", "placed_off_target", "dropped", "grasped_nothing")


@dataclass
class ObjectTrack:
    """How far one object rose and travelled (in xy) from its start position."""

    start: np.ndarray  # (3,) world position at the first policy observation
    max_rise: float = 0.0  # m, highest z above start.z
    max_shift: float = 0.0  # m, farthest xy distance from start

    def update(self, pos: np.ndarray) -> None:
        self.max_rise = max(self.max_rise, float(pos[2] - self.start[2]))
        self.max_shift = max(self.max_shift, float(np.linalg.norm(pos[:2] - self.start[:2])))

    @property
    def lifted(self) -> bool:
        return self.max_rise > LIFT_M

    @property
    def moved(self) -> bool:
        return self.lifted or self.max_shift > MOVE_M


def _position(privileged: dict[str, Any], name: str) -> np.ndarray:
    key = f"{name}_pos"
    if key not in privileged:
        raise KeyError(f"failure analysis: no {key!r} in the privileged observation")
    return np.asarray(privileged[key], dtype=np.float64)


@dataclass
class OutcomeTracker:
    """The goal object's and its look-alikes' motion over one episode (see the module doc)."""

    goal_object: str  # obj of the goal on(obj, target)
    target: str  # target of the goal
    peers: list[str]  # the other objects of goal_object's category (the other bowl)
    tracks: dict[str, ObjectTrack] = field(default_factory=dict)
    last: dict[str, np.ndarray] = field(default_factory=dict)  # latest position of each tracked object

    @classmethod
    def start(
        cls, goal: list[list[str]], peers: list[str], privileged: dict[str, Any]
    ) -> OutcomeTracker | None:
        """Begin at the first policy observation; `goal` is the BDDL goal state ([['on', obj, target]]).
        None for a goal this analysis does not cover (not one predicate over two objects with known poses,
        e.g. libero_goal's `open(drawer)`): such failures are `unclassified`."""
        if len(goal) != 1 or len(goal[0]) != 3 or any(f"{n}_pos" not in privileged for n in goal[0][1:]):
            return None
        _, obj, target = goal[0]
        tracker = cls(obj, target, sorted(p for p in peers if p != obj))
        for name in (obj, target, *tracker.peers):
            pos = _position(privileged, name)
            tracker.tracks[name] = ObjectTrack(pos.copy())
            tracker.last[name] = pos.copy()
        return tracker

    def update(self, privileged: dict[str, Any]) -> None:
        """One policy observation later."""
        for name, track in self.tracks.items():
            pos = _position(privileged, name)
            track.update(pos)
            self.last[name] = pos.copy()

    def outcome(
        self, success: bool, error: str | None, held: bool, peers_on_target: list[str]
    ) -> dict[str, Any]:
        """The episode's record: `failure` (a FAILURE_CLASSES name, None on success) and the facts behind it.

        `held`: the hand grasps the goal object now; `peers_on_target`: peers for which on(peer, target) holds.
        """
        obj = self.tracks[self.goal_object]
        offset = self.last[self.goal_object][:2] - self.last[self.target][:2]
        moved = [p for p in self.peers if self.tracks[p].moved]
        return {
            "failure": None if success else classify(obj, float(np.linalg.norm(offset)), held, moved, error),
            "object": self.goal_object,
            "object_lifted": obj.lifted,
            "object_max_rise": round(obj.max_rise, 4),
            "object_target_distance": round(float(np.linalg.norm(offset)), 4),
            "held_at_end": bool(held),
            "other_moved": moved,
            "other_on_target": sorted(peers_on_target),
        }


def classify(
    obj: ObjectTrack, target_distance: float, held: bool, moved_peers: list[str], error: str | None
) -> str:
    """The failure class of an episode that did not succeed (the table of the module doc)."""
    if error:
        return "error"
    if held:
        return "timed_out"
    if obj.lifted:
        return "placed_off_target" if target_distance <= PLACE_RADIUS_M else "dropped"
    return "moved_other" if moved_peers else "grasped_nothing"


def peers_of(env, obj: str) -> list[str]:
    """The objects of a LIBERO env with the same category as `obj` (the other bowl), `obj` excluded."""
    if obj not in env.objects_dict:
        return []
    category = env.objects_dict[obj].category_name
    return sorted(n for n, o in env.objects_dict.items() if n != obj and o.category_name == category)


def final_facts(env, tracker: OutcomeTracker) -> tuple[bool, list[str]]:
    """(the hand grasps the goal object, peers now on the target) from the simulator state of `env`."""
    held = bool(env._check_grasp(env.robots[0].gripper, env.objects_dict[tracker.goal_object]))
    on_target = [p for p in tracker.peers if env._eval_predicate(["on", p, tracker.target])]
    return held, on_target
