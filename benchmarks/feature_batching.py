"""Seconds per panorama of ViT-Tiny/112 ``forward_layers`` (what feature extraction runs) at a given
number of views per call and torch threads, on random views. Agent-independent.

    python benchmarks/feature_batching.py --threads 2 --panoramas 1 4
"""

from __future__ import annotations

import argparse
import time

import torch

from avln.models.vit import vit_tiny


def seconds_per_panorama(panoramas: int, repeats: int = 10) -> float:
    vit = vit_tiny(img_size=112).eval()
    x = torch.randn(36 * panoramas, 3, 112, 112)
    with torch.no_grad():
        vit.forward_layers(x)  # warm-up
        t = time.perf_counter()
        for _ in range(repeats):
            vit.forward_layers(x)
    return (time.perf_counter() - t) / repeats / panoramas


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--panoramas", type=int, nargs="+", default=[1, 4])
    p.add_argument("--repeats", type=int, default=10)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    for n in a.panoramas:
        print(f"threads {a.threads}, {n} panorama(s) = {36 * n} views per call: "
              f"{seconds_per_panorama(n, a.repeats):.3f} s per panorama")


if __name__ == "__main__":
    main()
