"""How far a LIBERO-Spatial episode got: where a failed pick-and-place stops (issue 15 §3).

Every LIBERO-Spatial task picks one black bowl and places it on the plate. The simulator's poses
say which milestone an episode reached, whatever the policy: the gripper came near the bowl, the
bowl left the table (it is held), the held bowl came over the plate, and success. The furthest
milestone names the phase where a failed episode stopped: "none" failed reaching, "reached" failed
the grasp, "held" failed to carry, "over_plate" failed to place.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

MILESTONES = ("none", "reached", "held", "over_plate", "placed")
REACH_M = 0.07
"""The end effector within this of the bowl's origin (bottom centre; the oracle closes on the rim
5-6 cm out; in task 0 the first 20 approach steps already come within 9.5 cm): reached."""
HELD_M = 0.02
"""The bowl this far above where it started: held (a pushed bowl slides; it does not rise)."""
OVER_M = 0.05
"""The held bowl's origin within this of the plate's, horizontally: over the plate."""


class Progress:
    """Tracks one episode; `update` after every env step, `result` at the end. Tasks without a
    bowl and a plate (other suites) get `result() == None`."""

    def __init__(self, env) -> None:
        from oracle import Scene

        try:
            self.scene: Scene | None = Scene.of(env)
        except StopIteration:
            self.scene = None
            return
        self.bowl_start = self.scene.bowl_pos(env)
        self.reach = math.inf
        self.lift = 0.0
        self.over = math.inf

    def update(self, env, obs: dict) -> None:
        if self.scene is None:
            return
        bowl = self.scene.bowl_pos(env)
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        self.reach = min(self.reach, float(np.linalg.norm(eef - bowl)))
        lift = float(bowl[2] - self.bowl_start[2])
        self.lift = max(self.lift, lift)
        if lift > HELD_M:
            plate = self.scene.plate_pos(env)
            self.over = min(self.over, float(np.linalg.norm(bowl[:2] - plate[:2])))

    def result(self, success: bool) -> dict[str, Any] | None:
        if self.scene is None:
            return None
        if success:
            furthest = "placed"
        elif self.over < OVER_M:
            furthest = "over_plate"
        elif self.lift > HELD_M:
            furthest = "held"
        elif self.reach < REACH_M:
            furthest = "reached"
        else:
            furthest = "none"
        return {
            "furthest": furthest,
            "min_eef_to_bowl_m": self.reach,
            "max_bowl_lift_m": self.lift,
            "min_held_bowl_to_plate_xy_m": None if math.isinf(self.over) else self.over,
        }


def check(task_id: int = 0, cuts: tuple[int, ...] = (20, 45, 60, 80, 220)) -> list[str]:
    """The scripted oracle stopped after each of `cuts` steps: the milestones it reached, which
    must follow its own phases (approach, descend, close, lift, carry, lower, release)."""
    import oracle
    import sim

    suite = sim.load_suite("libero_spatial")
    env = sim.make_env(suite.get_task(task_id), 64, 7)
    init = suite.get_task_init_states(task_id)[0]
    reached = []
    try:
        for cut in cuts:
            env.reset()
            tracker: list[Progress] = []

            def observe(_step: int, obs: dict) -> None:
                if not tracker:
                    tracker.append(Progress(env))
                tracker[0].update(env, obs)

            ep = oracle.rollout(env, init, task_id, 0, cut, observe=observe, every=1)
            result = tracker[0].result(ep.success)
            print(f"oracle stopped after {cut} steps ({' '.join(ep.phases)}): {result}", flush=True)
            reached.append(result["furthest"])
    finally:
        env.close()
    return reached


if __name__ == "__main__":
    import sys

    got = check()
    want = ["none", "reached", "held", "over_plate", "placed"]
    if got != want:
        sys.exit(f"milestones {got}, expected {want}")
    print("ok: the milestones follow the oracle's phases")
