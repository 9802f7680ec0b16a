"""Runs one of the PyTorch timing scripts under `torch.autocast("cpu", dtype=torch.bfloat16)`:
issue 16's PyTorch bf16 column (the official code as a user would run it in bf16 on the CPU:
linear layers and matmuls in bf16 through oneDNN, the ops autocast keeps in f32 in f32).

    python torch_autocast.py SCRIPT [ARGS...]

The script sees ARGS as its own argv; its JSON line gains "autocast": "bf16"."""
import contextlib
import io
import json
import runpy
import sys

import torch

script = sys.argv[1]
sys.argv = sys.argv[1:]
out = io.StringIO()
with torch.autocast("cpu", dtype=torch.bfloat16), contextlib.redirect_stdout(out):
    runpy.run_path(script, run_name="__main__")
lines = out.getvalue().splitlines()
print("\n".join(lines[:-1]))
result = json.loads(lines[-1])
result["autocast"] = "bf16"
print(json.dumps(result))
