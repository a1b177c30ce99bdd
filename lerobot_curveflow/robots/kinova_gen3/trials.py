"""``curveflow-kinova-trials``: a policy's success over N trials on the twin through LeRobot's robot loop.

Each trial resets the twin to one seed (the collector's layout of that seed: seeds not collected are
held-out layouts), then runs the loop ``lerobot-rollout`` runs (``KinovaGen3.get_observation`` ->
LeRobot's ``SyncInferenceEngine``: ``prepare_observation_for_inference`` -> the checkpoint's preprocessor ->
``select_action`` -> postprocessor -> ``send_action``) at ``--fps`` (20) on the real-time twin, which
simulates on the wall clock as the arm moves on its own, until the task's success test holds or
``--max-seconds`` of simulated time pass (on the real-time twin, wall-clock time: a slow policy gets fewer
steps, as on the arm). Per step it records the time of each stage: ``observe`` (``get_observation``: the
camera read, depth render included, the state, and on the real-time twin the simulation catching up with the
clock), ``preprocess`` (the checkpoint's preprocessor: depth -> points), ``chunk`` (``select_action`` on
the steps that sample a new chunk; the others pop a queued action), ``postprocess``, ``send``
(``send_action``: safety layer and command; on the synchronous twin also the simulated period) and the whole
step, and counts the steps that overran the period. ``--no-realtime`` steps the synchronous twin one period
per step instead (the same success, no timing pressure).

    curveflow-kinova-trials --policy-path outputs/train/checkpoints/last/pretrained_model --trials 20 \\
        --seed 1000 --output results/kinova_trials.json

A trial that raises (a fault, a stop for lack of view) is a failure with its error kept; the run goes on
(a fault is cleared, a lost connection reconnected, before the next trial). Each trial also records where the
object ended against its target (``final_offset_mm``, ``final_yaw_error_deg``: ``KinovaTwin.placement_error``).
The twin renders the camera of the checkpoint's depth-to-points step (its size; a checkpoint whose intrinsics
or extrinsic are not the twin's at that size, one from a real camera, is refused).
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_curveflow import __version__ as curveflow_version
from lerobot_curveflow.flow.lowp import INFERENCE_GRAPHS, TracedSolverStep
from lerobot_curveflow.provenance import git_commit

logger = logging.getLogger(__name__)

STAGES = ("observe", "preprocess", "chunk", "postprocess", "send", "step")


class _Timed:
    """Wraps a callable and appends each call's seconds to ``times`` (its ``last`` too)."""

    def __init__(self, fn: Callable, times: list[float]):
        self.fn, self.times, self.last = fn, times, 0.0

    def __call__(self, *args, **kwargs):
        t = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.last = time.perf_counter() - t
            self.times.append(self.last)

    def __getattr__(self, name):  # a processor pipeline's other attributes
        return getattr(self.fn, name)


def summarize_ms(samples: list[float]) -> dict[str, float] | None:
    """Median, 95th percentile and max of ``samples`` (seconds) in ms; None when there are none."""
    if not samples:
        return None
    ms = np.asarray(samples) * 1000.0
    return {
        "median": float(np.median(ms)),
        "p95": float(np.percentile(ms, 95)),
        "max": float(ms.max()),
        "n": len(ms),
    }


def checkpoint_camera(preprocessor, *, name: str = "front") -> dict[str, Any] | None:
    """The camera spec of the robot camera ``name`` in a checkpoint's depth-to-points step (the camera its
    demonstrations were collected with: size, intrinsics, extrinsic), so that the twin renders that size;
    None when the preprocessor has no such camera (a checkpoint trained on points: the robot's default)."""
    key = f"observation.images.{name}_depth"
    for step in getattr(preprocessor, "steps", []):
        for spec in getattr(step, "cameras", None) or []:
            if isinstance(spec, dict) and spec.get("key") == key:
                return dict(spec)
    return None


def _size(spec: dict[str, Any]) -> dict[str, int]:
    return {"width": int(spec["width"]), "height": int(spec["height"])}


def check_twin_renders(checkpoint: dict[str, Any], twin: dict[str, Any], *, tol: float = 1e-4) -> None:
    """Raise unless the twin's camera at the checkpoint's size is the checkpoint's camera: the same
    intrinsics and camera-to-base extrinsic (a checkpoint of another camera, a real RealSense's, would get
    its points in the wrong place)."""
    names = ("fx", "fy", "cx", "cy")
    ours = np.array([float(twin[k]) for k in names] + list(np.ravel(twin["extrinsic"])))
    theirs = np.array([float(checkpoint[k]) for k in names] + list(np.ravel(checkpoint["extrinsic"])))
    if ours.shape != theirs.shape or not np.allclose(ours, theirs, atol=tol, rtol=tol):
        size = _size(checkpoint)
        raise ValueError(
            f"the checkpoint's camera is not the twin's at its size ({size['width']}x{size['height']}): "
            f"checkpoint {dict(zip(names, theirs[:4].round(3).tolist()))}, "
            f"twin {dict(zip(names, ours[:4].round(3).tolist()))} (fx, fy, cx, cy; the extrinsics compared "
            "too): run the trials with a checkpoint trained on demonstrations collected in the twin"
        )


NO_PLACEMENT = {"offset_mm": None, "yaw_error_deg": None}


def _placement(robot, *, trial: int, seed: int) -> dict[str, float | None]:
    """The trial's final placement (``KinovaGen3.placement_error``); ``NO_PLACEMENT`` when it cannot be read."""
    try:
        return robot.placement_error()
    except Exception as e:
        logger.warning("trial %d (seed %d): no placement error (%s: %s)", trial, seed, type(e).__name__, e)
        return dict(NO_PLACEMENT)


def _recover(robot) -> None:
    """After a failed trial: a fault cleared, a lost connection reconnected (a failure here is logged; the next
    trial then fails with its own error)."""
    from .backend import ArmConnectionError, ArmFaultError

    try:
        if isinstance(robot._error, ArmFaultError):
            robot.clear_fault()
        elif isinstance(robot._error, ArmConnectionError) or not robot.is_connected:
            robot.disconnect()
            robot.connect()
        else:
            robot.backend.stop()
    except Exception as e:
        logger.warning("could not recover the robot after a failed trial (%s: %s)", type(e).__name__, e)


def run_trials(
    *,
    policy_path: str | Path,
    trials: int,
    seed: int = 1000,
    fps: int = 20,
    max_seconds: float = 15.0,
    realtime: bool = True,
    task: str = "sort",
    task_split: str = "train",
    settle_periods: int = 10,
    device: str = "cpu",
    num_inference_steps: int | None = None,
    inference_graph: str | None = None,
    gripper_levels: list[float] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run ``trials`` trials on seeds ``seed..``; returns the per-trial results and the stage latencies."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.rollout.inference.sync import SyncInferenceEngine
    from lerobot.utils.constants import OBS_STR
    from lerobot.utils.feature_utils import build_dataset_frame, combine_feature_dicts, hw_to_dataset_features
    from tqdm import tqdm

    from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy

    from .config_kinova_gen3 import KinovaGen3CameraConfig, KinovaGen3Config
    from .kinova_gen3 import KinovaGen3
    from .schema import ACTION_KEYS

    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    started = datetime.now(UTC).isoformat(timespec="seconds")
    from lerobot_curveflow.configuration_curveflow import CurveFlowConfig

    config = CurveFlowConfig.from_pretrained(str(policy_path))
    config.device = device
    if num_inference_steps is not None:  # the sampler's steps (None: the checkpoint's), as --policy.* would
        config.num_inference_steps = int(num_inference_steps)
        config.inference_time_grid = None
    if inference_graph is not None:  # "eager" | "traced" (None: the checkpoint's)
        config.inference_graph = inference_graph
    policy = CurveFlowPolicy.from_pretrained(str(policy_path), config=config)
    policy.to(device).eval()
    pre, post = make_pre_post_processors(
        policy.config,
        pretrained_path=str(policy_path),
        preprocessor_overrides={"device_processor": {"device": device}},
    )
    camera = checkpoint_camera(pre)
    config = KinovaGen3Config(
        camera=KinovaGen3CameraConfig() if camera is None else KinovaGen3CameraConfig(**_size(camera)),
        fps=fps,
        twin_realtime=realtime,
        calibration_dir=Path(tempfile.gettempdir()) / "kinova_gen3_calib",
        write_camera_file=False,
        task=task,
        task_split=task_split,
        gripper_levels=gripper_levels,
    )
    if camera is not None:
        check_twin_renders(camera, config.camera.depth_to_points_spec())
    robot = KinovaGen3(config)
    features = combine_feature_dicts(
        hw_to_dataset_features(robot.action_features, "action"),
        hw_to_dataset_features(robot.observation_features, OBS_STR),
    )
    times: dict[str, list[float]] = {k: [] for k in STAGES}
    timed_pre = _Timed(pre, times["preprocess"])
    timed_post = _Timed(post, times["postprocess"])
    chunk_times: list[float] = []
    _warm_up(policy)
    select = policy.select_action

    def select_action(batch):
        new_chunk = len(policy._queues["action"]) == 0
        t = time.perf_counter()
        out = select(batch)
        if new_chunk:
            chunk_times.append(time.perf_counter() - t)
        return out

    policy.select_action = select_action
    engine = SyncInferenceEngine(
        policy=policy,
        preprocessor=timed_pre,
        postprocessor=timed_post,
        dataset_features=features,
        ordered_action_keys=list(ACTION_KEYS),
        task="",
        device=device,
        robot_type=robot.name,
    )
    period = 1.0 / fps
    results, overruns, steps_total = [], 0, 0
    robot.connect()
    try:
        for i in tqdm(range(trials), desc="kinova trials", disable=not progress):
            s = seed + i
            start, steps, success, error, laid_out = time.perf_counter(), 0, False, None, False
            end = dict(NO_PLACEMENT)  # a trial that failed before its layout was laid out
            try:
                robot.reset_twin(seed=s)
                laid_out = True  # the twin holds this trial's layout
                engine.reset()
                policy.reset()
                twin = robot.backend
                while twin.sim_time < max_seconds:
                    t0 = time.perf_counter()
                    obs = robot.get_observation()
                    t1 = time.perf_counter()
                    frame = build_dataset_frame(features, obs, prefix=OBS_STR)
                    action = engine.get_action(frame)
                    t2 = time.perf_counter()
                    robot.send_action({k: float(action[j]) for j, k in enumerate(ACTION_KEYS)})
                    t3 = time.perf_counter()
                    times["observe"].append(t1 - t0)
                    times["send"].append(t3 - t2)
                    times["step"].append(t3 - t0)
                    steps += 1
                    if t3 - t0 > period:
                        overruns += 1
                    if twin.is_success():
                        if realtime:  # the supervisor thread keeps simulating on the clock
                            time.sleep(settle_periods * period)
                        else:
                            robot.advance_twin(settle_periods)
                        success = twin.is_success()
                        if success:
                            break
                    if realtime:
                        time.sleep(max(0.0, period - (time.perf_counter() - t0)))
                end = _placement(robot, trial=i, seed=s)
            except Exception as e:  # one bad trial must not end the run
                error = f"{type(e).__name__}: {e}"
                logger.warning("trial %d (seed %d) failed with %s", i, s, error)
                if laid_out:  # where it was left, before the recovery moves on
                    end = _placement(robot, trial=i, seed=s)
                _recover(robot)
            steps_total += steps
            results.append(
                {
                    "seed": s,
                    "success": bool(success),
                    "steps": steps,
                    "seconds": time.perf_counter() - start,
                    "error": error,
                    # where the object ended against its target (twin.placement_error)
                    "final_offset_mm": end["offset_mm"],
                    "final_yaw_error_deg": end["yaw_error_deg"],
                }
            )
    finally:
        robot.disconnect()
        policy.select_action = select
    times["chunk"] = chunk_times
    n_ok = sum(r["success"] for r in results)
    return {
        "policy_path": str(policy_path),
        "task": task,
        "task_split": task_split,
        "trials": results,
        "success_rate": n_ok / len(results),
        "seeds": [seed, seed + trials - 1],
        "fps": fps,
        "realtime": realtime,
        "max_seconds": max_seconds,
        "latency_ms": {k: summarize_ms(v) for k, v in times.items()},
        "steps_over_period": overruns,
        "steps": steps_total,
        "num_inference_steps": policy.config.num_inference_steps,
        "inference_graph": policy.config.inference_graph,
        "solver_step_traced_shapes": _traced_graphs(policy),
        "gripper_levels": config.gripper_levels,
        "camera": {"width": config.camera.width, "height": config.camera.height},
        # what the latencies depend on besides the machine: torch's CPU threads, the package, when it ran
        "torch_threads": torch.get_num_threads(),
        "curveflow_version": curveflow_version,
        "git_commit": git_commit(Path(__file__).resolve().parent),  # "unknown" outside a checkout
        "started_utc": started,
        "finished_utc": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def _warm_up(policy, *, calls: int = 3) -> None:
    """Sample a few chunks from a zero condition before the first trial, so that what the first chunk builds
    (the traced solver step's graph: 0.4-0.7 s here; a bfloat16 copy) is outside every trial's clock. It touches
    neither the twin nor the policy's queues; a failure here is logged and left to the trials."""
    head = policy._inference_model().head
    param = next(head.parameters())
    cond = torch.zeros(1, head.cond_dim, device=param.device, dtype=param.dtype)
    noise = torch.zeros(1, head.horizon, head.action_dim, device=param.device, dtype=param.dtype)
    try:
        with torch.inference_mode():
            for _ in range(calls):  # TorchScript optimises a graph over its first calls
                head.sample(cond, noise=noise)
    except Exception as e:  # the trials report what fails
        logger.warning("warm-up chunk failed with %s: %s", type(e).__name__, e)


def _traced_graphs(policy) -> int:
    """How many input shapes the policy's solver step traced (``--policy.inference_graph=traced`` on CPU;
    0: it ran untraced); the trials sample one shape, traced in the warm-up."""
    cache = policy._inference_model().head._lowp_cache
    step = None if cache is None else cache[1]
    return (
        sum(isinstance(g, torch.jit.ScriptModule) for g in step._graphs.values())
        if isinstance(step, TracedSolverStep)
        else 0
    )


def format_report(report: dict[str, Any]) -> str:
    lines = [
        f"{report['task']} ({report['task_split']} objects): "
        f"success {100 * report['success_rate']:.1f}% over {len(report['trials'])} trials "
        f"(seeds {report['seeds'][0]}-{report['seeds'][1]}, {'real time' if report['realtime'] else 'synchronous'}"
        f" at {report['fps']} Hz, NFE {report['num_inference_steps']}, "
        f"{'traced' if report.get('solver_step_traced_shapes') else 'eager'} solver step, "
        f"{report.get('torch_threads', '?')} torch thread(s), gripper levels {report['gripper_levels']})",
        f"steps over the {1000 / report['fps']:.0f} ms period: {report['steps_over_period']} of {report['steps']}",
        "| stage | median ms | p95 ms | max ms | n |",
        "|---|---|---|---|---|",
    ]
    for stage, s in report["latency_ms"].items():
        if s is not None:
            lines.append(f"| {stage} | {s['median']:.1f} | {s['p95']:.1f} | {s['max']:.1f} | {s['n']} |")
    failed = [r for r in report["trials"] if not r["success"] and r.get("final_offset_mm") is not None]
    if failed:
        yaws = [r["final_yaw_error_deg"] for r in failed if r.get("final_yaw_error_deg") is not None]
        yaw = f", yaw off by {np.median(yaws):.1f} deg" if yaws else ""
        lines.append(
            f"{len(failed)} failed trial(s) ended with the object, median, "
            f"{np.median([r['final_offset_mm'] for r in failed]):.1f} mm from its target's centre{yaw}"
        )
    errors = [r for r in report["trials"] if r["error"]]
    if errors:
        lines.append(
            f"{len(errors)} trial(s) ended with an error, e.g. seed {errors[0]['seed']}: {errors[0]['error']}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="curveflow-kinova-trials", description=__doc__.splitlines()[0])
    p.add_argument("--policy-path", required=True, help="a checkpoint's pretrained_model folder")
    p.add_argument("--task", default="sort", help="the twin's task (robots/kinova_gen3/tasks)")
    p.add_argument("--split", default="train", choices=["train", "unseen"], help="the task's objects")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000, help="first layout seed (collectors start at 0)")
    p.add_argument("--fps", type=int, default=20)
    p.add_argument("--max-seconds", type=float, default=15.0)
    p.add_argument("--no-realtime", action="store_true", help="step the synchronous twin instead")
    p.add_argument("--device", default="cpu")
    p.add_argument("--num-inference-steps", type=int, help="the sampler's steps (default: the checkpoint's)")
    p.add_argument(
        "--inference-graph",
        choices=list(INFERENCE_GRAPHS),
        help="the sampler's solver step (--policy.inference_graph; default: the checkpoint's)",
    )
    p.add_argument(
        "--gripper-levels",
        type=float,
        nargs="+",
        help="round each gripper command to the nearest of these openings (the robot's gripper_levels)",
    )
    p.add_argument("--output", type=Path, help="write the report as JSON here")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    report = run_trials(
        policy_path=a.policy_path,
        trials=a.trials,
        seed=a.seed,
        fps=a.fps,
        max_seconds=a.max_seconds,
        realtime=not a.no_realtime,
        task=a.task,
        task_split=a.split,
        device=a.device,
        num_inference_steps=a.num_inference_steps,
        inference_graph=a.inference_graph,
        gripper_levels=a.gripper_levels,
    )
    print(format_report(report))
    if a.output:
        a.output.parent.mkdir(parents=True, exist_ok=True)
        a.output.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
