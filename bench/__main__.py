"""Run the benchmarks: `python -m bench [--quick] [name ...]`; prints JSON, then a table."""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import platform
import sys
import time
from pathlib import Path


def available() -> list[str]:
    here = Path(__file__).parent
    return sorted(m.name[len("bench_"):] for m in pkgutil.iter_modules([str(here)]) if m.name.startswith("bench_"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    ap.add_argument("names", nargs="*", help=f"benchmarks to run (default all: {', '.join(available())})")
    ap.add_argument("--quick", action="store_true", help="fewer repeats (smoke test)")
    ap.add_argument("--json", type=Path, help="also write the JSON to this file")
    args = ap.parse_args(argv)
    names = args.names or available()
    results = []
    for name in names:
        mod = importlib.import_module(f"bench.bench_{name}")
        t0 = time.perf_counter()
        for row in mod.run(quick=args.quick):
            row.setdefault("bench", name)
            results.append(row)
        print(f"[bench {name}: {time.perf_counter() - t0:.1f} s]", file=sys.stderr)
    doc = {"machine": {"python": platform.python_version(), "processor": platform.processor(),
                       "cpus": __import__("os").cpu_count()}, "results": results}
    text = json.dumps(doc, indent=2, default=float)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    print()
    w = max(len(r["name"]) for r in results)
    print(f"{'benchmark'.ljust(w)}  {'value':>12}  {'unit':<8} {'target':<14} result")
    for r in results:
        ok = r.get("pass")
        mark = "PASS" if ok is True else ("FAIL" if ok is False else "-")
        print(f"{r['name'].ljust(w)}  {r['value']:12.4g}  {r['unit']:<8} {r.get('target', ''):<14} {mark}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
