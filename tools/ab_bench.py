#!/usr/bin/env python3
"""Alternated A/B timing of two msder binaries with `msder bench infer` (or any bench that prints its JSON line).

This machine is noisy (a 1024^3 gemm reads 97-185 GFLOP/s from one minute to the next), so a change is judged
the way DESIGN.md asks: the two binaries alternate, round after round (the order swapped every round), and a
part is compared through its ratio to a control part of the same run, which the change does not touch and the
machine's phase moves alike. Last, each part's fastest run over all rounds and their sum: noise only adds time,
so in a noisy phase these move least. The binaries' md5 sums are printed first: a binary built in another
checkout with a shared target directory can silently be the old one (DESIGN.md, "A/B binaries").

Usage:
  python3 tools/ab_bench.py --a /tmp/msder-before --b /tmp/msder-after --rounds 5 \\
      --part census_stage2 --control census_stage1 -- bench infer --size 640x480 --views 5 --runs 3

Standard library only.
"""
import argparse
import hashlib
import json
import statistics
import subprocess
import sys


def md5(path):
    h = hashlib.md5()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def run(binary, args):
    """One bench run: its JSON line (the last line of stdout that starts with '{')."""
    out = subprocess.run([binary, *args], capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"{binary} {' '.join(args)} failed ({out.returncode}):\n{out.stderr[-2000:]}")
    lines = [l for l in out.stdout.splitlines() if l.startswith("{")]
    if not lines:
        sys.exit(f"{binary}: no JSON line in the bench's output")
    return json.loads(lines[-1])


def summary(values):
    return f"median {statistics.median(values):.4f}  range {min(values):.4f}-{max(values):.4f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", required=True, help="the binary before")
    ap.add_argument("--b", required=True, help="the binary after")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--part", action="append", default=[], help="a part to compare (repeatable; default: all)")
    ap.add_argument("--control", help="a part the change does not touch: each part is also compared as its "
                    "ratio to this one in the same run")
    ap.add_argument("bench", nargs=argparse.REMAINDER, help="-- then the msder arguments")
    a = ap.parse_args()
    args = a.bench[1:] if a.bench[:1] == ["--"] else a.bench
    if not args:
        sys.exit("give the bench's arguments after --, e.g. -- bench infer --size 640x480 --views 5")
    print(f"A {a.a} md5 {md5(a.a)}\nB {a.b} md5 {md5(a.b)}")
    results = {"A": [], "B": []}
    for r in range(a.rounds):
        order = [("A", a.a), ("B", a.b)] if r % 2 == 0 else [("B", a.b), ("A", a.a)]
        for name, binary in order:
            res = run(binary, args)
            results[name].append(res)
            print(f"round {r + 1} {name}: {res['median_s_per_view']:.3f} s per view", flush=True)
    parts = a.part or sorted(results["A"][0]["parts_median_s"])
    for label, key in [("per view", None)] + [(p, p) for p in parts]:
        vals = {}
        for name in "AB":
            if key is None:
                vals[name] = [res["median_s_per_view"] for res in results[name]]
            else:
                vals[name] = [res["parts_median_s"][key] for res in results[name]]
        ratio = statistics.median(vals["B"]) / statistics.median(vals["A"])
        print(f"{label:24s} A {summary(vals['A'])}   B {summary(vals['B'])}   B/A {ratio:.3f}")
        if a.control and key is not None and key != a.control:
            rel = {n: [res["parts_median_s"][key] / res["parts_median_s"][a.control] for res in results[n]]
                   for n in "AB"}
            print(f"{'  / ' + a.control:24s} A {summary(rel['A'])}   B {summary(rel['B'])}")
    # Noise on a shared machine only ever adds time: each part's fastest run over all rounds, and their sum, are
    # the steadiest view of what a change saved (the medians above are the figures to quote).
    if "parts_min_s" in results["A"][0]:
        fastest = {n: {p: min(res["parts_min_s"][p] for res in results[n]) for p in parts} for n in "AB"}
        total = {n: sum(fastest[n].values()) for n in "AB"}
        print(f"{'sum of part minima':24s} A {total['A']:.4f}   B {total['B']:.4f}   B/A {total['B'] / total['A']:.3f}")
        for p in parts:
            print(f"  {p:22s} fastest A {fastest['A'][p]:.4f}   B {fastest['B'][p]:.4f}   "
                  f"B/A {fastest['B'][p] / fastest['A'][p]:.3f}")


if __name__ == "__main__":
    main()
