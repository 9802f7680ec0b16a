"""The overfit check's result (tools/libero/overfit.sh): success, and how closely the served policy
followed its demonstrations.

For every step at which the evaluation client queried the policy (every 5 actions, openpi's
protocol), the end effector's position is compared with the clean demonstration (the first
episode, no action noise) at the same step, and with the nearest demonstration at that step
(the noisy ones show nearby paths). Both start from the same init state after the same 10
settle steps, so step k of the evaluation and frame k of a demonstration are the same moment.
The gripper opening (sum of the two finger qpos) is reported beside it: the first try of this
check grasped 6 mm off and the gripper stalled half closed.

Usage: python overfit_report.py --demos DIR --demos-report R.json --eval EVAL.json
           --frames FRAMES --run RUN --out RESULT.json
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np
import pyarrow.parquet as pq


def demo_states(root: pathlib.Path) -> list[np.ndarray]:
    """observation.state per episode, in frame order."""
    table = pq.read_table(sorted((root / "data").rglob("*.parquet")))
    ep = np.asarray(table.column("episode_index").to_pylist())
    idx = np.asarray(table.column("frame_index").to_pylist())
    states = np.asarray(table.column("observation.state").to_pylist(), dtype=np.float64)
    out = []
    for e in sorted(set(ep.tolist())):
        sel = np.flatnonzero(ep == e)
        out.append(states[sel[np.argsort(idx[sel])]])
    return out


def flow_losses(run: pathlib.Path) -> list[tuple[int, float]]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    recs = [json.loads(line) for line in lines if line.strip()]
    return [(r["step"], r["flow"]) for r in recs if r.get("kind") == "train"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", type=pathlib.Path, required=True)
    ap.add_argument("--demos-report", type=pathlib.Path, required=True)
    ap.add_argument("--eval", type=pathlib.Path, required=True)
    ap.add_argument("--frames", type=pathlib.Path, required=True)
    ap.add_argument("--run", type=pathlib.Path, required=True)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    args = ap.parse_args(argv)

    demos = demo_states(args.demos)
    demo_report = json.loads(args.demos_report.read_text())
    noise = [a.get("action_noise", 0.0) for t in demo_report["tasks"] for a in t["attempt_log"] if a["success"]]
    clean = demos[0]
    evaluation = json.loads(args.eval.read_text())
    episodes = []
    for ep_dir in sorted(args.frames.rglob("episode.json")):
        rec = json.loads(ep_dir.read_text())
        steps, states = rec["steps"], np.asarray(rec["states"], dtype=np.float64)
        rows = []
        for k, s in zip(steps, states):
            row = {"step": k, "eef": s[:3].round(4).tolist(), "gripper_gap": round(float(s[6] - s[7]), 4)}
            if k < len(clean):
                row["to_clean_mm"] = round(1000 * float(np.linalg.norm(s[:3] - clean[k, :3])), 2)
                row["clean_gripper_gap"] = round(float(clean[k, 6] - clean[k, 7]), 4)
            near = [np.linalg.norm(s[:3] - d[k, :3]) for d in demos if k < len(d)]
            if near:
                row["to_nearest_mm"] = round(1000 * float(min(near)), 2)
            rows.append(row)
        episodes.append({"trial": rec["trial"], "success": rec.get("success"), "queries": len(rows), "tracking": rows})

    losses = flow_losses(args.run)
    last = [f for _, f in losses[-10:]]
    result = {
        "what": "overfit check (issue 15): small pi0 without geometry trained on oracle demonstrations of "
                "LIBERO-Spatial task 0 from init state 0, served by strata serve, evaluated from that init state",
        "command": "tools/libero/overfit.sh",
        "demonstrations": {
            "episodes": len(demos), "lengths": [len(d) for d in demos], "action_noise": noise,
            "render_size": demo_report.get("render_size"),
        },
        "training": {
            "config": json.loads((args.run / "config.json").read_text()),
            "updates": losses[-1][0] if losses else 0,
            "flow_loss_last_10_updates": float(np.mean(last)) if last else None,
            "flow_loss_curve": [[s, round(f, 5)] for s, f in losses[::max(1, len(losses) // 50)]],
        },
        "evaluation": {
            "suite_summary": evaluation.get("suite_summary"),
            "tasks": evaluation.get("tasks"),
            "episodes": [{k: e.get(k) for k in ("task", "trial", "init_state", "success", "steps", "error")}
                         for e in evaluation.get("episodes", [])],
        },
        "tracking": episodes,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    for e in episodes:
        errs = [r["to_clean_mm"] for r in e["tracking"] if "to_clean_mm" in r]
        nearest = [r["to_nearest_mm"] for r in e["tracking"] if "to_nearest_mm" in r]
        print(f"trial {e['trial']}: success {e['success']}, {e['queries']} queries; eef to clean demo "
              f"median {np.median(errs) if errs else float('nan'):.1f} mm, max {max(errs) if errs else float('nan'):.1f} mm; "
              f"to nearest demo median {np.median(nearest) if nearest else float('nan'):.1f} mm")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
