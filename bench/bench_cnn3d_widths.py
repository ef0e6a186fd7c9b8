"""Cost of wider 3D CNN blocks (`model.net.channels`): one classifier training step per width.

    .venv/bin/python bench/bench_cnn3d_widths.py [--widths 8,16,16 16,32,16 32,32,16] [--batch 32] [--iters 5]

One step = forward, cross-entropy, backward and an Adam step on a batch of `--batch` snippets
(3 x 16 x 64 x 64), what the classifier column's Trainer runs per step. The widths are timed in
one run, interleaved round by round (the machine is shared), and reported as the median seconds
per step and the ratio to the first width. Prints a markdown table; `--json` also writes it.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch

from lfo.models.components.cnn3d import Cnn3d


def _width(text: str) -> tuple[int, int, int]:
    values = tuple(int(v) for v in text.split(","))
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"a width is 3 comma-separated channel counts, got {text!r}")
    return values


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--widths", type=_width, nargs="+", default=[(8, 16, 16), (16, 32, 16), (32, 32, 16)])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--json", default=None, help="also write the rows here")
    args = parser.parse_args()

    device = torch.device(args.device)
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(args.batch, 3, 16, 64, 64, generator=gen).to(device)
    y = torch.randint(0, 4, (args.batch,), generator=gen).to(device)
    nets = {w: Cnn3d(4, channels=w).to(device) for w in args.widths}
    optimizers = {w: torch.optim.Adam(net.parameters(), lr=1e-4) for w, net in nets.items()}

    def step(width) -> float:
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        loss = torch.nn.functional.cross_entropy(nets[width](x), y)
        optimizers[width].zero_grad()
        loss.backward()
        optimizers[width].step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - start

    for width in args.widths:  # warm-up
        step(width)
    times = {w: [] for w in args.widths}
    for _ in range(args.iters):
        for width in args.widths:
            times[width].append(step(width))
    base = statistics.median(times[args.widths[0]])
    rows = [
        {
            "channels": list(w),
            "parameters": sum(p.numel() for p in nets[w].parameters()),
            "s_per_step": statistics.median(times[w]),
            "ratio": statistics.median(times[w]) / base,
        }
        for w in args.widths
    ]
    print(f"device {device} ({platform.processor() or platform.machine()}), torch threads {torch.get_num_threads()}, "
          f"batch {args.batch}, median of {args.iters}")
    print("| channels | parameters | s / step | ratio |\n|---|---|---|---|")
    for row in rows:
        print(f"| {row['channels']} | {row['parameters']:,} | {row['s_per_step']:.3f} | {row['ratio']:.2f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
