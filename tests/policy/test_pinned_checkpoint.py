"""A tiny checkpoint committed with its outputs on fixed inputs: refactors must reproduce them.

Fails when a weight, a processor step or a computation (frame, encoder, head, sampler, loss) changes what
a saved checkpoint gives. If a change of outputs is intended, regenerate with
``uv run python tests/policy/pinned/make_pinned.py`` and say so in the commit.
"""

import importlib.util
from pathlib import Path

import torch
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from safetensors.torch import load_file

from lerobot_curveflow.modeling_curveflow import CurveFlowPolicy

PINNED = Path(__file__).parent / "pinned"


def _maker():
    spec = importlib.util.spec_from_file_location("make_pinned", PINNED / "make_pinned.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _load():
    ckpt = PINNED / "checkpoint"
    policy = CurveFlowPolicy.from_pretrained(ckpt).eval()
    pre = PolicyProcessorPipeline.from_pretrained(ckpt, config_filename="policy_preprocessor.json")
    post = PolicyProcessorPipeline.from_pretrained(
        ckpt,
        config_filename="policy_postprocessor.json",
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    return policy, pre, post, load_file(PINNED / "io.safetensors")


def test_the_pinned_checkpoint_gives_its_pinned_outputs():
    policy, pre, post, io = _load()
    got = _maker().outputs(policy, pre, post, io)
    for key, value in got.items():
        # Tolerances for CPU kernels that differ in the last bits between machines, far below any change
        # of a weight or a step.
        torch.testing.assert_close(value, io[f"expected.{key}"], rtol=1e-4, atol=1e-5, msg=key)


def test_the_pinned_outputs_move_when_a_weight_does():
    policy, pre, post, io = _load()
    with torch.no_grad():
        weight = policy.model.head.unet.final[1].weight
        weight.add_(1e-3 * torch.ones_like(weight))
    got = _maker().outputs(policy, pre, post, io)
    assert not torch.allclose(got["chunk"], io["expected.chunk"], rtol=1e-4, atol=1e-5)
