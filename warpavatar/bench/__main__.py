"""``python -m warpavatar.bench ops|sim|fit|preprocess [--device cpu|cuda] [--quick] [--only NAME ...]``

Prints one table: per op and size, the median time and throughput of the warpavatar op and of
the reference it replaces, measured in the same run, and their ratio (reference / ours).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .common import BenchRow

# benchmark modules in warpavatar/bench/, each with cases(device, quick) -> list[BenchRow]
SUITES = {"ops": ["ops_sdf", "ops_lbs", "ops_raycast", "ops_contact", "ops_hash_grid"], "sim": ["sim_tissue"], "fit": ["fit_step"],
          "preprocess": ["preprocess_stages"]}


def format_table(rows: list[BenchRow], device: str) -> str:
    head = f"{'op':<28} {'size':<34} {'time ms':>10} {'items/s':>10} {'reference':<36} {'ref ms':>10} {'ratio':>8}"
    lines = [f"device: {device}", head, "-" * len(head)]
    for r in rows:
        ref_ms = "-" if r.reference_time_s is None else f"{r.reference_time_s * 1e3:.2f}"
        ratio = "-" if r.ratio is None else f"{r.ratio:.1f}x"
        thr = r.items / r.time_s if r.time_s > 0 else float("nan")
        lines.append(
            f"{r.op:<28} {r.size:<34} {r.time_s * 1e3:>10.2f} {thr:>10.3g} {r.reference:<36} {ref_ms:>10} {ratio:>8}"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m warpavatar.bench", description=__doc__.splitlines()[0])
    parser.add_argument("suite", choices=sorted(SUITES), help="which benchmark suite")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--quick", action="store_true", help="small sizes (seconds on CPU)")
    parser.add_argument("--only", nargs="*", default=None, help="module names to run, e.g. ops_sdf")
    args = parser.parse_args(argv)
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            print("python -m warpavatar.bench: error: --device cuda but no CUDA device is available", file=sys.stderr)
            return 2
    rows: list[BenchRow] = []
    for name in SUITES[args.suite]:
        if args.only and name not in args.only:
            continue
        module = importlib.import_module(f"warpavatar.bench.{name}")
        rows.extend(module.cases(args.device, args.quick))
        print(f"[{name}] done", file=sys.stderr, flush=True)
    print(format_table(rows, args.device))
    return 0


if __name__ == "__main__":
    sys.exit(main())
