#!/usr/bin/env bash
# Makes the Python environment of the official OpenVLA-OFT code, for the `oft` row of
# tools/bench/vs_torch.sh (tools/bench/torch_oft.py):
#
#   tools/bench/setup_oft_torch.sh DIR OFT_SRC FORK_SRC
#
# DIR/venv gets torch 2.15.0 (the version of the other PyTorch baselines; its CUDA wheels also run
# on the CPU, a few GB), numpy 1.26.4, timm 0.9.10 (+ the torchvision timm imports), tokenizers
# 0.19.1, safetensors, diffusers 0.32.2 (action_heads.py imports DDIMScheduler at module level; the
# L1 head never uses it) and the transformers fork installed from FORK_SRC. DIR/openvla-oft is a
# copy of OFT_SRC: torch_oft.py imports prismatic/extern/hf/modeling_prismatic.py,
# prismatic/models/{action_heads,projectors}.py and what they import from it directly, bypassing
# the package __init__ files (which pull in the training stack: tensorflow, draccus, wandb, ...),
# so openvla-oft itself is not pip-installed.
#
# Neither source is on PyPI. On a fresh machine get them from GitHub:
#   OFT_SRC:  https://github.com/moojink/openvla-oft at commit 213c5ff (2025-04-28, "Add OpenVLA-OFT
#             policy trained on all 4 LIBERO suites combined"; the golden fixture's commit)
#   FORK_SRC: https://github.com/moojink/transformers-openvla-oft at commit bc339d9 (transformers
#             4.40.1 + "Customize Llama modeling code for OpenVLA-OFT: Full bidirectional attention")
# e.g. git clone URL SRC && git -C SRC checkout COMMIT. Stock transformers 4.40.1 would run the
# Llama causally (wrong actions; the timing would be about the same).
set -euo pipefail
dir=${1:?usage: setup_oft_torch.sh DIR OFT_SRC FORK_SRC}
oft_src=${2:?usage: setup_oft_torch.sh DIR OFT_SRC FORK_SRC}
fork_src=${3:?usage: setup_oft_torch.sh DIR OFT_SRC FORK_SRC}
for f in "$oft_src/prismatic/extern/hf/modeling_prismatic.py" "$fork_src/src/transformers/models/llama/modeling_llama.py"; do
    [ -f "$f" ] || { echo "setup_oft_torch.sh: missing $f" >&2; exit 2; }
done
grep -q 'is_causal=False' "$fork_src/src/transformers/models/llama/modeling_llama.py" ||
    { echo "setup_oft_torch.sh: $fork_src is not the bidirectional fork (no is_causal=False in modeling_llama.py)" >&2; exit 2; }
mkdir -p "$dir"
python3 -m venv "$dir/venv"
pip="$dir/venv/bin/pip"
"$pip" install -q torch==2.15.0 numpy==1.26.4 safetensors
"$pip" install -q torchvision==0.29.2 timm==0.9.10 tokenizers==0.19.1 diffusers==0.32.2
"$pip" install -q "$fork_src"
rm -rf "$dir/openvla-oft" && mkdir -p "$dir/openvla-oft" && cp -r "$oft_src/prismatic" "$dir/openvla-oft/"
"$dir/venv/bin/python" - <<'PY'
import timm, tokenizers, torch, transformers
assert transformers.__version__ == "4.40.1", transformers.__version__
assert timm.__version__ == "0.9.10", timm.__version__
print(f"torch {torch.__version__}, transformers {transformers.__version__}, timm {timm.__version__}, "
      f"tokenizers {tokenizers.__version__}")
PY
echo "ready: $dir/venv/bin/python; OFT source: $dir/openvla-oft (OFT_TORCH_DIR=$dir)"
