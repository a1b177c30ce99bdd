"""2-D demonstration: linear rectified flow vs curvature-guided flow with and without eq. 23, the linear
heads sampled on a time grid fitted to each NFE (``time_grid.py``), and the one-step heads (mean velocity,
shortcut; ``--variants`` picks variants). The shortcut head is trained on jumps 1, 1/2, ..., 2^-(levels-1):
its NFE-10 row takes jumps of 1/10, between trained lengths (the network interpolates in h).

Target: a label-conditioned mixture of isotropic Gaussians on a ring (label 0: 8 modes on radius 1.5,
label 1: 3 modes on radius 1.0), std 0.1, so modes are separated by low-density gaps and the density is
known exactly. The same ``CurveFlowHead`` as the policy is trained on it (horizon 1, action_dim 2, a
one-level U-Net with kernel 1, i.e. a FiLM-conditioned residual MLP; the condition is the one-hot label).

Metrics per NFE (Euler steps), mean +- std over seeds:
* SW2: sliced 2-Wasserstein distance (256 random directions) between generated and fresh true samples;
* gap: fraction of samples farther than 3 std from every mode of their label (true samples: exp(-4.5)).

Run: ``uv run python examples/flow_2d_demo.py``; ``--help`` for options. It imports the package and is not
part of it (the head it trains is ``lerobot_curveflow.flow.head.CurveFlowHead``).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from torch import Tensor

from lerobot_curveflow.flow.curvature import curvature_regulariser
from lerobot_curveflow.flow.head import CurveFlowHead
from lerobot_curveflow.flow.time_grid import fit_time_grid

MODE_STD = 0.1
GAP_RADIUS = 3.0 * MODE_STD
RINGS = ((8, 1.5, 0.0), (3, 1.0, math.pi / 6))  # (modes, radius, angle offset) per label
NFES = (1, 2, 4, 10)


def mode_centres(label: int) -> Tensor:
    """Mode centres of one label; (M, 2)."""
    n, radius, offset = RINGS[label]
    angles = offset + 2 * math.pi * torch.arange(n, dtype=torch.float64) / n
    return radius * torch.stack([angles.cos(), angles.sin()], dim=-1)


def sample_target(labels: Tensor, *, generator: torch.Generator, stratified: bool = False) -> Tensor:
    """Exact samples of the conditional mixture; labels (N,) -> (N, 2) float32.

    ``stratified``: modes taken in turn (exact mode proportions), the low-variance reference for SW2.
    """
    out = torch.empty(labels.shape[0], 2, dtype=torch.float64)
    for label in range(len(RINGS)):
        idx = (labels == label).nonzero().squeeze(-1)
        centres = mode_centres(label)
        if stratified:
            pick = torch.arange(idx.numel()) % centres.shape[0]
        else:
            pick = torch.randint(centres.shape[0], (idx.numel(),), generator=generator)
        noise = torch.randn(idx.numel(), 2, generator=generator, dtype=torch.float64)
        out[idx] = centres[pick] + MODE_STD * noise
    return out.float()


def gap_fraction(points: Tensor, labels: Tensor) -> float:
    """Fraction of points farther than 3 std from every mode of their own label."""
    far = torch.zeros(points.shape[0], dtype=torch.bool)
    for label in range(len(RINGS)):
        idx = labels == label
        d = torch.cdist(points[idx].double(), mode_centres(label)).min(dim=1).values
        far[idx] = d > GAP_RADIUS
    return far.float().mean().item()


def sliced_wasserstein(x: Tensor, y: Tensor, *, generator: torch.Generator, n_proj: int = 256) -> float:
    """Sliced 2-Wasserstein distance between equal-size clouds x, y (N, 2)."""
    theta = torch.rand(n_proj, generator=generator, dtype=torch.float64) * math.pi
    dirs = torch.stack([theta.cos(), theta.sin()], dim=0)
    px = torch.sort(x.double() @ dirs, dim=0).values
    py = torch.sort(y.double() @ dirs, dim=0).values
    return (px - py).square().mean().sqrt().item()


def conditional_metrics(points: Tensor, labels: Tensor, *, generator: torch.Generator) -> tuple[float, float]:
    """(SW2 averaged over labels against fresh true samples, gap fraction)."""
    sw = []
    for label in range(len(RINGS)):
        idx = labels == label
        truth = sample_target(labels[idx], generator=generator, stratified=True)
        sw.append(sliced_wasserstein(points[idx], truth, generator=generator))
    return sum(sw) / len(sw), gap_fraction(points, labels)


def one_hot(labels: Tensor) -> Tensor:
    return torch.nn.functional.one_hot(labels, len(RINGS)).float()


VARIANTS = {
    "linear RF": dict(schedule="linear", curvature_weight=0.0),
    "curved, lambda=0": dict(schedule="curved", curvature_weight=0.0),
    "curved + reg": dict(schedule="curved"),  # lambda from --curvature-weight
    "mean velocity (MeanFlow)": dict(schedule="linear", curvature_weight=0.0, objective="mean_velocity"),
    "shortcut": dict(schedule="linear", curvature_weight=0.0, objective="shortcut"),
}
# Evaluated on the trained "linear RF" heads with a time grid fitted to each NFE (``time_grid.py``).
FITTED = "linear RF, grid fitted to NFE"


def train_head(variant: dict, *, seed: int, args: argparse.Namespace) -> tuple[CurveFlowHead, list[float]]:
    torch.manual_seed(seed)
    head = CurveFlowHead(
        action_dim=2,
        horizon=1,
        cond_dim=len(RINGS),
        down_dims=(args.width,),
        kernel_size=1,
        n_groups=8,
        time_embed_dim=32,
        curvature_grid_size=64,
        max_warp=args.max_warp,
        **{"curvature_weight": args.curvature_weight, **variant},
    )
    opt = torch.optim.Adam(head.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=args.steps)
    g = torch.Generator().manual_seed(10_000 + seed)
    losses = []
    for _ in range(args.steps):
        labels = torch.randint(len(RINGS), (args.batch_size,), generator=g)
        x0 = sample_target(labels, generator=g).unsqueeze(1)
        loss, _ = head.compute_loss(x0, one_hot(labels), generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    return head.eval(), losses


def schedule_summary(head: CurveFlowHead) -> dict[str, float]:
    """What the learned a(t), b(t) did: deviation from linear, min radius, eq. 23 integral, warp blends."""
    t = torch.linspace(0, 1, 201, dtype=torch.float64)
    sch = head.schedule.double()
    with torch.no_grad():
        v = sch.derivatives(t)
        reg = curvature_regulariser(sch, grid_size=256, method="analytic", dtype=torch.float64).item()
        out = {
            "max|a-(1-t)|": (v.a - (1 - t)).abs().max().item(),
            "max|b-t|": (v.b - t).abs().max().item(),
            "min(a^2+b^2)": (v.a.square() + v.b.square()).min().item(),
            "int twist^2": reg,
            "s_a": (sch.warp_a.max_warp * torch.sigmoid(sch.warp_a.scale_logit)).item(),
            "s_b": (sch.warp_b.max_warp * torch.sigmoid(sch.warp_b.scale_logit)).item(),
            "b(0.5)": sch.derivatives(torch.tensor([0.5], dtype=torch.float64)).b.item(),
            "a(0.5)": sch.derivatives(torch.tensor([0.5], dtype=torch.float64)).a.item(),
        }
    head.schedule.float()
    return out


def fitted_grids(head: CurveFlowHead, *, seed: int, n: int = 512) -> dict[int, list[float]]:
    """A time grid per NFE fitted to the head's own fine solve, on noise that evaluation does not use."""
    g = torch.Generator().manual_seed(30_000 + seed)
    labels = torch.arange(n) % len(RINGS)
    cond = one_hot(labels)
    noise = torch.randn(n, 1, 2, generator=g)
    head.requires_grad_(False)
    grids = {nfe: fit_time_grid(lambda z, t: head.unet(z, t, cond), noise, num_steps=nfe) for nfe in NFES}
    head.requires_grad_(True)
    return grids


def evaluate(
    head: CurveFlowHead, *, seed: int, n: int, grids: dict[int, list[float]] | None = None
) -> dict[int, tuple[float, float]]:
    g = torch.Generator().manual_seed(20_000 + seed)
    labels = torch.arange(n) % len(RINGS)
    noise = torch.randn(n, 1, 2, generator=g)
    out = {}
    for nfe in NFES:
        grid = None if grids is None else grids[nfe]
        pts = head.sample(one_hot(labels), noise=noise, num_steps=nfe, method="euler", grid=grid)[:, 0]
        out[nfe] = conditional_metrics(pts, labels, generator=g)
    return out


def _fmt(values: list[float], scale: float = 1.0, digits: int = 3) -> str:
    x = torch.tensor(values) * scale
    std = x.std().item() if len(values) > 1 else 0.0
    return f"{x.mean().item():.{digits}f} ± {std:.{digits}f}"


def make_plot(heads: dict[str, CurveFlowHead], path: Path, *, n: int = 1500) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(heads), 4, figsize=(16, 4 * len(heads)), squeeze=False)
    g = torch.Generator().manual_seed(0)
    labels = torch.arange(n) % len(RINGS)
    noise = torch.randn(n, 1, 2, generator=g)
    colors = ["tab:blue", "tab:orange"]
    for row, (name, head) in enumerate(heads.items()):
        for col, nfe in enumerate((1, 10)):
            pts = head.sample(one_hot(labels), noise=noise, num_steps=nfe)[:, 0]
            ax = axes[row, col]
            for label in range(len(RINGS)):
                p = pts[labels == label]
                ax.scatter(p[:, 0], p[:, 1], s=2, alpha=0.5, c=colors[label])
            ax.set_title(f"{name}: samples, Euler NFE={nfe}")
            ax.set_xlim(-2.5, 2.5)
            ax.set_ylim(-2.5, 2.5)
            ax.set_aspect("equal")
        _, traj = head.sample(one_hot(labels[:120]), noise=noise[:120], num_steps=40, return_trajectory=True)
        ax = axes[row, 2]
        for i in range(120):
            ax.plot(traj[:, i, 0, 0], traj[:, i, 0, 1], lw=0.6, c=colors[int(labels[i])], alpha=0.7)
        ax.scatter(traj[-1, :, 0, 0], traj[-1, :, 0, 1], s=4, c="k")
        ax.set_title(f"{name}: ODE trajectories (t=1 -> 0)")
        ax.set_xlim(-3, 3)
        ax.set_ylim(-3, 3)
        ax.set_aspect("equal")
        t = torch.linspace(0, 1, 101)
        with torch.no_grad():
            a, b = head.schedule(t)
        ax = axes[row, 3]
        ax.plot(1 - t, t, "k--", lw=1, label="linear: a=1-t, b=t")
        ax.plot(a, b, "r", lw=2, label="learned (a(t), b(t))")
        ax.set_xlabel("a (data coefficient)")
        ax.set_ylabel("b (noise coefficient)")
        ax.set_aspect("equal")
        ax.legend(loc="upper right", fontsize=8)
        ax.set_title(f"{name}: path coefficients")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1500, help="training steps per run")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--width", type=int, default=64, help="U-Net width (one level)")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument(
        "--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS), help="default: all"
    )
    p.add_argument("--curvature-weight", type=float, default=1.0, help="lambda of the regularised variant")
    p.add_argument("--max-warp", type=float, default=0.3, help="schedule bound |g(t) - t| < max_warp")
    p.add_argument("--eval-samples", type=int, default=8000)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: leave as is)")
    p.add_argument("--output-dir", type=Path, default=Path("outputs/flow_demo"))
    p.add_argument("--no-plot", action="store_true")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    """Train the variants over seeds (and fit the linear heads' time grids), print the table, save results."""
    args = parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    results: dict[str, dict] = {}
    last_heads: dict[str, CurveFlowHead] = {}
    fitted: list[dict] = []
    for name, variant in VARIANTS.items():
        if name not in args.variants:
            continue
        per_seed = []
        for seed in range(args.seeds):
            head, losses = train_head(variant, seed=seed, args=args)
            metrics = evaluate(head, seed=seed, n=args.eval_samples)
            per_seed.append(
                {
                    "metrics": {str(k): v for k, v in metrics.items()},
                    "final_loss": sum(losses[-100:]) / len(losses[-100:]),
                    "schedule": schedule_summary(head),
                }
            )
            last_heads[name] = head
            print(
                f"[{time.perf_counter() - t0:6.1f}s] {name} seed {seed}: final loss {per_seed[-1]['final_loss']:.4f}"
            )
            if name == "linear RF":
                grids = fitted_grids(head, seed=seed)
                fitted.append(
                    {
                        "metrics": {
                            str(k): v
                            for k, v in evaluate(head, seed=seed, n=args.eval_samples, grids=grids).items()
                        },
                        "final_loss": per_seed[-1]["final_loss"],
                        "schedule": per_seed[-1]["schedule"],
                        "grids": {str(k): v for k, v in grids.items()},
                    }
                )
        results[name] = {"variant": {**variant}, "seeds": per_seed}
        if name == "linear RF":
            results[FITTED] = {"variant": {**variant, "grid": "fitted to NFE"}, "seeds": fitted}

    g = torch.Generator().manual_seed(123)
    labels = torch.arange(args.eval_samples) % len(RINGS)
    truth_sw, truth_gap = conditional_metrics(sample_target(labels, generator=g), labels, generator=g)
    noise_sw, noise_gap = conditional_metrics(
        torch.randn(args.eval_samples, 2, generator=g), labels, generator=g
    )
    baselines = {"true samples": (truth_sw, truth_gap), "N(0, I) noise": (noise_sw, noise_gap)}

    lam = args.curvature_weight
    lines = [
        f"2-D ring mixture, {args.seeds} seeds, {args.steps} steps, Euler; lambda={lam}, max_warp={args.max_warp}",
        "| variant | NFE | SW2 (lower better) | gap fraction % |",
        "|---|---|---|---|",
    ]
    for name, res in results.items():
        for nfe in NFES:
            sw = [s["metrics"][str(nfe)][0] for s in res["seeds"]]
            gap = [s["metrics"][str(nfe)][1] for s in res["seeds"]]
            lines.append(f"| {name} | {nfe} | {_fmt(sw)} | {_fmt(gap, 100.0, 2)} |")
    for name, (sw, gap) in baselines.items():
        lines.append(f"| {name} (reference) | - | {sw:.3f} | {100 * gap:.2f} |")
    lines.append("")
    lines.append(
        "| variant | final loss (eq. 25) | max abs(b - t) | max abs(a - (1-t)) | min(a^2+b^2) | int twist^2 |"
    )
    lines.append("|---|---|---|---|---|---|")
    for name, res in results.items():
        seeds = res["seeds"]
        lines.append(
            f"| {name} | {_fmt([s['final_loss'] for s in seeds], digits=4)} "
            f"| {_fmt([s['schedule']['max|b-t|'] for s in seeds])} "
            f"| {_fmt([s['schedule']['max|a-(1-t)|'] for s in seeds])} "
            f"| {_fmt([s['schedule']['min(a^2+b^2)'] for s in seeds])} "
            f"| {_fmt([s['schedule']['int twist^2'] for s in seeds])} |"
        )
    table = "\n".join(lines)
    print(table)
    args.output_dir.mkdir(parents=True, exist_ok=True)
    summary = {"args": {k: str(v) for k, v in vars(args).items()}, "results": results, "baselines": baselines}
    (args.output_dir / "results.json").write_text(json.dumps(summary, indent=2))
    (args.output_dir / "table.md").write_text(table + "\n")
    if not args.no_plot:
        plot = args.output_dir / "flow_demo_2d.png"
        make_plot(last_heads, plot)
        print(f"plot saved to {plot}")
    print(f"results saved to {args.output_dir / 'results.json'} ({time.perf_counter() - t0:.0f}s)")
    summary["table"] = table
    return summary


if __name__ == "__main__":
    main()
