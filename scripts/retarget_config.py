#!/usr/bin/env python3
"""Writes a private copy of a training config pointed at another dataset folder.

    scripts/retarget_config.py SRC DST DATA [--seed S] [--no-val] [--threads N]
                               [--inline-model] [--set KEY=JSON ...]

The benchmark scripts train on data they generate under their own output folder; the shipped
configs (configs/train/*.json) read data/ relative to themselves. The copy gets the model file
made absolute (or, with --inline-model, copied into the config), every data split's root and
split file moved to DATA, and optionally the seed, no validation during training, the thread
count, and dotted-key patches applied last (`--set train.max_steps=1000
--set 'model.head.tasks=[["car"],["pedestrian"]]'`; a JSON null removes the key; `model.*` keys
need --inline-model).
"""
import argparse
import json
import os

p = argparse.ArgumentParser()
p.add_argument("src")
p.add_argument("dst")
p.add_argument("data")
p.add_argument("--seed", type=int)
p.add_argument("--no-val", action="store_true")
p.add_argument("--threads", type=int)
p.add_argument("--inline-model", action="store_true")
p.add_argument("--set", action="append", default=[], metavar="KEY=JSON")
a = p.parse_args()

c = json.load(open(a.src))
if isinstance(c["model"], str):
    model = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(a.src)), c["model"]))
    c["model"] = json.load(open(model)) if a.inline_model else model
data = os.path.abspath(a.data)
for split in c["data"].values():
    if isinstance(split, dict):
        split["root"] = data
        split["split_file"] = os.path.join(data, "single-infrastructure-split-data.json")
if a.seed is not None:
    c["train"]["seed"] = a.seed
if a.no_val:
    c["train"]["val_every_epochs"] = 0
if a.threads is not None:
    c["threads"] = a.threads
for patch in a.set:
    key, value = patch.split("=", 1)
    node = c
    *path, last = key.split(".")
    for k in path:
        if isinstance(node.get(k), str):
            raise SystemExit(f"--set {key}: `{k}` is a file name here (use --inline-model)")
        node = node.setdefault(k, {})
    v = json.loads(value)
    if v is None:
        node.pop(last, None)
    else:
        node[last] = v
with open(a.dst, "w") as f:
    json.dump(c, f, indent=2)
