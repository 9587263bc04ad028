#!/usr/bin/env python3
"""Import circles between the top-level modules of each crate (issue 22's house plan: none).

A module depends on another when its code (comments and its `mod tests` aside) names
`crate::<other>`. Prints every strongly connected group of two or more modules with the edges
inside it, and exits 1 when there is one; the files of each module folder are checked the same way. Run
by .ci/run.
"""
import glob
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def module_graph(src):
    g = {}
    for f in glob.glob(os.path.join(src, "**", "*.rs"), recursive=True):
        rel = os.path.relpath(f, src)[:-3]
        top = rel.split(os.sep)[0]
        if top in ("lib", "main"):
            continue
        text = open(f, encoding="utf-8").read()
        cut = text.find("#[cfg(test)]\nmod tests")
        if cut >= 0:
            text = text[:cut]
        code = "\n".join(l for l in text.split("\n") if not l.strip().startswith("//"))
        deps = set(re.findall(r"crate::([a-z_0-9]+)", code)) - {top}
        g.setdefault(top, set()).update(deps)
    return g


def circles(g):
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in g:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def folder_graphs(src):
    """The same graph among the files of each module folder (`crate::<folder>::<file>` or
    `super::<file>` from a sibling)."""
    out = {}
    for d in sorted(glob.glob(os.path.join(src, "*", ""))):
        folder = os.path.basename(os.path.dirname(d))
        g = {}
        for f in glob.glob(os.path.join(d, "*.rs")):
            name = os.path.basename(f)[:-3]
            if name == "mod":
                continue
            text = open(f, encoding="utf-8").read()
            cut = text.find("#[cfg(test)]\nmod tests")
            if cut >= 0:
                text = text[:cut]
            code = "\n".join(l for l in text.split("\n") if not l.strip().startswith("//"))
            deps = set(re.findall(r"crate::%s::([a-z_0-9]+)" % folder, code))
            deps |= set(re.findall(r"super::([a-z_0-9]+)", code))
            g[name] = deps - {name}
        out[folder] = g
    return out


def main():
    found = 0
    for src in sorted(glob.glob(os.path.join(ROOT, "crates", "*", "src"))) + [os.path.join(ROOT, "cli", "src")]:
        crate = os.path.basename(os.path.dirname(src))
        g = module_graph(src)
        for comp in circles(g):
            found += 1
            print(f"{crate}: modules in a circle: {', '.join(comp)}")
            for m in comp:
                print(f"    {m} -> {', '.join(sorted(g[m] & set(comp)))}")
        for folder, fg in folder_graphs(src).items():
            for comp in circles(fg):
                found += 1
                print(f"{crate}: files of {folder}/ in a circle: {', '.join(comp)}")
                for m in comp:
                    print(f"    {m} -> {', '.join(sorted(fg[m] & set(comp)))}")
    if found:
        sys.exit(1)
    print("no import circles between the modules of any crate")


if __name__ == "__main__":
    main()
