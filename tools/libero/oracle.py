"""A scripted pick-and-place oracle for LIBERO-Spatial ("pick up the black bowl ... and place it
on the plate"), driven by privileged object poses from the simulator.

The oracle is a waypoint follower over LIBERO's own action space (7 values in [-1, 1]: the OSC
controller's delta eef position, scaled by 5 cm, delta orientation, scaled by 0.5 rad, and the
gripper, -1 open / +1 closed). Phases: approach (across, high enough to clear everything on the
way, turning the gripper to the grasp's yaw), pre-grasp above the rim, descend, close the gripper
on the rim, lift, carry above the plate, lower, release, retreat; a bowl that slips out is tried
once more. The gripper keeps the orientation it has after the settle steps (pointing down),
turned about the vertical by the grasp's yaw; positions are tracked with a saturated
proportional law, re-aimed every step from the live poses.

`python oracle.py survey` runs episodes physics only (no rendering; a few seconds each) and
reports the success per task (--record DIR also saves what a policy would be shown every 5 steps,
for `strata eval cache-stats`); `lerobot_dataset.py` writes successful episodes as a LeRobot
dataset.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

sys.dont_write_bytecode = True  # no __pycache__ beside the tools in the repository

import sim  # sets MUJOCO_GL before anything imports mujoco

import numpy as np  # noqa: E402

POS_SCALE = 0.05
"""Metres per unit of position action (robosuite OSC_POSE output_max)."""
ROT_SCALE = 0.5
"""Radians per unit of rotation action."""
OPEN, CLOSED = -1.0, 1.0


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion in (x, y, z, w) order."""
    x, y, z, w = (float(v) for v in quat)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_axis_angle(r: np.ndarray) -> np.ndarray:
    """Axis * angle of a rotation matrix (angle in [0, pi])."""
    cos = max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0))
    angle = math.acos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-9:  # angle close to pi: the axis is the dominant column of R + I
        m = (r + np.eye(3)) / 2.0
        axis = m[:, int(np.argmax(np.diag(m)))]
        norm = np.linalg.norm(axis)
    return axis / norm * angle


def gripper_footprint(xy: np.ndarray, yaw: float) -> list[tuple[np.ndarray, float]]:
    """Points under the open Panda gripper at gripper-site position `xy` and `yaw` (0: fingers
    closing along world y, as after LIBERO's reset), each with how far that part reaches below the
    site (positive) or stays above it (negative): the fingers reach 1 cm below the site and span
    4-6.5 cm to either side along the finger axis; the hand is 3 cm above the site, 20 cm along
    the finger axis and 7 cm across (from the robosuite Panda gripper's collision meshes)."""
    along = np.array([-math.sin(yaw), math.cos(yaw)])
    across = np.array([along[1], -along[0]])
    # Dense enough (<= 1.5 cm apart) not to miss a drawer's front panel or a handle bar.
    fingers = np.concatenate([np.linspace(-0.068, -0.036, 5), np.linspace(0.036, 0.068, 5)])
    points = [(xy[:2] + a * along + b * across, 0.01) for a in fingers for b in np.linspace(-0.012, 0.014, 3)]
    points += [(xy[:2] + a * along + b * across, -0.03)
               for a in np.linspace(-0.102, 0.106, 15) for b in np.linspace(-0.03, 0.04, 6)]
    return points


@dataclass
class Scene:
    """What the oracle reads from the simulator: the target bowl, the plate and everything else."""

    bowl: str
    plate: str
    bowl_body: int
    plate_body: int
    other_bodies: list[int]
    """Every other object and fixture (the grasp side keeps clear of them)."""

    @staticmethod
    def of(env) -> "Scene":
        e = env.env
        names = list(e.obj_of_interest)
        bowl = next(n for n in names if "bowl" in n)
        plate = next(n for n in names if "plate" in n)
        model = e.sim.model
        body = lambda obj: model.body_name2id(obj.root_body)  # noqa: E731
        others = [body(o) for n, o in e.objects_dict.items() if n not in (bowl, plate)]
        others += [body(o) for n, o in getattr(e, "fixtures_dict", {}).items() if "table" not in n]
        return Scene(bowl, plate, body(e.objects_dict[bowl]), body(e.objects_dict[plate]), others)

    def bowl_pos(self, env) -> np.ndarray:
        return np.array(env.env.sim.data.body_xpos[self.bowl_body])

    def plate_pos(self, env) -> np.ndarray:
        return np.array(env.env.sim.data.body_xpos[self.plate_body])

    def rim(self, env) -> tuple[float, float]:
        """(radius, top): horizontal distance from the bowl's origin to its rim wall, and the rim's
        top above the origin, from the bowl's collision boxes as they lie now."""
        model, data = env.env.sim.model, env.env.sim.data
        centre = data.body_xpos[self.bowl_body]
        radius, top = 0.0, 0.0
        for g in range(model.ngeom):
            if model.geom_bodyid[g] != self.bowl_body or model.geom_contype[g] == 0:
                continue
            p = data.geom_xpos[g]
            radius = max(radius, float(np.hypot(p[0] - centre[0], p[1] - centre[1])))
            top = max(top, float(p[2] + model.geom_size[g].max() - centre[2]))
        return radius, top

    def surface_below(self, env, x: float, y: float, z: float) -> float:
        """Height of the first surface below (x, y, z), ignoring the bowl and the robot itself."""
        import mujoco

        model, data = env.env.sim.model._model, env.env.sim.data._data
        geom = np.array([-1], dtype=np.int32)
        down = np.array([0.0, 0.0, -1.0])
        while True:
            dist = mujoco.mj_ray(model, data, np.array([x, y, z]), down, None, 1, self.bowl_body, geom)
            if dist < 0:
                return -np.inf
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(geom[0])) or ""
            z -= dist
            if not name.startswith(("robot0_", "gripper0_", "mount0_")):
                return z
            z -= 1e-4

    def clearance_needed(self, env, xy: np.ndarray, yaw: float) -> float:
        """The lowest gripper-site height at (xy, yaw) where the open fingers and the hand touch
        nothing below them (ray casts over the Panda gripper's footprint)."""
        need = -np.inf
        for q, reach in gripper_footprint(xy, yaw):
            need = max(need, self.surface_below(env, q[0], q[1], 1.8) + reach)
        return need

    def transit_height(self, env, start: np.ndarray, end: np.ndarray, yaws: tuple[float, ...]) -> float:
        """The lowest gripper-site height at which the gripper can move straight from `start` to
        `end` (xy) without touching anything, turning from yaws[0] to yaws[-1] early on."""
        need = -np.inf
        for k in range(21):
            p = start[:2] + (end[:2] - start[:2]) * (k / 20)
            # The gripper turns to its final yaw within the first few steps.
            for yaw in (yaws if k < 5 else yaws[-1:]):
                need = max(need, self.clearance_needed(env, p, yaw))
        return need

    def plan_grasp(self, env, depth: float) -> tuple[np.ndarray, float]:
        """Where and how to grip the rim: a point on the rim wall below its top, and the
        gripper's yaw (radians about world z, relative to its starting orientation) that puts
        the fingers across the wall there.

        The Panda's fingers close along world y at the starting orientation, so the rim's +y and
        -y sides need no yaw and ±x needs 90 degrees. A side is usable when the open fingers and
        the hand clear everything below them (ray casts against the scene). Among usable sides
        those within easy reach come first, then the least yaw, then the side farthest from the
        other objects. Where no side is usable `depth` below the rim's top (a bowl deep in a
        drawer), shallower grips are tried; failing those, the least obstructed side."""
        bowl = self.bowl_pos(env)
        radius, top = self.rim(env)
        data = env.env.sim.data
        fallback = None
        for d in (depth, 0.6 * depth, 0.4 * depth):
            z = bowl[2] + top - d
            options = []
            for deg in (90, 270, 0, 180, 45, 135, 225, 315):
                th = math.radians(deg)
                wall = bowl + radius * np.array([math.cos(th), math.sin(th), 0.0])
                wall[2] = z
                yaw = th % math.pi - math.pi / 2  # the fingers are symmetric: yaw in [-90, 90)
                blocked = self.clearance_needed(env, wall[:2], yaw) + 0.005 - z
                clear = min((float(np.hypot(*(data.body_xpos[b][:2] - wall[:2]))) for b in self.other_bodies),
                            default=1.0)
                # Beyond x ~ 0.11 m the Panda (base at x = -0.66) runs out of reach at grasp height.
                too_far = round(max(0.0, float(wall[0]) - 0.11), 2)
                options.append((blocked > 0, too_far, round(abs(yaw), 3), -clear, blocked, wall, yaw))
            options.sort(key=lambda o: o[:4])
            if not options[0][0]:
                return options[0][5], options[0][6]
            if fallback is None:
                fallback = min(options, key=lambda o: o[4])
        assert fallback is not None
        return fallback[5], fallback[6]


@dataclass
class OracleConfig:
    approach_height: float = 0.07
    """Above the grasp point before descending."""
    transit_margin: float = 0.02
    """Extra height over what the gripper must clear on its way to the bowl."""
    grasp_depth: float = 0.025
    """How far below the rim's top the gripper site goes."""
    carry_clearance: float = 0.10
    """Height of the bowl's origin above the higher of its start and the plate while carrying."""
    place_height: float = 0.025
    """Bowl origin above the plate's origin when the gripper opens."""
    close_steps: int = 12
    release_steps: int = 8
    speed: float = 1.0
    """Largest position action while moving freely (1 = 5 cm per step)."""
    slow: float = 0.5
    """Largest position action while descending onto the rim."""
    tolerance: float = 0.008
    gain: float = 3.0
    """Proportional gain: position action = gain * error / 5 cm, then clipped to the phase's limit."""
    max_phase_steps: int = 80
    empty_gap: float = 0.002
    """Finger gap (sum of both qpos) below which a closed gripper holds nothing."""
    attempts: int = 2


@dataclass
class WaypointOracle:
    """Closed-loop pick-and-place; call `act(env, obs)` once per env step."""

    scene: Scene
    cfg: OracleConfig = field(default_factory=OracleConfig)
    phase: str = "approach"
    phase_steps: int = 0
    orientation: np.ndarray | None = None
    grasp: np.ndarray | None = None
    """Where the gripper closes (fixed when the approach starts)."""
    target_rot: np.ndarray | None = None
    """The orientation held from the approach on: the starting one, turned by the grasp's yaw."""
    grasp_offset: np.ndarray | None = None
    """eef minus bowl origin once grasped (carried along to the plate)."""
    carry_z: float = 0.0
    hover_z: float = 0.0
    yaw: float = 0.0
    attempts: int = 1
    log: list[str] = field(default_factory=list)

    @property
    def released(self) -> bool:
        return self.phase == "retreat"

    def _next(self, phase: str) -> None:
        self.log.append(f"{self.phase}:{self.phase_steps}")
        self.phase, self.phase_steps = phase, 0

    def _move(self, eef: np.ndarray, rot: np.ndarray, target: np.ndarray, limit: float, grip: float) -> np.ndarray:
        assert self.orientation is not None
        pos = np.clip(self.cfg.gain * (target - eef) / POS_SCALE, -limit, limit)
        goal = self.target_rot if self.target_rot is not None else self.orientation
        err = matrix_to_axis_angle(goal @ rot.T)
        turn = np.clip(err / ROT_SCALE, -1.0, 1.0)
        return np.concatenate([pos, turn, [grip]])

    def act(self, env, obs: dict) -> np.ndarray:
        cfg, sc = self.cfg, self.scene
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        rot = quat_to_matrix(obs["robot0_eef_quat"])
        if self.orientation is None:
            self.orientation = rot
        bowl, plate = sc.bowl_pos(env), sc.plate_pos(env)
        gap = float(obs["robot0_gripper_qpos"][0] - obs["robot0_gripper_qpos"][1])
        self.phase_steps += 1
        stuck = self.phase_steps > cfg.max_phase_steps
        near = lambda target: np.linalg.norm(target - eef) < cfg.tolerance  # noqa: E731

        # A closed gripper with nothing between the fingers: the bowl slipped. Start over.
        if self.phase in ("lift", "carry", "lower") and gap < cfg.empty_gap and self.attempts < cfg.attempts:
            self.attempts += 1
            self.grasp, self.grasp_offset = None, None
            self._next("reopen")
        if self.phase == "reopen":
            if self.phase_steps >= cfg.release_steps:
                self._next("approach")
            target = np.array([eef[0], eef[1], max(eef[2], bowl[2] + 0.15)])
            return self._move(eef, rot, target, cfg.slow, OPEN)
        if self.grasp is None:
            self.grasp, self.yaw = sc.plan_grasp(env, cfg.grasp_depth)
            c, s_ = math.cos(self.yaw), math.sin(self.yaw)
            self.target_rot = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]) @ self.orientation
        grasp = self.grasp
        pregrasp = grasp + np.array([0.0, 0.0, cfg.approach_height])
        if self.phase == "approach":
            # Across high enough that neither the fingers nor the hand sweep through the
            # cabinet, the stove or the other bowl on the way (ray casts), else at pre-grasp height.
            if self.phase_steps == 1:
                safe = sc.transit_height(env, eef, pregrasp, (0.0, self.yaw))
                self.hover_z = max(float(pregrasp[2]), safe + cfg.transit_margin)
            target = np.array([pregrasp[0], pregrasp[1], self.hover_z])
            turned = np.linalg.norm(matrix_to_axis_angle(self.target_rot @ rot.T)) < 0.05
            above = np.linalg.norm((target - eef)[:2]) < 2 * cfg.tolerance
            if (above and turned) or stuck:
                self._next("pregrasp")
            return self._move(eef, rot, target, cfg.speed, OPEN)
        if self.phase == "pregrasp":
            if np.linalg.norm(pregrasp - eef) < 2 * cfg.tolerance or stuck:
                self._next("descend")
            return self._move(eef, rot, pregrasp, cfg.speed, OPEN)
        if self.phase == "descend":
            if near(grasp) or stuck:
                self._next("close")
            return self._move(eef, rot, grasp, cfg.slow, OPEN)
        if self.phase == "close":
            if self.phase_steps >= cfg.close_steps:
                self.grasp_offset = eef - bowl
                self.carry_z = max(bowl[2], plate[2]) + cfg.carry_clearance + self.grasp_offset[2]
                self._next("lift")
            return self._move(eef, rot, grasp, cfg.slow, CLOSED)
        assert self.grasp_offset is not None
        if self.phase == "lift":
            target = np.array([eef[0], eef[1], self.carry_z])
            if abs(self.carry_z - eef[2]) < 2 * cfg.tolerance or stuck:
                self._next("carry")
            return self._move(eef, rot, target, cfg.speed, CLOSED)
        above_plate = plate + self.grasp_offset
        if self.phase == "carry":
            target = np.array([above_plate[0], above_plate[1], self.carry_z])
            if near(target) or stuck:
                self._next("lower")
            return self._move(eef, rot, target, cfg.speed, CLOSED)
        if self.phase == "lower":
            # Aim the bowl's origin (not the gripper) at the place height, from where it hangs now.
            target = eef + (plate + np.array([0.0, 0.0, cfg.place_height]) - bowl)
            target[:2] = above_plate[:2]
            if near(target) or stuck:
                self._next("release")
            return self._move(eef, rot, target, cfg.speed, CLOSED)
        if self.phase == "release":
            if self.phase_steps >= cfg.release_steps:
                self._next("retreat")
            return self._move(eef, rot, eef, cfg.slow, OPEN)
        # retreat: straight up, gripper open
        return self._move(eef, rot, eef + np.array([0.0, 0.0, 0.05]), cfg.slow, OPEN)


@dataclass
class Episode:
    """One oracle rollout: the actions it sent and whether the task succeeded."""

    task_id: int
    trial: int
    success: bool
    steps: int
    actions: list[np.ndarray]
    phases: list[str]
    sim_s: float


def settle(env, steps: int):
    obs = None
    for _ in range(steps):
        obs, _, _, _ = env.step(sim.DUMMY_ACTION)
    return obs


def rollout(env, init_state: np.ndarray, task_id: int, trial: int, max_steps: int,
            wait_steps: int = 10, cfg: OracleConfig | None = None,
            observe: Callable[[int, dict], None] | None = None, every: int = 5) -> Episode:
    """Runs the oracle from `init_state` (after `env.reset()` by the caller), cameras off.

    With `observe`, the cameras render the observation before every `every`-th action and
    `observe(step, obs)` gets it (what a policy replanning every `every` steps would see)."""
    t0 = time.perf_counter()
    obs = env.set_init_state(init_state)
    cams = sim.CameraSwitch(env)
    cams.set(False)
    for k in range(wait_steps):
        cams.set(observe is not None and k == wait_steps - 1)
        obs, _, _, _ = env.step(sim.DUMMY_ACTION)
    oracle = WaypointOracle(Scene.of(env), cfg or OracleConfig())
    actions: list[np.ndarray] = []
    success = False
    for k in range(max_steps):
        if observe is not None and k % every == 0:
            observe(k, obs)
        action = oracle.act(env, obs)
        actions.append(action)
        cams.set(observe is not None and (k + 1) % every == 0)
        obs, _, done, _ = env.step(action.tolist())
        # Done once the bowl rests on the plate with the gripper open (touching the plate while
        # still carrying can already satisfy LIBERO's predicate).
        if oracle.released and (done or env.check_success()):
            success = True
            break
    cams.set(True)
    oracle.log.append(f"{oracle.phase}:{oracle.phase_steps}")
    return Episode(task_id, trial, success, len(actions), actions, oracle.log, time.perf_counter() - t0)


def survey(suite_name: str, task_ids: list[int], trials: int, max_steps: int, seed: int,
           cfg: OracleConfig | None = None, log=print, record: pathlib.Path | None = None,
           render_size: int = 256, depth: bool = False) -> dict[str, Any]:
    """Oracle success per task, physics only; with `record`, the observations a policy
    replanning every 5 steps would get are saved as `strata eval libero --record` saves them."""
    suite = sim.load_suite(suite_name)
    np.random.seed(seed)
    tasks = []
    for task_id in task_ids:
        task = suite.get_task(task_id)
        init_states = suite.get_task_init_states(task_id)
        env = sim.make_env(task, render_size, seed, render=record is not None, depth=depth)
        episodes = []
        try:
            for trial in range(trials):
                env.reset()
                observe, rec = None, None
                if record is not None:
                    from eval_libero import Recorder, depth_observation, frames

                    rec = Recorder(record, suite_name, task_id, trial, task.language)

                    def observe(step: int, obs: dict, rec=rec) -> None:
                        image, wrist = frames(obs, 224)
                        rec.add(step, image, wrist, sim.state_vector(obs),
                                depth_observation(env, obs) if depth else None)

                ep = rollout(env, init_states[trial % len(init_states)], task_id, trial, max_steps, cfg=cfg,
                             observe=observe)
                if rec is not None:
                    rec.close(ep.success)
                episodes.append(ep)
                log(f"task {task_id} trial {trial}: {'success' if ep.success else 'failure'} in {ep.steps} steps "
                    f"({ep.sim_s:.1f} s) {' '.join(ep.phases)}")
        finally:
            env.close()
        ok = [e for e in episodes if e.success]
        tasks.append({
            "task_id": task_id,
            "task": task.language,
            "trials": len(episodes),
            "successes": len(ok),
            "success_rate": len(ok) / len(episodes) if episodes else 0.0,
            "mean_steps_success": sum(e.steps for e in ok) / len(ok) if ok else None,
            "sim_ms_per_step": 1e3 * sum(e.sim_s for e in episodes) / max(1, sum(e.steps + 10 for e in episodes)),
            "episodes": [{"trial": e.trial, "success": e.success, "steps": e.steps, "phases": e.phases} for e in episodes],
        })
    n = sum(t["trials"] for t in tasks)
    s = sum(t["successes"] for t in tasks)
    return {
        "suite": suite_name,
        "max_steps": max_steps,
        "seed": seed,
        "trials_per_task": trials,
        "render": "none (physics only)" if record is None else f"every 5th step at {render_size} (recorded)",
        "tasks": tasks,
        "summary": {"tasks": len(tasks), "trials": n, "successes": s, "success_rate": s / n if n else 0.0},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    sv = sub.add_parser("survey", help="oracle success per task, physics only")
    sv.add_argument("--suite", default="libero_spatial")
    sv.add_argument("--tasks", default=None, help="comma-separated task ids (default: all)")
    sv.add_argument("--trials", type=int, default=10)
    sv.add_argument("--max-steps", type=int, default=220)
    sv.add_argument("--seed", type=int, default=7)
    sv.add_argument("--out", type=pathlib.Path, default=None)
    sv.add_argument("--record", type=pathlib.Path, default=None,
                    help="save the observations of every 5th step (224 px, as `strata eval libero --record`)")
    sv.add_argument("--render-size", type=int, default=256, help="camera resolution when recording")
    sv.add_argument("--depth", action="store_true",
                    help="with --record: also save each camera's depth (16-bit mm PNG) and intrinsics")
    args = ap.parse_args(argv)
    suite = sim.load_suite(args.suite)
    ids = [int(t) for t in args.tasks.split(",")] if args.tasks else list(range(suite.n_tasks))
    t0 = time.perf_counter()
    result = survey(args.suite, ids, args.trials, args.max_steps, args.seed,
                    log=lambda m: print(m, file=sys.stderr, flush=True), record=args.record,
                    render_size=args.render_size, depth=args.depth)
    result["wall_s"] = time.perf_counter() - t0
    text = json.dumps(result, indent=1)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    for t in result["tasks"]:
        print(f"task {t['task_id']}: {t['successes']}/{t['trials']}  {t['task']}")
    s = result["summary"]
    print(f"{args.suite}: {s['successes']}/{s['trials']} ({100 * s['success_rate']:.1f}%)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
