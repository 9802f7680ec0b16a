"""LIBERO simulation helpers shared by the evaluation client and the demonstration writer.

Everything here follows the conventions of openpi's LIBERO example (render at 256, rotate camera
frames 180 degrees, 8-dim state = eef position + axis-angle of the eef quaternion + gripper
qpos, 10 settle steps with the "do nothing, gripper open" action) and lerobot's LIBERO env
(render at 360, longer LIBERO-Spatial horizon, success = done or check_success()). It is written
from those semantics; no upstream code is copied.

Rendering is the expensive part of a LIBERO step on a CPU (two camera renders take ~0.3 s; the
physics of one 20 Hz control step ~0.02 s), and physics never depends on it. `CameraSwitch`
turns the camera observables off, so a step is physics only, and back on for the steps whose
observation is actually looked at.
"""

from __future__ import annotations

import math
import os
import pathlib
import time
from dataclasses import dataclass

# MuJoCo picks its GL backend at import time: default to OSMesa (software, no display, no GPU).
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import numpy as np  # noqa: E402

CAMERAS = ("agentview_image", "robot0_eye_in_hand_image")
"""The two LIBERO cameras, in the order the policy gets them (third person, wrist)."""

DUMMY_ACTION = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
"""No motion, gripper open: what the settle steps send."""

CONTROL_HZ = 20
"""LIBERO's control frequency (robosuite's default for these tasks): one env step is 50 ms."""


@dataclass(frozen=True)
class Protocol:
    """An evaluation protocol: how episodes are run and scored."""

    name: str
    render_size: int
    """Camera resolution the env renders at (square)."""
    resize: int | None
    """Client-side resize-with-pad target (openpi: 224); None sends the rendered frame."""
    trials: int
    """Episodes per task (from the task's init states, in order)."""
    max_steps: dict[str, int]
    """Per-suite step budget, not counting the settle steps."""
    success_on_check: bool
    """Also count `env.check_success()` as success (lerobot), not only `done` (openpi)."""
    wait_steps: int = 10
    replan_steps: int = 5
    seed: int = 7


OPENPI = Protocol(
    name="openpi",
    render_size=256,
    resize=224,
    trials=50,
    max_steps={"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400},
    success_on_check=False,
)

LEROBOT = Protocol(
    name="lerobot",
    render_size=360,
    resize=None,
    trials=10,
    max_steps={"libero_spatial": 280, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400},
    success_on_check=True,
)

PROTOCOLS = {p.name: p for p in (OPENPI, LEROBOT)}


def load_suite(name: str):
    """The LIBERO benchmark suite `name` (libero_spatial, libero_object, libero_goal, libero_10, libero_90)."""
    from libero.libero import benchmark

    suites = benchmark.get_benchmark_dict()
    if name not in suites:
        raise SystemExit(f"unknown LIBERO suite {name!r}; known: {', '.join(sorted(suites))}")
    return suites[name]()


def make_env(task, render_size: int, seed: int, render: bool = True, depth: bool = False):
    """An env for one LIBERO task (cameras at `render_size`), seeded like openpi's example.

    With render=False the env has no offscreen renderer at all (physics only, faster to build).
    With depth=True each camera also renders its z-buffer (`<camera>_depth`, see `metric_depth`).
    """
    from libero.libero import get_libero_path
    from libero.libero.envs import OffScreenRenderEnv
    from libero.libero.envs.env_wrapper import ControlEnv

    bddl = pathlib.Path(get_libero_path("bddl_files")) / task.problem_folder / task.bddl_file
    if render:
        env = OffScreenRenderEnv(bddl_file_name=str(bddl), camera_heights=render_size, camera_widths=render_size,
                                 camera_depths=depth)
    else:
        env = ControlEnv(bddl_file_name=str(bddl), has_offscreen_renderer=False, use_camera_obs=False)
    # The seed matters even with fixed init states (it moves objects slightly).
    env.seed(seed)
    return env


def metric_depth(env, zbuffer: np.ndarray) -> np.ndarray:
    """Metres along the optical axis from MuJoCo's normalized z-buffer [H, W, 1] (robosuite's
    `camera_utils.get_real_depth_map`, which imports h5py that the LIBERO pins lack):
    near / (1 - z (1 - near / far)), near and far being the model's clip planes times its extent."""
    model = env.sim.model
    extent = model.stat.extent
    near, far = model.vis.map.znear * extent, model.vis.map.zfar * extent
    return (near / (1.0 - zbuffer.astype(np.float64) * (1.0 - near / far)))[..., 0]


def camera_intrinsics(env, camera: str, height: int, width: int) -> list[list[float]]:
    """The pinhole matrix K of a MuJoCo camera rendered at height x width (robosuite's
    `get_camera_intrinsic_matrix`): f = H / (2 tan(fovy / 2)), principal point at the centre.
    Rotating the frame 180 degrees (`upright`) keeps it: the centre maps onto itself."""
    cam_id = env.sim.model.camera_name2id(camera)
    f = 0.5 * height / math.tan(float(env.sim.model.cam_fovy[cam_id]) * math.pi / 360.0)
    return [[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]]


class CameraSwitch:
    """Turns the env's camera renders on and off between steps.

    While off, `env.step` runs physics only (the camera observations it returns are black).
    Turned on for a step, that step renders exactly what an always-rendering env returns: the
    camera observables keep running on robosuite's own sampling clock throughout; only their
    sensor is swapped for a black frame while off, so the render happens at the very substep it
    would have happened anyway.
    """

    def __init__(self, env):
        self._cams = []
        for name in CAMERAS:
            obs = env.env._observables.get(name)
            if obs is None:
                continue
            real = obs._sensor
            black = np.zeros(obs._data_shape, dtype=np.uint8)

            def stub(_cache, black=black):
                return black

            stub.__modality__ = real.__modality__  # robosuite groups observations by it
            self._cams.append((obs, real, stub))
        self.on = True

    def set(self, on: bool) -> None:
        if on != self.on:
            for obs, real, stub in self._cams:
                obs._sensor = real if on else stub
            self.on = on


def quat_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """Axis-angle (axis * angle, 3 values) of a unit quaternion in robosuite's (x, y, z, w) order."""
    x, y, z, w = (float(v) for v in quat)
    w = max(-1.0, min(1.0, w))
    s = math.sqrt(max(0.0, 1.0 - w * w))
    if s < 1e-9:
        return np.zeros(3)
    angle = 2.0 * math.acos(w)
    return np.array([x, y, z]) * (angle / s)


def state_vector(obs: dict) -> np.ndarray:
    """The 8-dim policy state: eef position (3), axis-angle of the eef orientation (3), gripper qpos (2)."""
    return np.concatenate(
        [
            np.asarray(obs["robot0_eef_pos"], dtype=np.float64),
            quat_to_axis_angle(obs["robot0_eef_quat"]),
            np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64),
        ]
    )


def upright(frame: np.ndarray) -> np.ndarray:
    """LIBERO renders upside down: rotate 180 degrees (flip rows and columns)."""
    return np.ascontiguousarray(frame[::-1, ::-1])


class Stopwatch:
    """Accumulates wall-clock seconds of a named activity."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self.count = 0
        self._t0 = 0.0

    def __enter__(self) -> "Stopwatch":
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        self.seconds += time.perf_counter() - self._t0
        self.count += 1

    @property
    def ms(self) -> float:
        return self.seconds * 1e3

    def ms_per(self) -> float:
        return self.ms / self.count if self.count else 0.0
