"""The official OpenVLA-OFT chunk on the CPU, for the `oft` row of tools/bench/vs_torch.sh:
moojink/openvla-oft's `OpenVLAForActionPrediction.predict_action` with `L1RegressionActionHead`
and `ProprioProjector` (LIBERO: 2 images, proprio token, chunk 8 x 7), built at the sizes of an
OftConfig JSON that strata writes (`strata bench oft --print-config`), random weights (seeded),
f32, eval mode, inference mode, 2 threads. Prints one JSON line: every run, the median, the
config read back from the built modules (equal to the input, or this script stops), versions.

usage: python torch_oft.py OFT_SRC CONFIG_JSON [--runs N] [--warmup N] [--prompt-tokens N]
                           [--save FILE] [--drop-unused]

OFT_SRC holds `prismatic/` (setup_oft_torch.sh's DIR/openvla-oft); the environment is
setup_oft_torch.sh's venv (transformers = the bidirectional fork moojink/transformers-openvla-oft,
timm 0.9.10). Only the modules predict_action needs are imported, bypassing prismatic's package
__init__ files (they import the training stack). timm.create_model gets the config's
embed_dim / depth / num_heads for the two timm ids Prismatic asks for (mlp_ratio, registers,
LayerScale, pooling stay the ids' own), as the golden fixture oft_tiny was built.

--save FILE writes, once and untimed, a safetensors file: the official state dicts (VLA keys,
'action_head.' + head keys, 'proprio_projector.' + projector keys), the inputs ('input.prompt_ids',
'input.pixel_values', 'input.proprio') and the head's normalized actions
('output.normalized_actions' [1, chunk, ACTION_DIM]) for `strata bench oft --weights FILE`.
"""

import argparse
import json
import math
import os
import platform
import resource
import statistics
import sys
import time
import types


def import_official(oft_src):
    """modeling_prismatic, action_heads, projectors and constants without running the package
    __init__ files: each package is an empty module whose __path__ points at its folder."""
    import importlib

    root = os.path.join(oft_src, "prismatic")
    for pkg in ["prismatic", "prismatic.extern", "prismatic.extern.hf", "prismatic.models",
                "prismatic.training", "prismatic.vla"]:
        m = types.ModuleType(pkg)
        m.__path__ = [os.path.join(root, *pkg.split(".")[1:])]
        sys.modules[pkg] = m
    mods = {n: importlib.import_module(n) for n in [
        "prismatic.vla.constants", "prismatic.extern.hf.configuration_prismatic",
        "prismatic.extern.hf.modeling_prismatic", "prismatic.models.action_heads",
        "prismatic.models.projectors"]}
    return mods


def build(cfg, mods, seed):
    import timm
    import torch

    c = mods["prismatic.vla.constants"]
    a = cfg["action"]
    assert (c.NUM_ACTIONS_CHUNK, c.ACTION_DIM, c.PROPRIO_DIM) == (
        a["num_actions_chunk"], a["action_dim"], a["proprio_dim"]), "constants.py is not LIBERO's"
    dino_id, siglip_id = "vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"
    sizes = {dino_id: cfg["featurizer"], siglip_id: cfg["fused_featurizer"]}
    create = timm.create_model

    def create_model(model_id, **kw):
        v = sizes[model_id]
        assert kw["img_size"] == v["img_size"]
        return create(model_id, embed_dim=v["embed_dim"], depth=v["depth"], num_heads=v["num_heads"], **kw)

    timm.create_model = create_model
    t = dict(cfg["text_config"])
    t.pop("rope_scaling")
    vla_cfg = mods["prismatic.extern.hf.configuration_prismatic"].OpenVLAConfig(
        vision_backbone_id="dinosiglip-vit-so-224px", llm_backbone_id="llama2-7b-pure",
        arch_specifier="no-align+fused-gelu-mlp", use_fused_vision_backbone=True,
        image_resize_strategy="resize-naive", text_config=t, llm_max_length=2048,
        pad_token_id=32000, pad_to_multiple_of=64, norm_stats=None, n_action_bins=256)
    vla_cfg.image_sizes = [cfg["featurizer"]["img_size"], cfg["fused_featurizer"]["img_size"]]
    vla_cfg._attn_implementation = "sdpa"
    torch.manual_seed(seed)
    vla = mods["prismatic.extern.hf.modeling_prismatic"].OpenVLAForActionPrediction(vla_cfg)
    timm.create_model = create
    vla.vision_backbone.set_num_images_in_input(a["num_images_in_input"])
    d = t["hidden_size"]
    head = mods["prismatic.models.action_heads"].L1RegressionActionHead(
        input_dim=d, hidden_dim=d, action_dim=a["action_dim"])
    proprio = mods["prismatic.models.projectors"].ProprioProjector(llm_dim=d, proprio_dim=a["proprio_dim"])
    g = torch.Generator().manual_seed(seed)
    for m in (vla, head, proprio):
        randomize(m, g)
        m.float().eval()
    # The statistics _unnormalize_actions reads (q01 -1, q99 1: the actions pass almost as they are).
    n = a["action_dim"]
    vla.norm_stats = {"bench": {"action": {"q01": [-1.0] * n, "q99": [1.0] * n, "mask": [True] * (n - 1) + [False]}}}
    return vla, head, proprio


def randomize(module, g):
    """The oft_tiny fixture's law, one generator in named_parameters order: Linear / Conv2d
    weights N(0, clamp(0.7/sqrt(fan_in), 0.02, 0.2)); biases N(0, 0.05); LayerNorm / RMSNorm
    scales 1 + N(0, 0.1); embeddings N(0, 0.1); ViT cls / reg tokens and attn_pool latent N(0, 0.5);
    pos_embed N(0, 0.2); LayerScale U(0.1, 1)."""
    import torch
    import torch.nn as nn

    owners = dict(module.named_modules())
    with torch.no_grad():
        for name, p in module.named_parameters():
            owner = owners[name.rpartition(".")[0]]
            leaf = name.rpartition(".")[2]
            normal = lambda std, mean=0.0: p.copy_(torch.randn(p.shape, generator=g) * std + mean)
            if leaf == "bias":
                normal(0.05)
            elif isinstance(owner, (nn.Linear, nn.Conv2d)):
                fan_in = p[0].numel()
                normal(min(max(0.7 / math.sqrt(fan_in), 0.02), 0.2))
            elif isinstance(owner, nn.Embedding):
                normal(0.1)
            elif isinstance(owner, nn.LayerNorm) or type(owner).__name__ == "LlamaRMSNorm":
                normal(0.1, 1.0)
            elif leaf in ("cls_token", "reg_token", "latent"):
                normal(0.5)
            elif leaf == "pos_embed":
                normal(0.2)
            elif leaf == "scale_factor":
                p.copy_(torch.rand(p.shape, generator=g) * 0.9 + 0.1)
            else:
                raise ValueError(f"no rule for {name} {tuple(p.shape)}")


def read_back(vla, head, proprio):
    """The built modules' sizes in OftConfig's JSON schema."""
    from timm.models.vision_transformer import LayerScale

    def vit(m):
        b = m.blocks[0]
        return {
            "embed_dim": m.embed_dim, "depth": len(m.blocks), "num_heads": b.attn.num_heads,
            "mlp_hidden": b.mlp.fc1.out_features, "patch_size": m.patch_embed.patch_size[0],
            "img_size": m.patch_embed.img_size[0], "class_token": m.cls_token is not None,
            "reg_tokens": m.num_reg_tokens, "layer_scale": isinstance(b.ls1, LayerScale),
            "attn_pool": m.attn_pool is not None, "layer_norm_eps": b.norm1.eps,
        }

    lm = vla.language_model
    t = lm.config
    layer = lm.model.layers[0]
    return {
        "featurizer": vit(vla.vision_backbone.featurizer),
        "fused_featurizer": vit(vla.vision_backbone.fused_featurizer),
        "text_config": {
            "hidden_size": lm.model.embed_tokens.embedding_dim,
            "intermediate_size": layer.mlp.gate_proj.out_features,
            "num_hidden_layers": len(lm.model.layers), "num_attention_heads": layer.self_attn.num_heads,
            "num_key_value_heads": layer.self_attn.num_key_value_heads,
            "vocab_size": lm.model.embed_tokens.num_embeddings, "rms_norm_eps": layer.input_layernorm.variance_epsilon,
            "rope_theta": t.rope_theta, "rope_scaling": t.rope_scaling, "hidden_act": t.hidden_act,
            "attention_bias": layer.self_attn.q_proj.bias is not None,
            "max_position_embeddings": t.max_position_embeddings, "tie_word_embeddings": t.tie_word_embeddings,
            "pad_token_id": vla.pad_token_id,
        },
        "action": {
            "num_actions_chunk": sys.modules["prismatic.vla.constants"].NUM_ACTIONS_CHUNK,
            "action_dim": head.action_dim, "proprio_dim": proprio.proprio_dim,
            "num_images_in_input": vla.vision_backbone.get_num_images_in_input(), "use_proprio": True,
            "num_head_blocks": len(head.model.mlp_resnet_blocks),
        },
    }


def inputs(cfg, prompt_tokens, seed):
    """B = 1: BOS + ids in [3, 29000) + ':' (29901), pixel values N(0, 1) [1, 6 * images, S, S],
    proprio in [-1, 1] (strata bench oft's layout)."""
    import torch

    g = torch.Generator().manual_seed(seed + 1)
    ids = torch.cat([torch.tensor([1]), torch.randint(3, 29000, (prompt_tokens - 2,), generator=g),
                     torch.tensor([29901])]).unsqueeze(0)
    s, n = cfg["featurizer"]["img_size"], cfg["action"]["num_images_in_input"]
    pixel_values = torch.randn((1, 6 * n, s, s), generator=g)
    proprio = torch.rand((1, cfg["action"]["proprio_dim"]), generator=g) * 2 - 1
    return ids, pixel_values, proprio


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("oft_src")
    ap.add_argument("config")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--prompt-tokens", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=7001)
    ap.add_argument("--save")
    ap.add_argument("--drop-unused", action="store_true")
    args = ap.parse_args()
    import torch
    import timm
    import transformers

    torch.set_num_threads(args.threads)
    cfg = json.load(open(args.config))
    mods = import_official(args.oft_src)
    vla, head, proprio = build(cfg, mods, args.seed)
    built = read_back(vla, head, proprio)
    if built != cfg:
        sys.exit(f"torch_oft.py: the built modules differ from {args.config}:\n{json.dumps(built)}\n{json.dumps(cfg)}")
    attn = type(vla.language_model.model.layers[0].self_attn).__name__
    assert attn == "LlamaSdpaAttention", attn
    if args.drop_unused:
        class NoLogits(torch.nn.Module):
            """lm_head's stand-in: empty logits [B, S, 0]."""

            def forward(self, h):
                return h[..., :0]

        for vit in (vla.vision_backbone.featurizer, vla.vision_backbone.fused_featurizer):
            vit.blocks = vit.blocks[:-1]
        vla.language_model.lm_head = NoLogits()
    ids, pixel_values, proprio_in = inputs(cfg, args.prompt_tokens, args.seed)
    mask = torch.ones_like(ids, dtype=torch.bool)

    def chunk():
        return vla.predict_action(input_ids=ids, attention_mask=mask, pixel_values=pixel_values,
                                  unnorm_key="bench", proprio=proprio_in[0].numpy(), proprio_projector=proprio,
                                  action_head=head, noisy_action_projector=None, use_film=False)

    with torch.inference_mode():
        if args.save:
            from safetensors.torch import save_file

            seen = []
            inner = head.predict_action
            head.predict_action = lambda h: seen.append(inner(h)) or seen[-1]
            chunk()
            del head.predict_action
            tensors = {k: v for k, v in vla.state_dict().items()}
            tensors.update({"action_head." + k: v for k, v in head.state_dict().items()})
            tensors.update({"proprio_projector." + k: v for k, v in proprio.state_dict().items()})
            tensors.update({"input.prompt_ids": ids, "input.pixel_values": pixel_values, "input.proprio": proprio_in,
                            "output.normalized_actions": seen[0].float()})
            save_file({k: v.contiguous() for k, v in tensors.items()}, args.save)
        times = []
        for i in range(args.warmup + args.runs):
            t0 = time.perf_counter()
            actions, _ = chunk()
            ms = (time.perf_counter() - t0) * 1e3
            if i >= args.warmup:
                times.append(ms)
    print(json.dumps({
        "benchmark": "oft_predict_action", "implementation": "moojink/openvla-oft OpenVLAForActionPrediction.predict_action"
        " + L1RegressionActionHead + ProprioProjector (transformers fork, sdpa attention)",
        "torch": torch.__version__, "transformers": transformers.__version__, "timm": timm.__version__,
        "python": platform.python_version(), "threads": torch.get_num_threads(), "dtype": "float32",
        "config": built, "parameters": sum(p.numel() for m in (vla, head, proprio) for p in m.parameters()),
        "prompt_tokens": ids.shape[1], "actions_shape": list(actions.shape), "warmup_runs": args.warmup,
        "runs": args.runs, "median_ms": statistics.median(times), "times_ms": times,
        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, "saved": args.save,
        "drop_unused": args.drop_unused,
    }))


if __name__ == "__main__":
    main()
