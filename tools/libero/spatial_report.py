"""The tables of issue 15 §3 (tools/libero/spatial.sh): per model, success per task and overall
with 95 % Wilson intervals, mean steps, policy latency, geometry routes and cache counts, and the
training curve; the loss curves of all models in one SVG.

Reads WORK/eval/<model>/task<T>.json (`strata eval libero --out`, one per task),
WORK/eval/<model>/open_loop.json (`strata eval open-loop --dev-of`: action errors on the
demonstrations the run held out) and WORK/<model>/metrics.jsonl (`strata train`). Writes <out-prefix>_<model>.json per model,
<out-prefix>_summary.json, <out-prefix>_loss.svg, and prints the Markdown tables.

Usage: python spatial_report.py --work target/spatial --out-prefix bench/results/libero_spatial
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from typing import Any

MODELS = ("base", "base-continued", "strata-depth", "single-task", "single-task-continued", "single-task-depth")
# Each branch continues from its parent's last update (tools/libero/spatial.sh, task0_branches.sh).
PARENT = {"base-continued": "base", "strata-depth": "base", "single-task-continued": "single-task",
          "single-task-depth": "single-task"}


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95 % Wilson score interval of a success rate (Wilson 1927)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def rate(successes: int, n: int) -> dict[str, Any]:
    lo, hi = wilson(successes, n)
    return {"successes": successes, "trials": n, "success_rate": successes / n if n else None,
            "wilson95": [lo, hi]}


def curve(run: pathlib.Path) -> dict[str, list]:
    """Training action loss (every logged update: π0's flow loss, OFT's L1) and dev loss (every
    evaluation) of one run."""
    train, dev = [], []
    path = run / "metrics.jsonl"
    if not path.exists():
        return {"train": [], "dev": []}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if r.get("kind") == "train":
            train.append([r["step"], r["flow"] if "flow" in r else r["l1"]])
        elif r.get("kind") == "dev":
            dev.append([r["step"], r["dev_loss"]])
    return {"train": train, "dev": dev}


def model_result(work: pathlib.Path, model: str) -> dict[str, Any] | None:
    files = sorted((work / "eval" / model).glob("task*.json"))
    if not files:
        return None
    episodes = []
    for f in files:
        episodes.extend(json.loads(f.read_text())["episodes"])
    tasks = []
    for t in sorted({e["task_id"] for e in episodes}):
        eps = [e for e in episodes if e["task_id"] == t]
        tasks.append({"task_id": t, "task": eps[0]["task"], **rate(sum(e["success"] for e in eps), len(eps)),
                      "mean_steps": sum(e["steps"] for e in eps) / len(eps),
                      "init_states": sorted(e["init_state"] for e in eps)})
    routes: dict[str, int] = {}
    for e in episodes:
        for k, v in (e.get("routes") or {}).items():
            routes[k] = routes.get(k, 0) + v
    cache = {k: sum((e.get("cache") or {}).get(k, 0) for e in episodes) for k in ("hits", "writes", "router_skips")}
    cache["peak_entries"] = max(((e.get("cache") or {}).get("peak_entries", 0) for e in episodes), default=0)
    queries = sum(e["queries"] for e in episodes)
    policy_ms = sum(e["policy_ms"] for e in episodes)
    # Where the failures stopped: the furthest milestone of each failed episode (progress.py).
    stopped: dict[str, int] = {}
    for e in episodes:
        p = e.get("progress")
        if p and not e["success"]:
            stopped[p["furthest"]] = stopped.get(p["furthest"], 0) + 1
    return {
        "model": model,
        "overall": {**rate(sum(e["success"] for e in episodes), len(episodes)),
                    "mean_steps": sum(e["steps"] for e in episodes) / len(episodes),
                    "queries": queries,
                    "policy_ms_per_query": policy_ms / queries if queries else None,
                    "errors": sum(e["error"] is not None for e in episodes)},
        "tasks": tasks,
        "failures_furthest_milestone": stopped,
        "routes": routes,
        "cache": cache,
        "open_loop_held_out": open_loop(work / "eval" / model / "open_loop.json"),
        "training": curve(work / model),
    }


def open_loop(path: pathlib.Path) -> dict[str, Any] | None:
    """Mean absolute error per action dim on the held-out demonstrations (first action and chunk)."""
    if not path.exists():
        return None
    r = json.loads(path.read_text())
    o = r["overall"]
    return {"episodes": [e["episode"] for e in r["episodes"]], "queries": o["queries"],
            "action_names": r.get("action_names"), "first_action_mae": o["first_action_mae"],
            "chunk_mae": o["chunk_mae"]}


def loss_svg(curves: dict[str, dict[str, list]], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for model in MODELS:
        c = curves.get(model)
        if not c or not c["train"]:
            continue
        parent = curves.get(PARENT.get(model, ""), {}).get("train")
        offset = parent[-1][0] if parent else 0
        steps = [s + offset for s, _ in c["train"]]
        loss = [v for _, v in c["train"]]
        k = max(1, len(loss) // 200)
        smooth = [sum(loss[i:i + k]) / len(loss[i:i + k]) for i in range(0, len(loss), k)]
        ax.plot(steps[::k], smooth, label=f"{model} (train)")
        if c["dev"]:
            ax.plot([s + offset for s, _ in c["dev"]], [v for _, v in c["dev"]], "o--", ms=3,
                    label=f"{model} (dev)")
    ax.set_xlabel("update")
    ax.set_ylabel("flow-matching loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=pathlib.Path, required=True)
    ap.add_argument("--out-prefix", required=True)
    args = ap.parse_args(argv)
    results = {m: r for m in MODELS if (r := model_result(args.work, m)) is not None}
    if not results:
        raise SystemExit(f"no evaluation results under {args.work}/eval")
    for m, r in results.items():
        pathlib.Path(f"{args.out_prefix}_{m}.json").write_text(json.dumps(r, indent=1))
    summary = {m: {"overall": r["overall"], "per_task": {t["task_id"]: t["success_rate"] for t in r["tasks"]}}
               for m, r in results.items()}
    pathlib.Path(f"{args.out_prefix}_summary.json").write_text(json.dumps(summary, indent=1))
    loss_svg({m: curve(args.work / m) for m in MODELS}, pathlib.Path(f"{args.out_prefix}_loss.svg"))

    pct = lambda x: "-" if x is None else f"{100 * x:.0f}"  # noqa: E731
    print("| model | episodes | success % | 95 % Wilson | mean steps | policy ms/query |")
    print("|---|---:|---:|---|---:|---:|")
    for m, r in results.items():
        o = r["overall"]
        lo, hi = o["wilson95"]
        print(f"| {m} | {o['trials']} | {pct(o['success_rate'])} | {pct(lo)}–{pct(hi)} | {o['mean_steps']:.0f} | "
              f"{o['policy_ms_per_query']:.0f} |")
    print()
    print("| task | " + " | ".join(results) + " |")
    print("|---" * (len(results) + 1) + "|")
    for t in range(10):
        cells = []
        for r in results.values():
            row = next((x for x in r["tasks"] if x["task_id"] == t), None)
            cells.append("-" if row is None else f"{row['successes']}/{row['trials']}")
        print(f"| {t} | " + " | ".join(cells) + " |")
    print()
    print("failed episodes by the furthest milestone they reached (none: never near the bowl; reached: no grasp; "
          "held: not carried over the plate; over_plate: not placed):")
    print("| model | none | reached | held | over_plate |")
    print("|---|---:|---:|---:|---:|")
    for m, r in results.items():
        f = r["failures_furthest_milestone"]
        print(f"| {m} | " + " | ".join(str(f.get(k, 0)) for k in ("none", "reached", "held", "over_plate")) + " |")
    held = {m: r["open_loop_held_out"] for m, r in results.items() if r["open_loop_held_out"]}
    if held:
        print()
        print("open loop on the held-out demonstrations, mean absolute error of the first action per dim:")
        names = next(iter(held.values()))["action_names"] or [f"a{i}" for i in range(7)]
        print("| model | queries | " + " | ".join(names) + " |")
        print("|---|---:" + "|---:" * len(names) + "|")
        for m, h in held.items():
            print(f"| {m} | {h['queries']} | " + " | ".join(f"{v:.3f}" for v in h["first_action_mae"]) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
