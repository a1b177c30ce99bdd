"""Encoder cost on this CPU and the one-frame robustness table, measured side by side in one run.

    uv run python benchmarks/bench_encoder.py            # forward ms + peak RSS, B=1, m=2, N in {256,512,1024}
    uv run python benchmarks/bench_encoder.py --train    # also train steps B=32, N=256 and B=64, N=512 (fwd+bwd)
    uv run python benchmarks/bench_encoder.py --robust   # also the sensitivity table (temporal on/off)
    uv run python benchmarks/bench_encoder.py --train --threads 2 1 --baseline 8be9104   # before/after

Each timing runs in a fresh subprocess (so its peak RSS is its own) with torch.set_num_threads(T) for
each T of ``--threads``; the other engineers' jobs share the 2 cores, so the load average is printed with
the numbers. A 256x256 matmul is timed in the same subprocess as a speed reference for comparing runs.
``--baseline REV`` also runs every row of the paper-frame equivariant variant on the package as of git revision REV
(extracted with ``git archive`` to a temporary folder put first on PYTHONPATH), right before the current
code, and prints the speed-up and the largest |cond difference| of the two on the same seeded weights
and inputs (same maths: it should be at rounding level).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

VARIANTS = {
    "equivariant (paper frame)": {},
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

    if spec.get("cond_out"):  # same seeded weights and inputs in both codes: save c for the comparison
        with torch.no_grad():
            torch.save(enc(pts, state).cond, spec["cond_out"])
    reps = spec["reps"]
    for _ in range(1 if spec["train"] else 2):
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
        "src": sys.modules[CurveFlowEncoder.__module__].__file__,
    }


def _run(spec: dict, *, pythonpath: str | None = None) -> dict:
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run(
        [sys.executable, __file__, "--one", json.dumps(spec)],
        check=True,
        capture_output=True,
        text=True,
        env=env,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _extract(rev: str, dest: Path) -> None:
    """The package ``lerobot_curveflow`` as of git revision ``rev`` -> ``dest/lerobot_curveflow``."""
    root = Path(__file__).resolve().parents[1]
    tar = subprocess.run(
        ["git", "-C", str(root), "archive", rev, "lerobot_curveflow"], check=True, capture_output=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=tar, check=True)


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
    ap.add_argument(
        "--train", action="store_true", help="also time train steps (fwd+bwd) B=32, N=256 and B=64, N=512"
    )
    ap.add_argument("--robust", action="store_true", help="also print the robustness table")
    ap.add_argument("--threads", type=int, nargs="+", default=[2], help="torch threads, one table each")
    ap.add_argument("--baseline", metavar="REV", help="also time the package at git revision REV")
    ap.add_argument("--only-default", action="store_true", help="only the default variant's rows")
    args = ap.parse_args()
    if args.one:
        print(json.dumps(_one(json.loads(args.one))))
        return
    names = ["equivariant (paper frame)"] if args.only_default else list(VARIANTS)
    rows = [(v, 1, n, False, 20) for v in names for n in (256, 512, 1024)]
    if args.train:
        rows += [(v, b, n, True, 2) for v in names for b, n in ((32, 256), (64, 512))]
    with tempfile.TemporaryDirectory() as tmp:
        if args.baseline:
            _extract(args.baseline, Path(tmp))
        for threads in args.threads:
            _table(rows, threads=threads, baseline=args.baseline, tmp=tmp)
    if args.robust:
        _robust_table()


def _table(rows: list, *, threads: int, baseline: str | None, tmp: str) -> None:
    print(f"\nload average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores, torch threads {threads}")
    head = (
        f"{'variant':<24}{'B':>4}{'N':>6}{'mode':>10}{'ms':>10}{'peak MiB':>10}{'ref mm ms':>11}{'params':>9}"
    )
    if baseline:
        head += f"{'base ms':>10}{'base MiB':>10}{'speed-up':>10}{'max|dc|':>10}"
    print(head)
    for name, b, n, train, reps in rows:
        spec = {
            "kw": VARIANTS[name],
            "batch": b,
            "points": n,
            "train": train,
            "reps": reps,
            "threads": threads,
        }
        with_base = baseline is not None and name == "equivariant (paper frame)"
        if with_base:
            r0 = _run({**spec, "cond_out": f"{tmp}/c0.pt"}, pythonpath=tmp)
            if not r0["src"].startswith(tmp):
                raise RuntimeError(f"the baseline run imported {r0['src']}, not the copy in {tmp}")
            spec["cond_out"] = f"{tmp}/c1.pt"
        r = _run(spec)
        mode = "fwd+bwd" if train else "forward"
        line = f"{name:<24}{b:>4}{n:>6}{mode:>10}{r['ms']:>10.1f}{r['peak_mib']:>10.1f}{r['ref_ms']:>11.2f}{r['params']:>9}"
        if with_base:
            import torch

            diff = (torch.load(f"{tmp}/c0.pt") - torch.load(f"{tmp}/c1.pt")).abs().max().item()
            line += f"{r0['ms']:>10.1f}{r0['peak_mib']:>10.1f}{r0['ms'] / r['ms']:>10.2f}{diff:>10.1e}"
        print(line, flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
