"""Writes the two OFT head files the way vla-scripts/finetune.py saves them, from the tiny golden
fixture's weights, for strata's checkpoint-folder tests.

finetune.py's `save_training_checkpoint` calls `torch.save(module.state_dict(), path)` on the
DDP-wrapped action head (trained in bfloat16: `to_bf16=True`) and proprio projector (float32),
so every key starts with `module.`. File names are the ones `experiments/robot/openvla_utils.py`
looks for (`action_head--150000_checkpoint.pt`, `proprio_projector--150000_checkpoint.pt`).

usage: python make_head_checkpoints.py FIXTURE.safetensors OUT_DIR
"""

import collections
import pathlib
import sys

import torch
from safetensors.torch import load_file


def main() -> None:
    fixture, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    weights = load_file(str(fixture))
    for prefix, dtype in (("action_head.", torch.bfloat16), ("proprio_projector.", torch.float32)):
        state = collections.OrderedDict(
            ("module." + k[len(prefix):], v.to(dtype).contiguous())
            for k, v in sorted(weights.items())
            if k.startswith(prefix)
        )
        path = out / f"{prefix[:-1]}--150000_checkpoint.pt"
        torch.save(state, path)
        print(f"{path}: {len(state)} tensors, {dtype}, torch {torch.__version__}")


if __name__ == "__main__":
    main()
