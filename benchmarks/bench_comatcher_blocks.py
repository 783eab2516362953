"""Milliseconds per call of one CoMatcher layer's parts, for M sources of N points (1 thread).

Random features and keypoints (the cost does not depend on the values); each source point has a
mate in each other source with probability ``--tracked``. Rows: LightGlue's self-attention over
the M sources and over the M target copies, its cross-attention over the M pairs (together one
LightGlue layer for the M pairs), Source Cross (the paper's full attention, with and without the
geometric constraint, and the local form of ``source_window`` K; for K = 1 also through the
general K-window code, which the mates-only path replaces), and Target Cross.

    .venv/bin/python benchmarks/bench_comatcher_blocks.py [--points 1024 2048] [--sources 4]
        [--windows 1 4 8] [--tracked 0.4] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from groupmatch.models.comatcher import CoMatcher, nearest_points


def timed(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def random_mates(m: int, n: int, tracked: float, gen: torch.Generator) -> torch.Tensor:
    mates = torch.full((m, m, n), -1)
    for i in range(m):
        for j in range(m):
            if i != j:
                sel = torch.rand(n, generator=gen) < tracked
                mates[i, j, sel] = torch.randint(0, n, (int(sel.sum()),), generator=gen)
    return mates


def time_parts(model: CoMatcher, m: int, n: int, args, gen: torch.Generator) -> list[float]:
    """The table's cells for N = n: ms of each part, then the share of points with a mate."""
    lg, d = model.lightglue, model.lightglue.conf["descriptor_dim"]
    layer, sc, tc = lg.transformers[0], model.source_cross[0], model.target_cross[0]
    x_s = torch.randn(m, n, d, generator=gen)
    x_t = torch.randn(m, n, d, generator=gen)
    kpts = torch.rand(m, n, 2, generator=gen) * 2 - 1
    enc = lg.posenc(kpts)
    mates = random_mates(m, n, args.tracked, gen)
    windows = [nearest_points(kpts, None, k) for k in args.windows]  # once per pass
    # window 1 through the general K-window code (a second, empty neighbour: the same messages),
    # against the mates-only path that K = 1 takes
    general = [torch.cat([w, torch.full_like(w, -1)], -1) for w in windows if w.shape[-1] == 1]
    runs = [
        lambda: layer.self_attn(x_s, enc),
        lambda: layer.self_attn(x_t, enc),
        lambda: layer.cross_attn(x_s, x_t),
        None,  # the sum of the three: one LightGlue layer for the M pairs
        lambda: sc(x_s, enc, None, mates, True),
        lambda: sc(x_s, enc, None, mates, False),
        *[lambda near=near: sc(x_s, enc, None, mates, True, None, near) for near in windows],
        *[lambda near=near: sc(x_s, enc, None, mates, True, None, near) for near in general],
        lambda: tc(x_t),
    ]
    with torch.inference_mode():
        cells = [timed(fn, args.repeats) if fn else 0.0 for fn in runs]
    cells[3] = sum(cells[:3])
    return cells + [float((mates >= 0).any(1).float().mean())]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, nargs="*", default=[1024, 2048])
    parser.add_argument("--sources", type=int, default=4)
    parser.add_argument("--windows", type=int, nargs="*", default=[1, 4, 8])
    parser.add_argument("--tracked", type=float, default=0.4)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(0)
    model = CoMatcher(gate_init=0.1).eval()
    m = args.sources
    print(f"torch {torch.__version__}, 1 thread, M = {m}, tracked {args.tracked}, median ms")
    header = ["LightGlue self (sources)", "self (target copies)", "cross (pairs)"]
    header += ["LightGlue layer", "Source Cross", "no geometric"]
    header += [f"window {k}" for k in args.windows]
    header += ["window 1, general form"] * (1 in args.windows)
    header += ["Target Cross", "points with a mate"]
    print("| points | " + " | ".join(header) + " |")
    print("|" + "---|" * (len(header) + 1))
    for n in args.points:
        *cells, share = time_parts(model, m, n, args, gen)
        print(f"| {n} | " + " | ".join(f"{c:.0f}" for c in cells) + f" | {share:.0%} |")


if __name__ == "__main__":
    main()
