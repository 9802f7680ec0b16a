"""Writes the 40 instructions of LIBERO's four standard suites, as the official package defines
them (`libero.libero.benchmark`, task `language`), to crates/data/src/libero_tasks.json.

strata uses the table to tell an episode's suite from its instruction (LeRobot LIBERO datasets
carry the instruction, not the suite) and tests its instruction prior on all 40.

Usage: target/libero-venv/bin/python tools/libero_tasks.py   (tools/test.sh makes that venv)
"""
import json
import pathlib

from libero.libero import benchmark

SUITES = ["libero_spatial", "libero_object", "libero_goal", "libero_10"]

suites = benchmark.get_benchmark_dict()
table = {}
for name in SUITES:
    suite = suites[name]()
    table[name] = [suite.get_task(i).language for i in range(suite.n_tasks)]
out = pathlib.Path(__file__).resolve().parent.parent / "crates/data/src/libero_tasks.json"
out.write_text(json.dumps(table, indent=1) + "\n")
print(f"wrote {out}: {sum(len(v) for v in table.values())} instructions")
