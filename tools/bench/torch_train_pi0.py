"""PyTorch baseline for `strata bench pi0 --train`: one π0 training step (forward + backward +
AdamW) with lerobot's official `PI0Pytorch` and `torch.optim.AdamW`, eager f32, 2 threads.

Usage: python torch_train_pi0.py BASELINES_DIR [CONFIG_JSON]   (env LEROBOT_SRC; BASELINES_DIR
holds the shared `pi0_build.py`). Every parameter is trained (full fine-tuning), batch 4 by
default; the data shapes are those of `strata bench pi0 --train` (cameras, 48 language tokens,
chunk 50, 32-dim state and actions). Prints one JSON line: median / min / max ms per step over
RUNS steps after one warm-up step, and peak RSS.
"""
import json, resource, sys, time
sys.path.insert(0, sys.argv[1])
import torch
from pi0_build import build_pi0

cfg = {
    "pi0": {"chunk_size": 50, "max_state_dim": 32, "max_action_dim": 32, "num_inference_steps": 10,
            "image_size": 224, "min_period": 4e-3, "max_period": 4.0},
    "paligemma": {"width": 512, "depth": 6, "mlp_dim": 2048, "num_heads": 8, "num_kv_heads": 1, "head_dim": 64},
    "action_expert": {"width": 256, "depth": 6, "mlp_dim": 1024, "num_heads": 8, "num_kv_heads": 1, "head_dim": 64},
    "siglip": {"hidden_size": 384, "num_hidden_layers": 6, "num_attention_heads": 6, "intermediate_size": 1536, "patch_size": 14},
    "vocab_size": 1024, "cameras": 2, "lang_len": 48, "batch_size": 4, "runs": 5, "lr": 1e-4,
}
if len(sys.argv) > 2:
    cfg.update(json.load(open(sys.argv[2])))
torch.set_num_threads(2); torch.manual_seed(0)
model = build_pi0(cfg)
model.train()
opt = torch.optim.AdamW(model.parameters(), lr=cfg["lr"], betas=(0.9, 0.95), eps=1e-8, weight_decay=0.01)
B, C, L, S = cfg["batch_size"], cfg["cameras"], cfg["lang_len"], cfg["pi0"]["image_size"]
H, A, D = cfg["pi0"]["chunk_size"], cfg["pi0"]["max_action_dim"], cfg["pi0"]["max_state_dim"]
images = [torch.rand(B, 3, S, S) * 2 - 1 for _ in range(C)]
masks = [torch.ones(B, dtype=torch.bool) for _ in range(C)]
tokens = torch.randint(0, cfg["vocab_size"], (B, L)); lmask = torch.ones(B, L, dtype=torch.bool)
state, actions = torch.randn(B, D), torch.randn(B, H, A)

def step():
    noise, t = torch.randn(B, H, A), torch.rand(B) * 0.999 + 0.001
    loss = model.forward(images, masks, tokens, lmask, state, actions, noise, t).mean()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)  # as strata's AdamW (and lerobot's PI0 preset)
    opt.step()
    opt.zero_grad(set_to_none=True)
    return loss.item()

step()
ts = []
for _ in range(cfg["runs"]):
    t0 = time.perf_counter(); step(); ts.append(time.perf_counter() - t0)
ts.sort()
print(json.dumps({"impl": "lerobot PI0Pytorch eager + torch.optim.AdamW", "torch": torch.__version__,
                  "threads": torch.get_num_threads(), "params": sum(p.numel() for p in model.parameters()),
                  "trainable": sum(p.numel() for p in model.parameters() if p.requires_grad), "config": cfg,
                  "median_ms": 1000 * ts[len(ts) // 2], "min_ms": 1000 * ts[0], "max_ms": 1000 * ts[-1],
                  "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
