"""Sampler latency of CurveFlowHead next to one U-Net call (horizon 16, action_dim 10, batch 1).

Prints, for Euler NFE 1..10: the head's sampler (FiLM terms precomputed once per call), a plain loop that
calls the U-Net with (z, t, c) at every step, and NFE x one U-Net call; all measured side by side in one
run (median over repeats). Run: ``uv run python benchmarks/bench_sampler.py [--threads 1 --repeats 30]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from lerobot_curveflow.flow.head import CurveFlowHead
from lerobot_curveflow.flow.solver import integrate


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--cond-dim", type=int, default=256)
    p.add_argument("--down-dims", type=int, nargs="+", default=[256, 512, 1024])
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    head = CurveFlowHead(
        action_dim=10, horizon=16, cond_dim=args.cond_dim, down_dims=tuple(args.down_dims), init_std=0.5
    )
    head = head.to(device).eval()
    n_params = sum(p.numel() for p in head.parameters())
    cond = torch.randn(1, args.cond_dim, device=device)
    noise = torch.randn(1, 16, 10, device=device)

    def timed(fn):
        def run():
            fn()
            sync()

        return median_ms(run, args.repeats)

    with torch.inference_mode():
        unet_ms = timed(lambda: head.unet(noise, torch.ones(1, device=device), cond))
        print(
            f"device={device}, threads={torch.get_num_threads()}, params={n_params / 1e6:.2f} M, "
            f"down_dims={tuple(args.down_dims)}, cond_dim={args.cond_dim}, repeats={args.repeats}"
        )
        print(f"one U-Net call (B=1, H=16, A=10): {unet_ms:.2f} ms")
        print("| NFE | head.sample ms | plain loop ms | NFE x U-Net ms | sample / (NFE x U-Net) |")
        print("|---|---|---|---|---|")
        for nfe in range(1, 11):
            sample_ms = timed(lambda n=nfe: head.sample(cond, noise=noise, num_steps=n, method="euler"))

            def plain(n=nfe):
                return integrate(
                    lambda z, t: head.unet(z, torch.full((1,), t, device=device), cond),
                    noise,
                    num_steps=n,
                    method="euler",
                )

            plain_ms = timed(plain)
            print(
                f"| {nfe} | {sample_ms:.2f} | {plain_ms:.2f} | {nfe * unet_ms:.2f} | "
                f"{sample_ms / (nfe * unet_ms):.3f} |"
            )
        print("| solver (NFE 4) | head.sample ms |")
        print("|---|---|")
        for method, steps in (("euler", 4), ("midpoint", 2), ("heun", 2), ("rk4", 1)):
            ms = timed(lambda m=method, s=steps: head.sample(cond, noise=noise, num_steps=s, method=m))
            print(f"| {method} x{steps} | {ms:.2f} |")


if __name__ == "__main__":
    main()
