#!/usr/bin/env python3
"""Writes docs/paper-claims.md from the runs of scripts/paper_claims.sh (issue 23).

    scripts/paper_claims_report.py RUNS REPORT COBEV COMMAND

Reads whatever has finished under RUNS (a row whose run is missing says "not run"), writes the
tables, and draws the PNG plots beside REPORT (REPORT's stem + "/") with `COBEV plot`. A
difference smaller than the seed spread is called a tie.
"""
import json
import os
import shutil
import subprocess
import sys

runs, report, cobev, command = sys.argv[1:]
figs = os.path.splitext(report)[0]
os.makedirs(figs, exist_ok=True)
CLASSES = ["Car", "Pedestrian", "Cyclist"]
MODES = ["hybrid", "height_only", "depth_only"]


def load(*parts):
    p = os.path.join(runs, *parts)
    return json.load(open(p)) if os.path.exists(p) else None


def ap(name, split, cls="Car", diff="moderate"):
    e = load(name, f"eval-{split}", "eval.json")
    return None if e is None else e["headline"]["ap"][cls][diff]


def steps(name):
    d = os.path.join(runs, name, "train", "checkpoints")
    if not os.path.isdir(d):
        return None
    s = sorted(x for x in os.listdir(d) if x.startswith("step-"))
    return int(s[-1].split("-")[1]) if s else None


def minutes(name):
    p = os.path.join(runs, name, "train_seconds")
    if not os.path.exists(p):
        return None
    return sum(int(x) for x in open(p).read().split()) / 60


def seeds_of(prefix):
    """Seeds with a run folder named PREFIX-s<seed>."""
    base, stem = os.path.split(prefix)
    d = os.path.join(runs, base)
    if not os.path.isdir(d):
        return []
    out = []
    for x in sorted(os.listdir(d)):
        if x.startswith(stem + "-s") and os.path.exists(os.path.join(d, x, "eval-val", "eval.json")):
            out.append(x[len(stem) + 2:])
    return out


def stat(values):
    """Mean and half the range over seeds (the spread), or None."""
    v = [x for x in values if x is not None]
    if not v:
        return None
    return sum(v) / len(v), (max(v) - min(v)) / 2, len(v)


def fmt(s):
    if s is None:
        return "not run"
    m, h, n = s
    return f"{m:.2f}" if n == 1 else f"{m:.2f} ± {h:.2f}"


def row_stats(prefix, split, cls):
    return stat([ap(f"{prefix}-s{s}", split, cls) for s in seeds_of(prefix)])


def verdict(a, b, what_a, what_b, what):
    """One sentence: a against b, a tie when the gap is inside the larger seed spread."""
    if a is None or b is None:
        return f"{what}: not measured yet."
    gap = a[0] - b[0]
    spread = max(a[1], b[1])
    seeds = min(a[2], b[2])
    if seeds < 2:
        return (f"{what}: {what_a} {a[0]:.2f} against {what_b} {b[0]:.2f} ({gap:+.2f}) on one "
                "seed: a screen, not a verdict.")
    if abs(gap) <= spread:
        return (f"{what}: a tie — {what_a} {a[0]:.2f} against {what_b} {b[0]:.2f} ({gap:+.2f}), "
                f"inside the seed spread ±{spread:.2f}.")
    better = what_a if gap > 0 else what_b
    return (f"{what}: {better} is better by {abs(gap):.2f} AP ({what_a} {a[0]:.2f}, {what_b} "
            f"{b[0]:.2f}; seed spread ±{spread:.2f}).")


def plot(name, title, x_label, y_label, series):
    spec = {"title": title, "x_label": x_label, "y_label": y_label, "markers": True,
            "series": [{"label": l, "points": p} for l, p in series if p]}
    if not spec["series"]:
        return None
    path = os.path.join(figs, f"{name}.json")
    json.dump(spec, open(path, "w"), indent=1)
    png = os.path.join(figs, f"{name}.png")
    subprocess.run([cobev, "plot", "--spec", path, "--png", png], check=True,
                   stdout=subprocess.DEVNULL)
    return os.path.relpath(png, os.path.dirname(report) or ".")


out = []
w = out.append
w("# The paper's claims, measured (issue 23)\n")
w("Made by `scripts/paper_claims.sh` (the command below) on the learning benchmark's synthetic set "
  "(`data/synth-v2`, 30 intersections × 200 frames, seed 2026), with the 30-minute recipe "
  "(`configs/train/cpu_r18_synth_30min.json`: `cpu_r18_30min`, `--minutes` per run on both cores). "
  "Loose AP3D|R40 moderate (DAIR-V2X-I protocol), first frames of each split as the command says. "
  "± is half the range over the seeds; a gap inside it is a tie. Rows with one seed are screens.\n")
w(f"```sh\n{command}\n```\n")
finished = sum(1 for d, _, files in os.walk(runs) if "trained" in files)
w(f"**Status:** {finished} training runs finished"
  + (" — the campaign has not been run yet; every row below says `not run`." if finished == 0
     else " (rows not yet run say so; rerunning the command resumes the campaign).") + "\n")

# 1. lifting
w("## 1. Depth vs height vs hybrid (paper Tab. ablation on lifting)\n")
w("Equal total supervision weight (hybrid: depth 3 + height 3; single branch: 6 on its own), the "
  "same BEV layers (the single-branch modes pool partial pillars and run the same volume "
  "reduction, `lifting.single_branch_bev = volume_reduction`, without a fuser). The rows without "
  "supervision are shorter screens (train min): compare them with each other, not with the "
  "supervised rows.\n")
w("| lifting | dense supervision | seeds | train min | steps | val Car | val Ped | val Cyc | het Car | het Ped | het Cyc |")
w("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
lift = {}
for sup in ["on", "off"]:
    for mode in MODES:
        prefix = f"lifting/{mode}-{sup}"
        ss = seeds_of(prefix)
        cells = []
        for split in ["val", "heterologous"]:
            for c in CLASSES:
                s = row_stats(prefix, split, c)
                lift[(mode, sup, split, c)] = s
                cells.append(fmt(s))
        st = "/".join(str(steps(f"{prefix}-s{s}")) for s in ss) or "—"
        mins = "/".join(f"{minutes(f'{prefix}-s{s}') or 0:.0f}" for s in ss) or "—"
        w(f"| {mode} | {sup} | {', '.join(ss) or '—'} | {mins} | {st} | " + " | ".join(cells) + " |")
w("")

# 2. robustness
w("## 2. Robustness to camera noise (paper Tab. robustness)\n")
w("The paper's protocol: focal scale ~ N(1, 0.2), roll and pitch ~ N(0°, 1.67°), each alone and "
  "all three (`cobev perturb`, every frame perturbed, image warped consistently), on the "
  "supervised models of §1. Car moderate, mean over seeds (each seed: the mean of its trials); "
  "the relative drop from clean in brackets.\n")
conds = ["clean", "focal", "roll", "pitch", "all"]
w("| lifting | seeds | " + " | ".join(conds) + " |")
w("|---|---|" + "---:|" * len(conds))
rob = {}
for mode in MODES:
    prefix = f"lifting/{mode}-on"
    ss = [s for s in seeds_of(prefix) if load(f"{prefix}-s{s}", "perturb", "robustness.json")]
    cells = []
    for cond in conds:
        vals = []
        for s in ss:
            r = load(f"{prefix}-s{s}", "perturb", "robustness.json")
            row = next((x for x in r["rows"] if x["name"] == cond), None)
            ci = r["classes"].index("Car")
            di = r["difficulties"].index("moderate")
            vals.append(None if row is None else row["mean"][ci][di])
        rob[(mode, cond)] = stat(vals)
        c = fmt(rob[(mode, cond)])
        # A relative drop from a clean AP near 0 means nothing.
        if cond != "clean" and rob[(mode, cond)] and rob[(mode, "clean")] and rob[(mode, "clean")][0] >= 1.0:
            c += f" ({100 * (rob[(mode, cond)][0] / max(rob[(mode, 'clean')][0], 1e-9) - 1):+.0f} %)"
        cells.append(c)
    w(f"| {mode} | {', '.join(ss) or '—'} | " + " | ".join(cells) + " |")
w("")
w("Magnitude sweeps (first seed, one trial each, σ scaled ×0.5 … ×3): Car moderate against σ, "
  "one curve per lifting mode.\n")
for factor, base, unit in [("focal", 0.2, ""), ("roll", 1.67, "°"), ("pitch", 1.67, "°")]:
    series = []
    for mode in MODES:
        prefix = f"lifting/{mode}-on"
        ss = seeds_of(prefix)
        if not ss:
            continue
        pts = []
        for m in ["0.5", "1", "2", "3"]:
            r = load(f"{prefix}-s{ss[0]}", f"sweep-{factor}-{m}", "robustness.json")
            if r is None:
                continue
            ci, di = r["classes"].index("Car"), r["difficulties"].index("moderate")
            rows = {x["name"]: x for x in r["rows"]}
            if not pts and "clean" in rows:
                pts.append([0.0, rows["clean"]["mean"][ci][di]])
            if factor in rows:
                pts.append([base * float(m), rows[factor]["mean"][ci][di]])
        series.append((mode, pts))
    png = plot(f"robustness-{factor}", f"Car moderate AP under {factor} noise",
               f"sigma of the {factor}{' scale' if factor == 'focal' else ' (deg)'}", "AP3D|R40",
               series)
    w(f"![{factor}]({png})\n" if png else f"{factor}: not run.\n")

# 3. range and height
w("## 3. Range and camera height (paper range-wise and height-wise figures)\n")
# `cobev analyze --by BY --out range/SUB` writes BY.png and BY.txt there.
for sub, by, what in [("near", "range", "range, the 64 m grid"),
                      ("height", "height", "camera height, the 64 m grid"),
                      ("far", "range", "range, the far grid (102.4 m)")]:
    src = os.path.join(runs, "range", sub, by)
    if not os.path.exists(src + ".png"):
        w(f"AP by {what}: not run.\n")
        continue
    dst = os.path.join(figs, f"range-{sub}.png")
    shutil.copyfile(src + ".png", dst)
    w(f"AP by {what}, first seed (`cobev analyze`):\n")
    w(f"![{sub}]({os.path.relpath(dst, os.path.dirname(report) or '.')})\n")
    if os.path.exists(src + ".txt"):
        w("```\n" + open(src + ".txt").read().rstrip() + "\n```\n")
ceil = os.path.join(runs, "far", "ceiling-val.txt")
if os.path.exists(ceil):
    w("The far config's geometric ceiling (val):\n")
    w("```\n" + open(ceil).read().rstrip() + "\n```\n")
w("| far grid | steps | val Car | val Ped | val Cyc | het Car |")
w("|---|---:|---:|---:|---:|---:|")
for mode in MODES:
    prefix = f"far/{mode}-on"
    ss = seeds_of(prefix)
    if not ss:
        w(f"| {mode} | — | not run | | | |")
        continue
    n = f"{prefix}-s{ss[0]}"
    w(f"| {mode} | {steps(n)} | " + " | ".join(f"{ap(n, 'val', c):.2f}" for c in CLASSES) +
      f" | {ap(n, 'heterologous'):.2f} |")
w("")

# 4. fusers
w("## 4. Fusers (paper Tab. BEV feature fusion)\n")
w("A screen (one seed, the screen's minutes), then the best non-CFS fuser against CFS on the "
  "second seed at the full minutes.\n")
w("| fuser | run | steps | val Car | val Ped | val Cyc | het Car | het Ped | het Cyc |")
w("|---|---|---:|---:|---:|---:|---:|---:|---:|")
fuser_dirs = sorted(os.listdir(os.path.join(runs, "fusers"))) if os.path.isdir(os.path.join(runs, "fusers")) else []
for x in fuser_dirs:
    n = f"fusers/{x}"
    if ap(n, "val") is None or ap(n, "heterologous") is None:
        continue
    kind = "confirmation" if x.startswith("confirm-") else "screen"
    f = x.replace("confirm-", "").rsplit("-s", 1)[0]
    w(f"| {f} | {kind} | {steps(n)} | " + " | ".join(
        f"{ap(n, s, c):.2f}" for s in ["val", "heterologous"] for c in CLASSES) + " |")
if not fuser_dirs:
    w("| — | not run | | | | | | | |")
w("")

# 5. distillation
w("## 5. Distillation (CoBEV_full)\n")
w("| model | seeds | steps | val Car | val Ped | val Cyc | het Car |")
w("|---|---|---:|---:|---:|---:|---:|")
dist = {}
for label, prefix in [("teacher (LiDAR + camera)", "distill/teacher"),
                      ("student alone", "distill/student-alone"),
                      ("student distilled (L_low + L_high + L_res)", "distill/student-distilled"),
                      ("student, L_low only", "distill/student-low-only"),
                      ("student, L_high only", "distill/student-high-only"),
                      ("student, L_res only", "distill/student-response-only")]:
    ss = seeds_of(prefix)
    dist[prefix] = row_stats(prefix, "val", "Car")
    st = "/".join(str(steps(f"{prefix}-s{s}")) for s in ss) or "—"
    w(f"| {label} | {', '.join(ss) or '—'} | {st} | " + " | ".join(
        fmt(row_stats(prefix, "val", c)) for c in CLASSES) + f" | {fmt(row_stats(prefix, 'heterologous', 'Car'))} |")
w("")

# 6. verdicts
w("## 6. Verdicts\n")
L = lambda m, split="val", sup="on": lift.get((m, sup, split, "Car"))
w("- " + verdict(L("hybrid"), L("height_only"), "hybrid", "height_only",
                 "Hybrid lifting against height only (val Car, supervised)"))
w("- " + verdict(L("hybrid"), L("depth_only"), "hybrid", "depth_only",
                 "Hybrid lifting against depth only (val Car, supervised)"))
w("- " + verdict(L("hybrid", "heterologous"), L("height_only", "heterologous"), "hybrid",
                 "height_only", "Generalisation to new cameras (heterologous Car)"))
w("- " + verdict(rob.get(("hybrid", "all")), rob.get(("height_only", "all")), "hybrid",
                 "height_only", "Under all three noise factors (the paper: +3.93 over BEVHeight)"))
w("- " + verdict(dist.get("distill/student-distilled"), dist.get("distill/student-alone"),
                 "distilled", "alone", "Distillation (student val Car)"))
w("")
w("## What the synthetic data can and cannot say\n")
w("The synthetic set has the roadside geometry the paper's argument rests on — cameras 4–9 m "
  "high, pitched down, focal lengths and mounting angles varying across intersections, "
  "held-out cameras for the heterologous split — and exact labels. So the *direction* of each "
  "effect (does height lifting generalise better to new cameras, does the hybrid hold up better "
  "under calibration noise, does range hurt depth more than height) can be measured here "
  "without label noise. What it cannot say: the size of the paper's real-data gains. Its "
  "textures, lighting, object shapes and occlusions are simple, the CPU model is a half-width "
  "ResNet-18 at 160×288 trained for 30 minutes rather than a ResNet-101 at 864×1536 for 150 "
  "epochs, and its classes are balanced differently from DAIR-V2X-I and Rope3D. Absolute APs "
  "here are not comparable with the paper's tables; only the orderings and relative drops are.\n")
open(report, "w").write("\n".join(out) + "\n")
print(f"written: {report}")
