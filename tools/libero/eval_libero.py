"""Evaluates a policy server on a LIBERO suite, the way openpi's LIBERO example does.

The server speaks openpi's websocket protocol (`strata serve`, or openpi's own
`serve_policy.py`). Per task: one env (cameras at --render-size, seeded with --seed); per trial:
reset, restore the trial's init state, 10 settle steps with the "do nothing" action, then query
the policy every --replan-steps actions with the upright (rotated 180 degrees) camera frames,
resized with padding to 224 (openpi), the 8-dim state and the task's instruction, until the
task is done or the step budget runs out.

Cameras render only on the steps whose observation the policy gets (every replan step); the
other steps are physics only, which is identical to rendering every step (physics never reads
the cameras; `sim.CameraSwitch`) and about five times cheaper on a CPU.

Protocols (--protocol):
  openpi   render 256, resize-with-pad 224, 50 trials per task, spatial/object/goal/10 max steps
           220/280/300/520, success = the env's `done`.
  lerobot  render 360 (frames sent as rendered), 10 trials per task, spatial max steps 280,
           success = done or env.check_success().

Writes JSON (--out, else stdout): the settings, one record per episode (success, steps, policy
and simulation time, the StrataVLA routes and cache counters when the server sends them, and on
LIBERO-Spatial the furthest pick-and-place milestone reached, `progress.py`), one per task and one
for the suite. --record DIR saves every frame sent to the policy (PNG) with the
states and the prompt, one folder per episode (`strata eval cache-stats` replays them);
--video-dir DIR writes one mp4 per episode (this renders every step, so it is slower).

Usage: python eval_libero.py --port 8000 --suite libero_spatial [--tasks 0,3] [--trials 2]
"""

from __future__ import annotations

import argparse
import collections
import json
import pathlib
import shutil
import subprocess
import sys
import time
from typing import Any

sys.dont_write_bytecode = True  # no __pycache__ beside the tools in the repository

import sim  # sets MUJOCO_GL before anything imports mujoco

import numpy as np  # noqa: E402
from openpi_client import image_tools  # noqa: E402
from openpi_client import websocket_client_policy  # noqa: E402
from PIL import Image  # noqa: E402
from progress import Progress  # noqa: E402


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def parse_tasks(text: str | None, n_tasks: int) -> list[int]:
    if not text:
        return list(range(n_tasks))
    ids = [int(t) for t in text.split(",") if t.strip()]
    bad = [t for t in ids if not 0 <= t < n_tasks]
    if bad:
        raise SystemExit(f"--tasks: {bad} out of range (the suite has tasks 0..{n_tasks - 1})")
    return ids


class VideoWriter:
    """Pipes uint8 RGB frames into the ffmpeg CLI (H.264 mp4)."""

    def __init__(self, path: pathlib.Path, size: int, fps: int) -> None:
        self.proc = subprocess.Popen(
            ["ffmpeg", "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24",
             "-s", f"{size}x{size}", "-r", str(fps), "-i", "-",
             "-c:v", "libx264", "-pix_fmt", "yuv420p", str(path)],
            stdin=subprocess.PIPE,
        )

    def add(self, frame: np.ndarray) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(np.ascontiguousarray(frame, dtype=np.uint8).tobytes())

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        if self.proc.wait() != 0:
            raise RuntimeError("ffmpeg failed to write a video")


class Recorder:
    """Saves the observations sent to the policy: DIR/<suite>/task<T>_trial<E>/<step>_<camera>.png + episode.json."""

    def __init__(self, root: pathlib.Path, suite: str, task_id: int, trial: int, prompt: str) -> None:
        self.dir = root / suite / f"task{task_id:02d}_trial{trial:03d}"
        if self.dir.exists():
            shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True)
        self.meta: dict[str, Any] = {
            "suite": suite, "task_id": task_id, "trial": trial, "prompt": prompt,
            "cameras": ["image", "wrist_image"], "steps": [], "states": [],
        }

    def add(self, step: int, image: np.ndarray, wrist: np.ndarray, state: np.ndarray,
            depth: dict[str, np.ndarray] | None = None) -> None:
        """`depth` (what `depth_observation` sends) is saved as <step>_<camera>_depth.png, whole
        millimetres in 16 bits as `lerobot_dataset.py --depth` stores it, with each camera's
        intrinsics in episode.json `depth_intrinsics` (constant over an episode at one render size)."""
        Image.fromarray(image).save(self.dir / f"{step:04d}_image.png")
        Image.fromarray(wrist).save(self.dir / f"{step:04d}_wrist_image.png")
        if depth is not None:
            intrinsics = self.meta.setdefault("depth_intrinsics", {})
            for camera, key in zip(self.meta["cameras"], DEPTH_KEYS.values()):
                mm = np.clip(np.round(depth[key] * 1000.0), 0, 65535).astype(np.uint16)
                Image.fromarray(mm).save(self.dir / f"{step:04d}_{camera}_depth.png")
                intrinsics[camera] = np.asarray(depth[f"{key}_intrinsics"]).tolist()
        self.meta["steps"].append(step)
        self.meta["states"].append([float(v) for v in state])

    def close(self, success: bool) -> None:
        self.meta["success"] = success
        (self.dir / "episode.json").write_text(json.dumps(self.meta, indent=1))


def frames(obs: dict, resize: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The two camera frames as the policy gets them: upright, resized with padding (openpi)."""
    out = []
    for cam in sim.CAMERAS:
        frame = sim.upright(obs[cam])
        if resize:
            frame = image_tools.convert_to_uint8(image_tools.resize_with_pad(frame, resize, resize))
        out.append(frame)
    return out[0], out[1]


# strata's robot profile `libero` reads these for the privileged depth geometry expert (issue 15 §2).
DEPTH_KEYS = {"agentview": "observation/depth_image", "robot0_eye_in_hand": "observation/depth_wrist_image"}


def depth_observation(env, obs: dict) -> dict[str, np.ndarray]:
    """Each camera's metric depth (float32 [H, W] metres, upright as the frames) at the render size,
    and its intrinsics: the same depth `lerobot_dataset.py --depth` records (no resize at either end)."""
    out = {}
    for cam, key in DEPTH_KEYS.items():
        metres = sim.upright(sim.metric_depth(env, obs[f"{cam}_depth"])).astype(np.float32)
        # Recorded as whole millimetres (16-bit PNG): send the same quantised depth.
        metres = np.clip(np.round(metres * 1000.0), 0, 65535).astype(np.float32) / 1000.0
        h, w = metres.shape[:2]
        out[key] = np.ascontiguousarray(metres.reshape(h, w))
        out[f"{key}_intrinsics"] = np.asarray(sim.camera_intrinsics(env, cam, h, w), dtype=np.float64)
    return out


def run_episode(env, client, args, protocol: sim.Protocol, suite: str, task_id: int, prompt: str,
                trial: int, init_state: np.ndarray, max_steps: int) -> dict[str, Any]:
    env.reset()
    obs = env.set_init_state(init_state)
    cams = sim.CameraSwitch(env)  # the observables are rebuilt by every (hard) reset
    render_all = args.video_dir is not None
    recorder = Recorder(args.record, suite, task_id, trial, prompt) if args.record else None
    video = None
    if render_all:
        path = args.video_dir / f"{suite}_task{task_id:02d}_trial{trial:03d}.mp4"
        video = VideoWriter(path, args.resize or args.render_size, 20)

    sim_time, policy_time = sim.Stopwatch(), sim.Stopwatch()
    server_ms = 0.0
    routes: collections.Counter[str] = collections.Counter()
    cache: dict[str, Any] | None = None
    plan: collections.deque = collections.deque()
    wait, horizon = args.wait_steps, args.wait_steps + max_steps
    t, actions, done, checked, error = 0, 0, False, False, None
    episode_id = f"{suite}/{task_id}/{trial}"
    progress = Progress(env)
    started = time.perf_counter()
    try:
        while t < horizon:
            if t < wait:
                cams.set(render_all or t == wait - 1)
                with sim_time:
                    obs, _, _, _ = env.step(sim.DUMMY_ACTION)  # settling: `done` is not looked at
                t += 1
                continue
            if not plan or video is not None:
                image, wrist = frames(obs, args.resize)
            if video is not None:
                video.add(image)
            if not plan:
                state = sim.state_vector(obs)
                request = {
                    "observation/image": image,
                    "observation/wrist_image": wrist,
                    "observation/state": state,
                    "prompt": str(prompt),
                }
                if args.depth:
                    request.update(depth_observation(env, obs))
                if args.episode_id:
                    request["episode_id"] = episode_id  # strata serve resets its geometry cache on a new one
                if recorder is not None:
                    recorder.add(t - wait, image, wrist, state, request if args.depth else None)
                with policy_time:
                    reply = client.infer(request)
                chunk = np.asarray(reply["actions"])
                if len(chunk) < args.replan_steps:
                    raise RuntimeError(f"the policy returned {len(chunk)} actions, fewer than --replan-steps {args.replan_steps}")
                plan.extend(chunk[: args.replan_steps])
                server_ms += float(reply.get("server_timing", {}).get("infer_ms", 0.0))
                if "strata" in reply:
                    routes[reply["strata"]["route"]] += 1
                    cache = reply["strata"].get("cache")
            action = plan.popleft()
            # Render only when the next iteration sends this step's observation to the policy.
            cams.set(render_all or not plan)
            with sim_time:
                obs, _, done, _ = env.step(np.asarray(action, dtype=np.float64).tolist())
            actions += 1
            progress.update(env, obs)
            if protocol.success_on_check and not done:
                checked = bool(env.check_success())
            if done or checked:
                break
            t += 1
    except (ConnectionError, OSError):
        raise
    except Exception as e:  # an episode that fails counts as a failure, as in openpi's example
        if type(e).__module__.startswith("websockets"):
            raise
        error = f"{type(e).__name__}: {e}"
        log(f"  episode error: {error}")
    finally:
        cams.set(True)
        if video is not None:
            video.close()
    success = bool(done or checked)
    if recorder is not None:
        recorder.close(success)
    env_steps = sim_time.count
    queries = policy_time.count
    return {
        "task_id": task_id,
        "task": prompt,
        "trial": trial,
        "success": success,
        "done": bool(done),
        "steps": actions,
        "env_steps": env_steps,
        "queries": queries,
        "policy_ms": policy_time.ms,
        "server_infer_ms": server_ms,
        "sim_ms": sim_time.ms,
        "policy_ms_per_step": policy_time.ms_per(),
        "sim_ms_per_step": sim_time.ms_per(),
        "wall_s": time.perf_counter() - started,
        "routes": dict(routes),
        "cache": cache,
        "progress": progress.result(success),
        "error": error,
    }


def summarize(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate, mean steps and time per policy query / env step over some episodes."""
    n = len(episodes)
    successes = sum(e["success"] for e in episodes)
    queries = sum(e["queries"] for e in episodes)
    env_steps = sum(e["env_steps"] for e in episodes)
    routes: collections.Counter[str] = collections.Counter()
    for e in episodes:
        routes.update(e["routes"])
    return {
        "trials": n,
        "successes": successes,
        "success_rate": successes / n if n else 0.0,
        "mean_steps": sum(e["steps"] for e in episodes) / n if n else 0.0,
        "queries": queries,
        "env_steps": env_steps,
        "policy_ms_per_step": sum(e["policy_ms"] for e in episodes) / queries if queries else 0.0,
        "server_infer_ms_per_step": sum(e["server_infer_ms"] for e in episodes) / queries if queries else 0.0,
        "sim_ms_per_step": sum(e["sim_ms"] for e in episodes) / env_steps if env_steps else 0.0,
        "routes": dict(routes),
        "errors": sum(e["error"] is not None for e in episodes),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--api-key", default=None)
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--protocol", choices=sorted(sim.PROTOCOLS), default="openpi")
    ap.add_argument("--tasks", default=None, help="comma-separated task ids (default: all)")
    ap.add_argument("--trials", type=int, default=None, help="episodes per task (default: the protocol's)")
    ap.add_argument("--max-steps", type=int, default=None, help="step budget per episode, settle steps not counted")
    ap.add_argument("--render-size", type=int, default=None, help="camera resolution (default: the protocol's)")
    ap.add_argument("--resize", type=int, default=None, help="resize-with-pad target, 0 = send as rendered (default: the protocol's)")
    ap.add_argument("--replan-steps", type=int, default=None)
    ap.add_argument("--wait-steps", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--record", type=pathlib.Path, default=None, help="save every observation sent to the policy here")
    ap.add_argument("--video-dir", type=pathlib.Path, default=None, help="write one mp4 per episode here (renders every step)")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="results JSON (default: stdout)")
    ap.add_argument("--depth", action="store_true",
                    help="also send each camera's metric depth and intrinsics (a StrataVLA trained with the depth expert)")
    ap.add_argument("--no-episode-id", dest="episode_id", action="store_false",
                    help="do not add `episode_id` to the observations (for servers that reject unknown keys)")
    args = ap.parse_args(argv)

    protocol = sim.PROTOCOLS[args.protocol]
    args.render_size = args.render_size or protocol.render_size
    args.resize = protocol.resize if args.resize is None else (args.resize or None)
    args.replan_steps = args.replan_steps or protocol.replan_steps
    args.wait_steps = protocol.wait_steps if args.wait_steps is None else args.wait_steps
    seed = protocol.seed if args.seed is None else args.seed
    trials = args.trials or protocol.trials
    if args.video_dir is not None:
        if shutil.which("ffmpeg") is None:
            raise SystemExit("--video-dir needs the ffmpeg CLI (apt-get install -y ffmpeg)")
        args.video_dir.mkdir(parents=True, exist_ok=True)

    suite = sim.load_suite(args.suite)
    if args.max_steps is not None:
        max_steps = args.max_steps
    elif args.suite in protocol.max_steps:
        max_steps = protocol.max_steps[args.suite]
    else:
        raise SystemExit(f"no default step budget for {args.suite}; pass --max-steps")
    task_ids = parse_tasks(args.tasks, suite.n_tasks)

    np.random.seed(seed)
    client = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port, api_key=args.api_key)
    metadata = client.get_server_metadata()
    log(f"server: {metadata}")

    started = time.perf_counter()
    episodes: list[dict[str, Any]] = []
    tasks: list[dict[str, Any]] = []
    env_create_s = 0.0
    for task_id in task_ids:
        task = suite.get_task(task_id)
        init_states = suite.get_task_init_states(task_id)
        t0 = time.perf_counter()
        env = sim.make_env(task, args.render_size, seed, depth=args.depth)
        env_create_s += time.perf_counter() - t0
        task_episodes = []
        try:
            for trial in range(trials):
                ep = run_episode(env, client, args, protocol, args.suite, task_id, task.language, trial,
                                 init_states[trial % len(init_states)], max_steps)
                # openpi's protocol: trial i starts from init state i (demonstrations recorded by
                # lerobot_dataset.py take them from the last one backwards).
                ep["init_state"] = trial % len(init_states)
                task_episodes.append(ep)
                log(f"{args.suite} task {task_id} trial {trial}: {'success' if ep['success'] else 'failure'} "
                    f"after {ep['steps']} steps ({ep['queries']} queries, policy {ep['policy_ms_per_step']:.0f} ms/query, "
                    f"sim {ep['sim_ms_per_step']:.0f} ms/step, {ep['wall_s']:.1f} s)")
        finally:
            env.close()
        episodes.extend(task_episodes)
        tasks.append({"task_id": task_id, "task": task.language, **summarize(task_episodes)})

    result = {
        "protocol": protocol.name,
        "suite": args.suite,
        "settings": {
            "render_size": args.render_size,
            "resize": args.resize,
            "max_steps": max_steps,
            "wait_steps": args.wait_steps,
            "replan_steps": args.replan_steps,
            "trials_per_task": trials,
            "seed": seed,
            "tasks": task_ids,
            "success": "done or check_success()" if protocol.success_on_check else "done",
            "render": "every step" if args.video_dir else "replan steps only",
        },
        "server": {"host": args.host, "port": args.port, "metadata": metadata},
        "episodes": episodes,
        "tasks": tasks,
        "suite_summary": {"suite": args.suite, "tasks": len(task_ids), **summarize(episodes),
                          "env_create_s": env_create_s, "wall_s": time.perf_counter() - started},
    }
    text = json.dumps(result, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    else:
        print(text)
    s = result["suite_summary"]
    log(f"{args.suite}: {s['successes']}/{s['trials']} successes ({100 * s['success_rate']:.1f}%)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
