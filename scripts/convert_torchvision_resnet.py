#!/usr/bin/env python3
"""Convert a torchvision ResNet checkpoint (.pth) to safetensors, keeping every name.

The Rust image backbone (`cobev_model::backbone::ResNet`) uses torchvision's / mmdet's
parameter names (`conv1.weight`, `bn1.running_var`, `layer2.0.downsample.0.weight`, ...), so the
converted file loads with `cobev_model::backbone::load_torchvision_weights` (or
`cobev_model::nn::weights::load_safetensors`) without any renaming. The classifier head
(`fc.*`) is dropped unless `--keep-fc` is given; BatchNorm `num_batches_tracked` buffers are
kept (the Rust loader ignores them).

Usage:
    python scripts/convert_torchvision_resnet.py resnet50-11ad3fa6.pth resnet50.safetensors
    python scripts/convert_torchvision_resnet.py ckpt.pth out.safetensors --strip-prefix backbone.

Accepted inputs: a plain state_dict (torchvision's released files), or a dict holding one
under "state_dict" or "model" (mmcv / training checkpoints); a "module." prefix (DataParallel)
is removed. `--strip-prefix P` keeps only the keys starting with P and removes it (e.g.
`backbone.` of an mmdet detector, `img_backbone.` of a BEVDepth-style checkpoint).

The script checks that the result is a complete ResNet: it infers the depth from the blocks
present (18/34: BasicBlock, 50/101/152: Bottleneck), verifies every expected key and the stem's
shape, and refuses (exit code 1, naming the missing or unexpected keys) otherwise. Floating
tensors are written as float32 unless `--keep-dtype`.

Requirements: Python 3.8+, `torch` and `safetensors` (`pip install torch safetensors`).
NOTE: the project's build environment has no torch, so this script has not been run there;
the Rust side is tested against safetensors fixtures written by the same torch/safetensors
calls (`shared/fixtures/resnet`).
"""

import argparse
import os
import re
import sys
import tempfile

ARCHS = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
    152: ("bottleneck", (3, 8, 36, 3)),
}
BN_KEYS = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def expected_keys(depth, with_fc):
    """Every state_dict key of torchvision's resnet{depth} (mmdet's ResNet has the same)."""
    kind, blocks = ARCHS[depth]
    keys = ["conv1.weight"] + ["bn1." + k for k in BN_KEYS]
    convs = ("conv1", "conv2") if kind == "basic" else ("conv1", "conv2", "conv3")
    for stage, n in enumerate(blocks):
        for b in range(n):
            p = "layer%d.%d." % (stage + 1, b)
            for i, c in enumerate(convs):
                keys.append(p + c + ".weight")
                keys += [p + "bn%d.%s" % (i + 1, k) for k in BN_KEYS]
            # torchvision builds a downsample when the stride or the width changes: always in
            # block 0 of stages 2-4, and in block 0 of stage 1 for bottlenecks (64 -> 256).
            if b == 0 and (stage > 0 or kind == "bottleneck"):
                keys.append(p + "downsample.0.weight")
                keys += [p + "downsample.1." + k for k in BN_KEYS]
    if with_fc:
        keys += ["fc.weight", "fc.bias"]
    return keys


def infer_depth(keys):
    counts = []
    for stage in range(1, 5):
        idx = {int(m.group(1)) for k in keys for m in [re.match(r"layer%d\.(\d+)\." % stage, k)] if m}
        counts.append(len(idx))
    bottleneck = any(re.match(r"layer1\.0\.conv3\.weight$", k) for k in keys)
    for depth, (kind, blocks) in ARCHS.items():
        if tuple(counts) == blocks and (kind == "bottleneck") == bottleneck:
            return depth
    raise SystemExit(
        "not a torchvision ResNet: blocks per stage %s, bottleneck=%s (known: %s)"
        % (counts, bottleneck, {d: b for d, (_, b) in ARCHS.items()})
    )


def load_state_dict(path):
    import torch

    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except TypeError:  # torch < 1.13 has no weights_only
        obj = torch.load(path, map_location="cpu")
    for key in ("state_dict", "model"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
    if not isinstance(obj, dict):
        raise SystemExit("%s does not hold a state_dict (got %s)" % (path, type(obj).__name__))
    out = {}
    for k, v in obj.items():
        if not hasattr(v, "shape"):
            continue
        out[k[len("module."):] if k.startswith("module.") else k] = v
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("input", help="torchvision .pth checkpoint")
    ap.add_argument("output", help="safetensors file to write")
    ap.add_argument("--strip-prefix", default="", help="keep only keys with this prefix, removed")
    ap.add_argument("--keep-fc", action="store_true", help="keep the classifier head fc.*")
    ap.add_argument("--keep-dtype", action="store_true", help="don't cast floats to float32")
    args = ap.parse_args(argv)

    import torch
    from safetensors.torch import save_file

    sd = load_state_dict(args.input)
    if args.strip_prefix:
        sd = {k[len(args.strip_prefix):]: v for k, v in sd.items() if k.startswith(args.strip_prefix)}
        if not sd:
            raise SystemExit("no key of %s starts with %r" % (args.input, args.strip_prefix))
    if not args.keep_fc:
        sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}

    depth = infer_depth(sd.keys())
    want = expected_keys(depth, args.keep_fc)
    # num_batches_tracked is optional (old checkpoints don't have it).
    missing = [k for k in want if k not in sd and not k.endswith("num_batches_tracked")]
    unexpected = sorted(set(sd) - set(want))
    if missing or unexpected:
        msg = ["%s is not a complete torchvision ResNet-%d:" % (args.input, depth)]
        if missing:
            msg.append("  missing (%d): %s" % (len(missing), ", ".join(missing[:30])))
        if unexpected:
            msg.append("  unexpected (%d): %s" % (len(unexpected), ", ".join(unexpected[:30])))
        raise SystemExit("\n".join(msg))
    stem = tuple(sd["conv1.weight"].shape)
    if stem[0] != 64 or stem[2:] != (7, 7):
        raise SystemExit("conv1.weight has shape %s; a torchvision stem is [64, C, 7, 7]" % (stem,))

    tensors = {}
    n_params = 0
    for k in sorted(sd):
        t = sd[k].detach().cpu()
        if t.is_floating_point() and not args.keep_dtype:
            t = t.to(torch.float32)
        tensors[k] = t.contiguous()
        if t.is_floating_point() and not k.endswith(("running_mean", "running_var")):
            n_params += t.numel()

    # Atomic write: a temporary file in the target directory, then a rename.
    out_dir = os.path.dirname(os.path.abspath(args.output)) or "."
    fd, tmp = tempfile.mkstemp(prefix=".convert-", suffix=".safetensors", dir=out_dir)
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata={"source": os.path.basename(args.input), "arch": "resnet%d" % depth})
        os.replace(tmp, args.output)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    print(
        "wrote %s: ResNet-%d, %d tensors, %.3f M parameters%s"
        % (args.output, depth, len(tensors), n_params / 1e6, " (with fc)" if args.keep_fc else "")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
