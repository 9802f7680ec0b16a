"""The tables of issue 15 §3 (tools/libero/spatial.sh): per model, success per task and overall
with 95 % Wilson intervals, mean steps, policy latency, geometry routes and cache counts, and the
training curve; the loss curves of all models in one SVG.

Reads WORK/eval/<model>/task<T>.json (`strata eval libero --out`, one per task),
WORK/eval/<model>/open_loop.json (`strata eval open-loop --dev-of`: action errors on the
demonstrations the run held out) and WORK/<model>/metrics.jsonl (`strata train`). Writes <out-prefix>_<model>.json per model,
<out-prefix>_summary.json ({"models": overall and per-task success, "comparisons"}),
<out-prefix>_loss.svg, and prints the Markdown tables.

Comparisons (in the summary): each branch against its sibling or parent. Both are evaluated from
the same init states with the same simulator seed, so episodes pair up by (task, init state):
McNemar's exact test on the discordant pairs is the test that uses that; Fisher's exact test
(unpaired) and Newcombe's hybrid-score interval of the difference in success rate are beside it.

Usage: python spatial_report.py --work target/spatial --out-prefix bench/results/libero_spatial
       python spatial_report.py --self-check   (the statistics against published values)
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


# (model, against): what each comparison asks. The branches share a parent and an update budget.
COMPARISONS = (("strata-depth", "base-continued"), ("base-continued", "base"),
               ("single-task-depth", "single-task-continued"), ("single-task-continued", "single-task"))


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


def episodes_of(work: pathlib.Path, model: str) -> list[dict[str, Any]]:
    """Every evaluated episode of `model` (all its task files), in task order."""
    episodes = []
    for f in sorted((work / "eval" / model).glob("task*.json")):
        episodes.extend(json.loads(f.read_text())["episodes"])
    return episodes


def fisher_exact(a: int, n_a: int, b: int, n_b: int) -> float:
    """Two-sided p of Fisher's exact test on a/n_a against b/n_b successes: the probability, with
    the margins fixed, of every table no more likely than the observed one."""
    k, n = a + b, n_a + n_b

    def prob(x: int) -> float:
        return math.comb(n_a, x) * math.comb(n_b, k - x) / math.comb(n, k)

    seen = prob(a)
    return min(1.0, sum(p for x in range(max(0, k - n_b), min(k, n_a) + 1) if (p := prob(x)) <= seen * (1 + 1e-9)))


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided p of McNemar's exact test: the discordant pairs as a fair coin's tosses."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    return min(1.0, 2 * sum(math.comb(n, x) for x in range(min(only_a, only_b) + 1)) / 2**n)


def newcombe(a: int, n_a: int, b: int, n_b: int) -> tuple[float, float]:
    """95 % interval of the difference a/n_a − b/n_b (Newcombe 1998, method 10: Wilson intervals)."""
    p, q = a / n_a, b / n_b
    (l1, u1), (l2, u2) = wilson(a, n_a), wilson(b, n_b)
    d = p - q
    return d - math.hypot(p - l1, u2 - q), d + math.hypot(u1 - p, q - l2)


def compare(work: pathlib.Path, model: str, against: str) -> dict[str, Any] | None:
    """`model` against `against` on the episodes both ran (paired by task and init state)."""
    outcome = {m: {(e["task_id"], e["init_state"]): bool(e["success"]) for e in episodes_of(work, m)}
               for m in (model, against)}
    pairs = sorted(outcome[model].keys() & outcome[against].keys())
    if not pairs:
        return None
    a = sum(outcome[model][k] for k in pairs)
    b = sum(outcome[against][k] for k in pairs)
    only_a = sum(outcome[model][k] and not outcome[against][k] for k in pairs)
    only_b = sum(outcome[against][k] and not outcome[model][k] for k in pairs)
    n = len(pairs)
    return {"model": model, "against": against, "paired_episodes": n, "successes": [a, b],
            "difference": (a - b) / n, "difference_ci95_newcombe": newcombe(a, n, b, n),
            "discordant": {"only_model": only_a, "only_against": only_b},
            "mcnemar_exact_p": mcnemar_exact(only_a, only_b), "fisher_exact_p": fisher_exact(a, n, b, n)}


def furthest(episodes: list[dict[str, Any]]) -> dict[str, int]:
    """Where the failures stopped: how many failed episodes got furthest to each milestone (progress.py)."""
    stopped: dict[str, int] = {}
    for e in episodes:
        p = e.get("progress")
        if p and not e["success"]:
            stopped[p["furthest"]] = stopped.get(p["furthest"], 0) + 1
    return stopped


def model_result(work: pathlib.Path, model: str) -> dict[str, Any] | None:
    episodes = episodes_of(work, model)
    if not episodes:
        return None
    tasks = []
    for t in sorted({e["task_id"] for e in episodes}):
        eps = [e for e in episodes if e["task_id"] == t]
        tasks.append({"task_id": t, "task": eps[0]["task"], **rate(sum(e["success"] for e in eps), len(eps)),
                      "mean_steps": sum(e["steps"] for e in eps) / len(eps),
                      "init_states": sorted(e["init_state"] for e in eps),
                      "failures_furthest_milestone": furthest(eps)})
    routes: dict[str, int] = {}
    for e in episodes:
        for k, v in (e.get("routes") or {}).items():
            routes[k] = routes.get(k, 0) + v
    cache = {k: sum((e.get("cache") or {}).get(k, 0) for e in episodes) for k in ("hits", "writes", "router_skips")}
    cache["peak_entries"] = max(((e.get("cache") or {}).get("peak_entries", 0) for e in episodes), default=0)
    queries = sum(e["queries"] for e in episodes)
    policy_ms = sum(e["policy_ms"] for e in episodes)
    stopped = furthest(episodes)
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


def self_check() -> None:
    """The statistics against published values, and the pairing on a made-up evaluation."""
    import tempfile

    close = lambda x, y: abs(x - y) < 5e-5  # noqa: E731
    # Newcombe (1998), Statistics in Medicine 17:873, example (a): 56/70 against 48/80, method 10.
    lo, hi = newcombe(56, 70, 48, 80)
    assert close(lo, 0.0524) and close(hi, 0.3339), (lo, hi)
    # Fisher's exact test, 7/10 against 3/10 (R's fisher.test: 0.1789); 10/10 against 0/10: 2 / C(20, 10).
    assert close(fisher_exact(7, 10, 3, 10), 0.1789), fisher_exact(7, 10, 3, 10)
    assert abs(fisher_exact(10, 10, 0, 10) - 2 / math.comb(20, 10)) < 1e-12
    assert fisher_exact(0, 10, 0, 10) == 1.0
    # McNemar exact: 1 against 6 discordant pairs, 2 (1 + 7) / 2^7.
    assert mcnemar_exact(1, 6) == 0.125 and mcnemar_exact(0, 0) == 1.0
    with tempfile.TemporaryDirectory() as tmp:
        work = pathlib.Path(tmp)
        outcomes = {"strata-depth": [(0, 0, True), (0, 1, True), (1, 0, False), (1, 5, True)],
                    "base-continued": [(0, 0, False), (0, 1, True), (1, 0, False), (1, 1, True)]}
        for model, eps in outcomes.items():
            (work / "eval" / model).mkdir(parents=True)
            for t in (0, 1):
                rows = [{"task_id": t, "init_state": i, "success": ok} for t_, i, ok in eps if t_ == t]
                (work / "eval" / model / f"task{t}.json").write_text(json.dumps({"episodes": rows}))
        c = compare(work, "strata-depth", "base-continued")
        assert c is not None
        # Paired on (0, 0), (0, 1), (1, 0): init state 5 and 1 of task 1 ran on one side only.
        assert c["paired_episodes"] == 3 and c["successes"] == [2, 1], c
        assert c["discordant"] == {"only_model": 1, "only_against": 0}, c
    print("ok: Newcombe, Fisher and McNemar match the published values; episodes pair by task and init state")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=pathlib.Path)
    ap.add_argument("--out-prefix")
    ap.add_argument("--self-check", action="store_true", help="check the statistics and exit")
    args = ap.parse_args(argv)
    if args.self_check:
        self_check()
        return 0
    if args.work is None or args.out_prefix is None:
        ap.error("--work and --out-prefix are required (or --self-check)")
    results = {m: r for m in MODELS if (r := model_result(args.work, m)) is not None}
    if not results:
        raise SystemExit(f"no evaluation results under {args.work}/eval")
    for m, r in results.items():
        pathlib.Path(f"{args.out_prefix}_{m}.json").write_text(json.dumps(r, indent=1))
    # Models evaluated in another work folder (e.g. the single-task runs, whose result files are
    # committed) keep their entries in the summary and their curves in the SVG.
    earlier = {m: json.loads(f.read_text()) for m in MODELS
               if m not in results and (f := pathlib.Path(f"{args.out_prefix}_{m}.json")).exists()}
    summary: dict[str, Any] = {m: {"overall": r["overall"],
                                   "per_task": {t["task_id"]: t["success_rate"] for t in r["tasks"]}}
                               for m, r in {**earlier, **results}.items()}
    comparisons = [c for m, o in COMPARISONS if m in results and o in results
                   and (c := compare(args.work, m, o)) is not None]
    summary = {"models": {m: summary[m] for m in MODELS if m in summary}, "comparisons": comparisons}
    pathlib.Path(f"{args.out_prefix}_summary.json").write_text(json.dumps(summary, indent=1))
    curves = {m: earlier[m]["training"] if m in earlier else curve(args.work / m) for m in MODELS}
    loss_svg(curves, pathlib.Path(f"{args.out_prefix}_loss.svg"))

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
    if comparisons:
        print()
        print("paired by (task, init state): difference in success rate with Newcombe's 95 % interval, "
              "discordant pairs, McNemar's exact p, Fisher's exact p:")
        print("| model | against | pairs | successes | difference | 95 % interval | only model / only against | McNemar p | Fisher p |")
        print("|---|---|---:|---|---:|---|---|---:|---:|")
        for c in comparisons:
            lo, hi = c["difference_ci95_newcombe"]
            d = c["discordant"]
            print(f"| {c['model']} | {c['against']} | {c['paired_episodes']} | {c['successes'][0]} vs {c['successes'][1]} | "
                  f"{100 * c['difference']:+.0f} pp | {100 * lo:+.0f} to {100 * hi:+.0f} pp | "
                  f"{d['only_model']} / {d['only_against']} | {c['mcnemar_exact_p']:.2g} | {c['fisher_exact_p']:.2g} |")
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
