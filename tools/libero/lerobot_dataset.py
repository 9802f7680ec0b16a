"""Scripted LIBERO demonstrations written as a LeRobot v3.0 dataset.

For each task of the suite (LIBERO-Spatial: pick the named black bowl, place it on the plate) the
waypoint oracle (`oracle.py`) runs from the task's init states until --episodes-per-task
episodes passed `env.check_success()` (at most --max-attempts tries per task). The init states are
taken from the last one backwards by default (--init-states from_end): evaluation uses them from
the first one on (openpi's protocol, `strata eval libero`), so with at most 25 demonstrations and
25 trials per task of LIBERO's 50 states no evaluation scene is a training scene. Each episode's
init-state index is in the --report. Only successful
episodes are written. Frame t holds the observation before action t: both cameras upright
(rotated 180 degrees, as LIBERO policies see them) at --render-size, the 8-dim state (eef
position, axis-angle of the eef orientation, gripper qpos) and the 7-dim action the oracle sent.

Layout (as lerobot's v3.0 writer makes it; small datasets fit one file of each kind):

  meta/info.json  meta/stats.json  meta/tasks.parquet
  meta/episodes/chunk-000/file-000.parquet
  data/chunk-000/file-000.parquet
  videos/observation.images.image/chunk-000/file-000.mp4
  videos/observation.images.wrist_image/chunk-000/file-000.mp4

Videos: every episode of a camera in one mp4 (episode e starts at its from_timestamp), encoded by
the ffmpeg CLI: AV1 (libsvtav1, yuv420p, g=2, crf=30, lerobot's defaults) or --vcodec libx264.
fps: LIBERO's controller runs at 20 Hz and every control step is one frame, so the default
--fps 20 gives real-time timestamps; openpi's LIBERO conversion labels the same kind of frames
fps 10 (--fps 10 reproduces that). Camera keys follow openpi's LIBERO naming (image,
wrist_image); lerobot's LIBERO env calls the wrist camera observation.images.image2.

By default the oracle runs with the cameras on and failures are thrown away (LIBERO-Spatial's
oracle succeeds most of the time, so this wastes little). --replay first runs each attempt
physics only and re-runs only the successful ones with cameras on, from the same random state
(the scene and the physics are deterministic, and rendering never changes them; the replayed
episode is checked again).

Usage: python lerobot_dataset.py --out DIR [--tasks 0,1] [--episodes-per-task 1] [--render-size 256]

Side by side: recorders with --parts-only on disjoint --tasks and one --parts fill it at once (each
attempt seeds itself from (--seed, task, trial), so the parts are those one recorder would keep);
the same command without --parts-only, over all the tasks, then writes the dataset from them.
"""

from __future__ import annotations

import argparse
import io
import json
import pathlib
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Any

sys.dont_write_bytecode = True  # no __pycache__ beside the tools in the repository

import sim  # sets MUJOCO_GL before anything imports mujoco

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
from PIL import Image  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

import oracle  # noqa: E402

CODEBASE_VERSION = "v3.0"
CAMERA_KEYS = {"agentview_image": "observation.images.image", "robot0_eye_in_hand_image": "observation.images.wrist_image"}
# --depth: metric depth of the same cameras, 16-bit PNG millimetres (privileged: a simulator render).
DEPTH_KEYS = {"agentview": "observation.depth.image", "robot0_eye_in_hand": "observation.depth.wrist_image"}
STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_axis_angle_x", "eef_axis_angle_y", "eef_axis_angle_z",
               "gripper_qpos_left", "gripper_qpos_right"]
ACTION_NAMES = ["delta_x", "delta_y", "delta_z", "delta_axis_angle_x", "delta_axis_angle_y", "delta_axis_angle_z", "gripper"]
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class Demo:
    task_id: int
    task: str
    trial: int
    states: np.ndarray  # [T, 8] float32
    actions: np.ndarray  # [T, 7] float32
    frames: dict[str, np.ndarray]  # camera key -> [T, H, W, 3] uint8
    depths: dict[str, np.ndarray] | None = None  # depth key -> [T, H, W] uint16 millimetres
    intrinsics: dict[str, list[list[float]]] | None = None  # depth key -> 3x3 K at the render size


def save_part(parts: pathlib.Path, task_id: int, attempt: dict[str, Any], demo: Demo | None) -> None:
    """Keeps one finished attempt in `parts` (--parts): its demo as an npz (written first, atomically),
    then its line in attempts.jsonl, which is what a resumed recording reads."""
    parts.mkdir(parents=True, exist_ok=True)
    if demo is not None:
        arrays = {"states": demo.states, "actions": demo.actions}
        arrays.update({f"frames/{k}": v for k, v in demo.frames.items()})
        arrays.update({f"depths/{k}": v for k, v in (demo.depths or {}).items()})
        meta = {"task_id": demo.task_id, "task": demo.task, "trial": demo.trial, "intrinsics": demo.intrinsics}
        tmp = parts / f".task{task_id:02d}_trial{attempt['trial']:03d}.npz"
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
        tmp.rename(parts / tmp.name[1:])
    with open(parts / "attempts.jsonl", "a") as f:
        f.write(json.dumps({"task_id": task_id, **attempt}) + "\n")


def load_parts(parts: pathlib.Path, task_id: int) -> tuple[list[Demo], list[dict[str, Any]]]:
    """The demos and attempt records of `task_id` kept in `parts` so far."""
    log_path = parts / "attempts.jsonl"
    if not log_path.exists():
        return [], []
    tried = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    tried = [{k: v for k, v in a.items() if k != "task_id"} for a in tried if a["task_id"] == task_id]
    kept = []
    for a in tried:
        if not a["success"]:
            continue
        with np.load(parts / f"task{task_id:02d}_trial{a['trial']:03d}.npz") as z:
            meta = json.loads(z["meta"].tobytes())
            frames = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("frames/")}
            depths = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("depths/")}
            kept.append(Demo(meta["task_id"], meta["task"], meta["trial"], z["states"], z["actions"], frames,
                             depths or None, meta["intrinsics"]))
    return kept, tried


def init_state_index(attempt: int, count: int, order: str) -> int:
    """Which of a task's `count` init states attempt `attempt` starts from."""
    return count - 1 - attempt % count if order == "from_end" else attempt % count


def record(env, init_state: np.ndarray, actions: list[np.ndarray] | None, max_steps: int,
           task_id: int, trial: int, task: str, action_noise: float = 0.0,
           noise_rng: np.random.Generator | None = None,
           depth: bool = False) -> tuple[Demo | None, oracle.Episode | None]:
    """One episode with the cameras on: the oracle acting live (actions None) or a replay of
    `actions`. Returns the demo if it ended in success (else None) and, live, the episode.

    With `action_noise` > 0 (live only) the arm executes the oracle's action plus N(0, noise^2)
    on the six motion dims (clipped to [-1, 1]) while the episode records the oracle's own
    action: the oracle is a feedback controller, so the demonstration shows how to return to the
    path from states slightly off it (DART, Laskey et al. 2017), which plain behaviour cloning
    of one clean trajectory never sees."""
    env.set_init_state(init_state)
    cams = sim.CameraSwitch(env)
    cams.set(False)
    obs = oracle.settle(env, 9)
    cams.set(True)
    obs, _, _, _ = env.step(sim.DUMMY_ACTION)  # the 10th settle step renders frame 0
    agent = oracle.WaypointOracle(oracle.Scene.of(env)) if actions is None else None
    states, sent, frames = [], [], {k: [] for k in CAMERA_KEYS.values()}
    depths: dict[str, list[np.ndarray]] = {k: [] for k in DEPTH_KEYS.values()} if depth else {}
    success = False
    budget = max_steps if actions is None else len(actions)
    for t in range(budget):
        states.append(sim.state_vector(obs).astype(np.float32))
        for cam, key in CAMERA_KEYS.items():
            frames[key].append(sim.upright(obs[cam]))
        for cam, key in (DEPTH_KEYS.items() if depth else ()):
            metres = sim.upright(sim.metric_depth(env, obs[f"{cam}_depth"]))
            depths[key].append(np.clip(np.round(metres * 1000.0), 0, 65535).astype(np.uint16))
        action = agent.act(env, obs) if agent is not None else actions[t]
        sent.append(np.asarray(action, dtype=np.float32))
        executed = np.asarray(action, dtype=np.float64).copy()
        if agent is not None and action_noise > 0:
            assert noise_rng is not None
            executed[:6] = np.clip(executed[:6] + noise_rng.normal(0.0, action_noise, 6), -1.0, 1.0)
        obs, _, done, _ = env.step(executed.tolist())
        finished = agent.released if agent is not None else t == budget - 1
        if finished and (done or env.check_success()):
            success = True
            break
    cams.set(True)
    episode = None
    if agent is not None:
        agent.log.append(f"{agent.phase}:{agent.phase_steps}")
        episode = oracle.Episode(task_id, trial, success, len(sent), sent, agent.log, 0.0)
    if not success:
        return None, episode
    demo = Demo(task_id, task, trial, np.stack(states), np.stack(sent),
                {k: np.stack(v) for k, v in frames.items()})
    if depth:
        demo.depths = {k: np.stack(v) for k, v in depths.items()}
        h, w = demo.depths[DEPTH_KEYS["agentview"]].shape[1:]
        demo.intrinsics = {key: sim.camera_intrinsics(env, cam, h, w) for cam, key in DEPTH_KEYS.items()}
    return demo, episode


class VideoEncoder:
    """One mp4 per camera for the whole dataset, fed episode by episode through the ffmpeg CLI."""

    def __init__(self, path: pathlib.Path, size: int, fps: int, vcodec: str) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        if vcodec == "libsvtav1":
            codec = ["-c:v", "libsvtav1", "-pix_fmt", "yuv420p", "-g", "2", "-crf", "30", "-preset", "8"]
        elif vcodec == "libx264":
            codec = ["-c:v", "libx264", "-pix_fmt", "yuv420p", "-g", "2", "-crf", "23"]
        else:
            raise SystemExit(f"--vcodec {vcodec}: use libsvtav1 or libx264")
        self.path = path
        self.proc = subprocess.Popen(
            ["ffmpeg", "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{size}x{size}",
             "-r", str(fps), "-i", "-", *codec, str(path)],
            stdin=subprocess.PIPE,
        )
        self.frames = 0

    def add(self, frames: np.ndarray) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(np.ascontiguousarray(frames, dtype=np.uint8).tobytes())
        self.frames += len(frames)

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        if self.proc.wait() != 0:
            raise RuntimeError(f"ffmpeg failed writing {self.path}")


def feature_stats(values: np.ndarray, axis: int | tuple[int, ...], keepdims: bool) -> dict[str, Any]:
    """min / max / mean / std / count and quantiles (q01 ... q99), as lerobot's stats hold them."""
    out = {
        "min": np.min(values, axis=axis, keepdims=keepdims),
        "max": np.max(values, axis=axis, keepdims=keepdims),
        "mean": np.mean(values, axis=axis, keepdims=keepdims),
        "std": np.std(values, axis=axis, keepdims=keepdims),
        "count": np.array([values.shape[0]]),
    }
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(values, q, axis=axis, keepdims=keepdims)
    if keepdims and isinstance(axis, tuple):  # images: keep the channel axis, shape (3, 1, 1)
        for k, v in out.items():
            if k != "count":
                out[k] = v.reshape(v.shape[1:])
    return out


def image_sample(frames: np.ndarray, max_frames: int = 100) -> np.ndarray:
    """A subsample of an episode's frames as float [N, 3, h, w] in [0, 1] (every k-th frame, every
    2nd pixel), which is what per-channel image statistics are computed from."""
    step = max(1, len(frames) // max_frames)
    sub = frames[::step, ::2, ::2].astype(np.float64) / 255.0
    return sub.transpose(0, 3, 1, 2)


def frame_columns(demo: Demo, episode_index: int, first_index: int, task_index: int, fps: int) -> dict[str, np.ndarray]:
    n = len(demo.states)
    frame = np.arange(n, dtype=np.int64)
    return {
        "observation.state": demo.states,
        "action": demo.actions,
        "timestamp": (frame / fps).astype(np.float32),
        "frame_index": frame,
        "episode_index": np.full(n, episode_index, dtype=np.int64),
        "index": first_index + frame,
        "task_index": np.full(n, task_index, dtype=np.int64),
    }


def depth_sample(depths: np.ndarray, max_frames: int = 100) -> np.ndarray:
    """A subsample of an episode's depth maps as metres [N, 1, h, w] (as `image_sample`)."""
    step = max(1, len(depths) // max_frames)
    return (depths[::step, ::2, ::2].astype(np.float64) / 1000.0)[:, None]


def depth_png(depth_mm: np.ndarray) -> bytes:
    """One depth map as a 16-bit grayscale PNG (millimetres), lossless."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(depth_mm, dtype=np.uint16)).save(buf, format="PNG")
    return buf.getvalue()


def episode_stats(columns: dict[str, np.ndarray], demo: Demo) -> dict[str, dict[str, Any]]:
    stats = {key: feature_stats(image_sample(demo.frames[key]), (0, 2, 3), True) for key in CAMERA_KEYS.values()}
    for key, d in (demo.depths or {}).items():
        stats[key] = feature_stats(depth_sample(d), (0, 2, 3), True)
    for name, values in columns.items():
        stats[name] = feature_stats(values.astype(np.float64) if values.ndim == 2 else values[:, None], 0, False)
    return stats


def to_json(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: to_json(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def fixed_list(values: np.ndarray) -> pa.Array:
    """[N, D] float32 as a parquet FixedSizeList<float32>[D] column (how lerobot stores vectors)."""
    flat = pa.array(np.ascontiguousarray(values, dtype=np.float32).reshape(-1), type=pa.float32())
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def write_dataset(root: pathlib.Path, demos: list[Demo], fps: int, size: int, vcodec: str) -> dict[str, Any]:
    if root.exists():
        shutil.rmtree(root)
    (root / "meta").mkdir(parents=True)
    tasks: dict[str, int] = {}
    for d in demos:
        tasks.setdefault(d.task, len(tasks))

    encoders = {key: VideoEncoder(root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0), size, fps, vcodec)
                for key in CAMERA_KEYS.values()}
    all_columns: list[dict[str, np.ndarray]] = []
    episode_rows: list[dict[str, Any]] = []
    samples: dict[str, list[np.ndarray]] = {key: [] for key in CAMERA_KEYS.values()}
    with_depth = demos[0].depths is not None
    depth_bytes: dict[str, list[bytes]] = {key: [] for key in DEPTH_KEYS.values()} if with_depth else {}
    depth_samples: dict[str, list[np.ndarray]] = {key: [] for key in depth_bytes}
    index = 0
    try:
        for e, demo in enumerate(demos):
            n = len(demo.states)
            cols = frame_columns(demo, e, index, tasks[demo.task], fps)
            all_columns.append(cols)
            row: dict[str, Any] = {
                "episode_index": e,
                "tasks": [demo.task],
                "length": n,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": index,
                "dataset_to_index": index + n,
            }
            for key, enc in encoders.items():
                start = enc.frames / fps
                enc.add(demo.frames[key])
                samples[key].append(image_sample(demo.frames[key]))
                row[f"videos/{key}/chunk_index"] = 0
                row[f"videos/{key}/file_index"] = 0
                row[f"videos/{key}/from_timestamp"] = start
                row[f"videos/{key}/to_timestamp"] = start + n / fps
            for key in depth_bytes:
                assert demo.depths is not None, "every episode records depth or none does"
                depth_bytes[key].extend(depth_png(d) for d in demo.depths[key])
                depth_samples[key].append(depth_sample(demo.depths[key]))
            for feature, st in episode_stats(cols, demo).items():
                for stat, value in st.items():
                    row[f"stats/{feature}/{stat}"] = to_json(value)
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
            episode_rows.append(row)
            index += n
    finally:
        for enc in encoders.values():
            enc.close()

    # Frames: all episodes in one file.
    merged = {k: np.concatenate([c[k] for c in all_columns]) for k in all_columns[0]}
    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])  # lerobot's Image()
    depth_columns = {key: pa.array([{"bytes": b, "path": None} for b in v], type=image_type)
                     for key, v in depth_bytes.items()}
    table = pa.table({
        **depth_columns,
        "observation.state": fixed_list(merged["observation.state"]),
        "action": fixed_list(merged["action"]),
        "timestamp": pa.array(merged["timestamp"], type=pa.float32()),
        "frame_index": pa.array(merged["frame_index"], type=pa.int64()),
        "episode_index": pa.array(merged["episode_index"], type=pa.int64()),
        "index": pa.array(merged["index"], type=pa.int64()),
        "task_index": pa.array(merged["task_index"], type=pa.int64()),
    })
    data_file = root / DATA_PATH.format(chunk_index=0, file_index=0)
    data_file.parent.mkdir(parents=True)
    pq.write_table(table, data_file)

    episodes_file = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_file.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), episodes_file)

    # Tasks: pandas writes its DataFrame (index "task", column "task_index") like this.
    names = list(tasks)
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    tasks_table = pa.table({"task_index": pa.array([tasks[t] for t in names], type=pa.int64()),
                            "task": pa.array(names, type=pa.string())})
    tasks_table = tasks_table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(tasks_table, root / "meta" / "tasks.parquet")

    # Dataset statistics: exact over all frames (images over the same subsample as the episodes).
    stats: dict[str, Any] = {key: feature_stats(np.concatenate(s), (0, 2, 3), True)
                             for key, s in {**samples, **depth_samples}.items()}
    for name, values in merged.items():
        stats[name] = feature_stats(values.astype(np.float64) if values.ndim == 2 else values[:, None], 0, False)
    (root / "meta" / "stats.json").write_text(json.dumps(to_json(stats), indent=4))

    codec = "av1" if vcodec == "libsvtav1" else "h264"
    video_feature = {
        "dtype": "video",
        "shape": [size, size, 3],
        "names": ["height", "width", "channels"],
        "info": {"video.height": size, "video.width": size, "video.codec": codec, "video.pix_fmt": "yuv420p",
                 "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False},
    }
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}  # noqa: E731
    # Depth: lerobot "image" features (PNG in the parquet), single channel, 16 bit, millimetres;
    # the pinhole intrinsics of the camera at this size in the feature's info.
    depth_features = {
        key: {"dtype": "image", "shape": [size, size, 1], "names": ["height", "width", "channels"],
              "info": {"depth.unit": "mm", "depth.encoding": "png uint16", "depth.camera": cam,
                       "depth.intrinsics": demos[0].intrinsics[key] if demos[0].intrinsics else None,
                       "depth.privileged": "simulator render (MuJoCo z-buffer to metres), not a sensor"}}
        for cam, key in DEPTH_KEYS.items() if key in depth_bytes
    }
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "panda",
        "total_episodes": len(demos),
        "total_frames": index,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(demos)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": {
            **{key: video_feature for key in CAMERA_KEYS.values()},
            **depth_features,
            "observation.state": {"dtype": "float32", "shape": [8], "names": STATE_NAMES},
            "action": {"dtype": "float32", "shape": [7], "names": ACTION_NAMES},
            "timestamp": scalar("float32"),
            "frame_index": scalar("int64"),
            "episode_index": scalar("int64"),
            "index": scalar("int64"),
            "task_index": scalar("int64"),
        },
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return info


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, default=None, help="dataset folder (replaced; required but with --parts-only)")
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--tasks", default=None, help="comma-separated task ids (default: all)")
    ap.add_argument("--episodes-per-task", type=int, default=1)
    ap.add_argument("--max-attempts", type=int, default=None, help="tries per task (default: 3 x episodes)")
    ap.add_argument("--max-steps", type=int, default=220)
    ap.add_argument("--render-size", type=int, default=256)
    ap.add_argument("--fps", type=int, default=sim.CONTROL_HZ)
    ap.add_argument("--vcodec", default="libsvtav1", choices=["libsvtav1", "libx264"])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--replay", action="store_true", help="physics-only attempts, cameras only for the successes")
    ap.add_argument("--report", type=pathlib.Path, default=None, help="write attempts, successes and lengths as JSON")
    ap.add_argument("--init-states", choices=["from_end", "from_start"], default="from_end",
                    help="take the task's init states from the last backwards (default: evaluation takes them "
                         "from the first on, so the two stay apart) or from the first on")
    ap.add_argument("--depth", action="store_true",
                    help="also record each camera's metric depth (observation.depth.*, 16-bit PNG mm, privileged)")
    ap.add_argument("--init-state", type=int, default=None,
                    help="start every attempt from this one init state (the overfit check) instead of --init-states")
    ap.add_argument("--action-noise", type=float, default=0.0,
                    help="std of the noise added to the executed motion actions of every attempt but each task's "
                         "first (the recorded action stays the oracle's: recoveries, DART)")
    ap.add_argument("--parts", type=pathlib.Path, default=None,
                    help="keep every finished attempt here (an npz per kept demo, attempts.jsonl) and resume from "
                         "what is there; the dataset is written from all kept demos at the end")
    ap.add_argument("--parts-only", action="store_true",
                    help="only fill --parts and write no dataset: several recorders on disjoint --tasks share one "
                         "--parts side by side, then one run over all the tasks writes the dataset from it")
    args = ap.parse_args(argv)
    if args.parts_only and not args.parts:
        raise SystemExit("--parts-only needs --parts (where the attempts are kept)")
    if args.out is None and not args.parts_only:
        raise SystemExit("--out is required (the dataset folder), unless --parts-only")
    if args.parts and args.replay:
        raise SystemExit("--parts records live attempts; it cannot be combined with --replay")
    if args.action_noise < 0:
        raise SystemExit(f"--action-noise {args.action_noise}: must be >= 0")
    if args.action_noise > 0 and args.replay:
        raise SystemExit("--action-noise records live attempts; it cannot be combined with --replay")
    if shutil.which("ffmpeg") is None:
        raise SystemExit("the dataset writer needs the ffmpeg CLI (apt-get install -y ffmpeg)")

    def init_for(trial: int, count: int) -> int:
        return args.init_state if args.init_state is not None else init_state_index(trial, count, args.init_states)

    suite = sim.load_suite(args.suite)
    task_ids = [int(t) for t in args.tasks.split(",")] if args.tasks else list(range(suite.n_tasks))
    attempts_max = args.max_attempts or 3 * args.episodes_per_task
    np.random.seed(args.seed)
    started = time.perf_counter()
    demos: list[Demo] = []
    report_tasks = []
    init_state_counts: dict[int, int] = {}
    for task_id in task_ids:
        task = suite.get_task(task_id)
        init_states = suite.get_task_init_states(task_id)
        init_state_counts[task_id] = len(init_states)
        kept, tried = load_parts(args.parts, task_id) if args.parts else ([], [])
        if kept or tried:
            log(f"task {task_id}: resuming after {len(tried)} attempts ({len(kept)} kept) from {args.parts}")
        if len(kept) >= args.episodes_per_task or len(tried) >= attempts_max:
            demos.extend(kept[: args.episodes_per_task])
            report_tasks.append({"task_id": task_id, "task": task.language, "attempts": len(tried),
                                 "kept": len(kept[: args.episodes_per_task]),
                                 "success_rate": len(kept) / len(tried) if tried else 0.0, "attempt_log": tried})
            continue
        env = sim.make_env(task, args.render_size, args.seed, depth=args.depth)
        try:
            for trial in range(len(tried), attempts_max):
                if len(kept) == args.episodes_per_task:
                    break
                if args.parts:
                    # Each attempt's scene randomness from its own seed, so a resumed recording
                    # records what an uninterrupted one would have.
                    np.random.seed([args.seed, task_id, trial])
                if args.init_state is not None and not 0 <= args.init_state < len(init_states):
                    raise SystemExit(f"--init-state {args.init_state}: task {task_id} has {len(init_states)} init states")
                init_index = init_for(trial, len(init_states))
                init = init_states[init_index]
                t0 = time.perf_counter()
                scene_rng = np.random.get_state()
                env.reset()
                if args.replay:
                    ep = oracle.rollout(env, init, task_id, trial, args.max_steps)
                    demo = None
                    if ep.success:
                        np.random.set_state(scene_rng)  # the same scene again
                        env.reset()
                        demo, _ = record(env, init, ep.actions, args.max_steps, task_id, trial, task.language,
                                         depth=args.depth)
                else:
                    noise = args.action_noise if trial > 0 else 0.0
                    rng = np.random.default_rng([args.seed, task_id, trial])
                    demo, ep = record(env, init, None, args.max_steps, task_id, trial, task.language, noise, rng,
                                      depth=args.depth)
                assert ep is not None
                tried.append({"trial": trial, "init_state": init_index, "success": demo is not None,
                              "action_noise": args.action_noise if trial > 0 else 0.0,
                              "steps": ep.steps, "phases": ep.phases,
                              "wall_s": time.perf_counter() - t0})
                log(f"task {task_id} trial {trial}: {'kept' if demo else 'failed'} ({ep.steps} steps, "
                    f"{time.perf_counter() - t0:.1f} s)")
                if args.parts:
                    save_part(args.parts, task_id, tried[-1], demo)
                if demo is not None:
                    kept.append(demo)
        finally:
            env.close()
        demos.extend(kept)
        report_tasks.append({"task_id": task_id, "task": task.language, "attempts": len(tried), "kept": len(kept),
                             "success_rate": len(kept) / len(tried) if tried else 0.0, "attempt_log": tried})
    if args.parts_only:
        for t in report_tasks:
            log(f"task {t['task_id']}: {t['kept']} kept of {t['attempts']} attempts in {args.parts}")
        return 0
    if not demos:
        raise SystemExit("no successful episode: nothing to write")
    info = write_dataset(args.out, demos, args.fps, args.render_size, args.vcodec)
    report = {
        "dataset": str(args.out),
        "suite": args.suite,
        "fps": args.fps,
        "render_size": args.render_size,
        "vcodec": args.vcodec,
        "mode": "replay" if args.replay else "direct",
        "total_episodes": info["total_episodes"],
        "total_frames": info["total_frames"],
        "init_states": args.init_states if args.init_state is None else f"fixed {args.init_state}",
        "action_noise": args.action_noise,
        "episodes": [{"episode_index": i, "task_id": d.task_id, "trial": d.trial,
                      "init_state": init_for(d.trial, init_state_counts[d.task_id]),
                      "task": d.task,
                      "length": len(d.states), "first_state": d.states[0].tolist(), "first_action": d.actions[0].tolist(),
                      "last_action": d.actions[-1].tolist()} for i, d in enumerate(demos)],
        "tasks": report_tasks,
        "wall_s": time.perf_counter() - started,
    }
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps(report, indent=1))
    log(f"wrote {info['total_episodes']} episodes, {info['total_frames']} frames to {args.out} "
        f"({report['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
