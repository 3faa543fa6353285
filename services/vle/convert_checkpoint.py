#!/usr/bin/env python3
"""Convert a CLIP RN50, LIV or DecisionNCE PyTorch checkpoint into the
safetensors file roved's labeller loads (OpenAI CLIP layout: `visual.*`,
`token_embedding.weight`, `positional_embedding`, `transformer.*`,
`ln_final.*`, `text_projection`).

    python3 services/vle/convert_checkpoint.py --format liv  model.pt  liv-rn50.safetensors
    python3 services/vle/convert_checkpoint.py --format decisionnce DecisionNCE-P.pth dnce-rn50.safetensors
    python3 services/vle/convert_checkpoint.py --format openai RN50.pt clip-rn50.safetensors

LIV stores its state dict under the key `liv`, with `module.` (DataParallel)
and `model.` (the CLIP inside LIV) prefixes; DecisionNCE under `model`;
OpenAI's RN50.pt is a TorchScript archive whose state dict is the layout
itself. Prefixes are stripped, everything outside CLIP dropped, tensors
made float32. Needs torch and safetensors (not roved's own venv).
"""
import argparse
import sys

import torch
from safetensors.torch import save_file

CLIP_ROOTS = ("visual.", "token_embedding.", "positional_embedding", "transformer.", "ln_final.", "text_projection", "logit_scale")
STRIP = ("module.", "model.")


def state_dict(path, fmt):
    if fmt == "openai":
        try:
            return torch.jit.load(path, map_location="cpu").state_dict()
        except RuntimeError:
            return torch.load(path, map_location="cpu")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    key = {"liv": "liv", "decisionnce": "model"}[fmt]
    if key not in ckpt:
        sys.exit(f"{path}: no {key!r} entry (has {sorted(ckpt)[:10]}); is it a {fmt} checkpoint?")
    sd = ckpt[key]
    return sd.state_dict() if hasattr(sd, "state_dict") else sd


def strip(name):
    changed = True
    while changed:
        changed = False
        for p in STRIP:
            if name.startswith(p):
                name, changed = name[len(p):], True
    return name


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--format", choices=["liv", "decisionnce", "openai"], required=True)
    ap.add_argument("input")
    ap.add_argument("output")
    args = ap.parse_args()
    out = {}
    for k, v in state_dict(args.input, args.format).items():
        name = strip(k)
        if name.startswith(CLIP_ROOTS) and torch.is_tensor(v) and not name.endswith("num_batches_tracked"):
            out[name] = v.detach().to(torch.float32).contiguous()
    if not any(k.startswith("visual.attnpool.") for k in out):
        sys.exit(f"{args.input}: no CLIP ResNet image tower (visual.attnpool.*) found after stripping {STRIP}")
    save_file(out, args.output, metadata={"converted_from": args.input, "format": args.format})
    print(f"{args.output}: {len(out)} tensors")


if __name__ == "__main__":
    main()
