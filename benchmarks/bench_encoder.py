"""Encoder cost on this CPU and the one-frame robustness table, measured side by side in one run.

    uv run python benchmarks/bench_encoder.py            # forward ms + peak RSS, B=1, m=2, N in {256,512,1024}
    uv run python benchmarks/bench_encoder.py --train    # also B=64, m=2, N=512 forward+backward
    uv run python benchmarks/bench_encoder.py --robust   # also the sensitivity table (temporal on/off)

Each timing runs in a fresh subprocess (so its peak RSS is its own) with torch.set_num_threads(2); the
other engineers' jobs share the 2 cores, so the load average is printed with the numbers. A 256x256
matmul is timed in the same subprocess as a speed reference for comparing runs.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

VARIANTS = {
    "equivariant (default)": {},
    "temporal off": {"use_temporal": False},
    "canonical off": {"use_canonical": False},
    "dp3 baseline": {"encoder_type": "dp3"},
}
FETCH = ["position:3", "position:3", "scalar:2"]


def _one(spec: dict) -> dict:
    import torch

    from lerobot_curveflow.geometry.encoder import CurveFlowEncoder

    torch.set_num_threads(spec["threads"])
    torch.manual_seed(0)
    enc = CurveFlowEncoder(n_obs_steps=2, state_dim=8, state_layout=FETCH, position_scale=0.1, **spec["kw"])
    b, n = spec["batch"], spec["points"]
    pts, state = torch.randn(b, 2, n, 3) * 0.2, torch.randn(b, 2, 8) * 0.1
    ref = torch.randn(256, 256)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

    def step():
        if spec["train"]:
            enc.zero_grad(set_to_none=True)
            enc(pts, state).cond.square().mean().backward()
        else:
            with torch.no_grad():
                enc(pts, state)

    reps = spec["reps"]
    for _ in range(2):
        step()
    t0 = time.perf_counter()
    for _ in range(reps):
        step()
    ms = (time.perf_counter() - t0) / reps * 1e3
    t0 = time.perf_counter()
    for _ in range(50):
        ref @ ref
    ref_ms = (time.perf_counter() - t0) / 50 * 1e3
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0
    return {
        "ms": ms,
        "ref_ms": ref_ms,
        "peak_mib": peak / 1024,
        "params": sum(p.numel() for p in enc.parameters()),
    }


def _run(spec: dict) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, "--one", json.dumps(spec)], check=True, capture_output=True, text=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _robust_table() -> None:
    import torch

    from lerobot_curveflow.geometry.encoder import CurveFlowEncoder
    from lerobot_curveflow.geometry.robustness import perturb_frame, sensitivity
    from lerobot_curveflow.geometry.synthetic import tabletop_window

    torch.set_num_threads(2)
    gen = torch.Generator().manual_seed(0)
    pts = tabletop_window(batch=8, frames=2, points=256, generator=gen)
    state = 0.1 * torch.randn(8, 2, 8, generator=gen, dtype=torch.float64)
    print("\nsensitivity of c to ONE perturbed frame (units of inter-scene spread; mean of 3 inits, N=256)")
    print(f"{'perturbation':<22}{'canonical':<11}{'frame':<14}{'temporal on':>12}{'off':>9}{'on/off':>8}")
    for kind, label in (("noise", "noise 1 cm"), ("drop", "30% dropped")):
        for canon in (True, False):
            for frame in (0, 1):
                pert = perturb_frame(pts, frame=frame, kind=kind, generator=gen)
                res = {}
                for temporal in (True, False):
                    vals = []
                    for seed in range(3):
                        torch.manual_seed(seed)
                        enc = CurveFlowEncoder(
                            n_obs_steps=2,
                            state_dim=8,
                            state_layout=FETCH,
                            use_temporal=temporal,
                            use_canonical=canon,
                            position_scale=0.1,
                        ).double()
                        vals.append(sensitivity(enc, pts, pert, state))
                    res[temporal] = sum(vals) / 3
                fname = "older (0)" if frame == 0 else "latest (1)"
                print(
                    f"{label:<22}{'on' if canon else 'off':<11}{fname:<14}{res[True]:>12.4f}{res[False]:>9.4f}"
                    f"{res[True] / res[False]:>8.3f}"
                )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--train", action="store_true", help="also time B=64 forward+backward")
    ap.add_argument("--robust", action="store_true", help="also print the robustness table")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(_one(json.loads(args.one))))
        return
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores, torch threads {args.threads}")
    print(
        f"{'variant':<24}{'B':>4}{'N':>6}{'mode':>10}{'ms':>10}{'peak MiB':>10}{'ref mm ms':>11}{'params':>9}"
    )
    rows = [(v, 1, n, False, 20) for v in VARIANTS for n in (256, 512, 1024)]
    if args.train:
        rows += [(v, 64, 512, True, 2) for v in VARIANTS]
    for name, b, n, train, reps in rows:
        spec = {
            "kw": VARIANTS[name],
            "batch": b,
            "points": n,
            "train": train,
            "reps": reps,
            "threads": args.threads,
        }
        r = _run(spec)
        mode = "fwd+bwd" if train else "forward"
        print(
            f"{name:<24}{b:>4}{n:>6}{mode:>10}{r['ms']:>10.1f}{r['peak_mib']:>10.1f}{r['ref_ms']:>11.2f}{r['params']:>9}"
        )
    print(f"load average {os.getloadavg()[0]:.2f}")
    if args.robust:
        _robust_table()


if __name__ == "__main__":
    main()
