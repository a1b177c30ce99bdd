"""The 2-D demonstration (examples/flow_2d_demo.py): metric properties (fast) and an end-to-end short run (slow)."""

import importlib.util
import math
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).parents[2] / "examples" / "flow_2d_demo.py"


def _load_demo():
    spec = importlib.util.spec_from_file_location("flow_2d_demo", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


demo_2d = _load_demo()


def test_true_samples_have_the_gaussian_gap_fraction():
    g = torch.Generator().manual_seed(0)
    labels = torch.arange(40000) % 2
    frac = demo_2d.gap_fraction(demo_2d.sample_target(labels, generator=g), labels)
    assert frac == pytest.approx(math.exp(-4.5), abs=0.003)


def test_sliced_wasserstein_of_a_translation():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(500, 2, generator=g, dtype=torch.float64)
    assert demo_2d.sliced_wasserstein(x, x, generator=g) == 0.0
    shift = torch.tensor([0.6, -0.8], dtype=torch.float64)  # |c| = 1, E[(c . d)^2] = 1/2
    sw = demo_2d.sliced_wasserstein(x, x + shift, generator=g, n_proj=2048)
    assert sw == pytest.approx(1 / math.sqrt(2), rel=0.03)


def test_noise_is_far_from_the_target():
    g = torch.Generator().manual_seed(2)
    labels = torch.arange(4000) % 2
    sw_true, gap_true = demo_2d.conditional_metrics(
        demo_2d.sample_target(labels, generator=g), labels, generator=g
    )
    sw_noise, gap_noise = demo_2d.conditional_metrics(torch.randn(4000, 2, generator=g), labels, generator=g)
    assert sw_true < 0.5 * sw_noise and gap_true < 0.1 * gap_noise


@pytest.mark.slow
def test_demo_runs_and_learns(tmp_path):
    out = demo_2d.main(
        ["--steps", "400", "--seeds", "1", "--eval-samples", "2000", "--output-dir", str(tmp_path)]
    )
    assert (tmp_path / "flow_demo_2d.png").is_file() and (tmp_path / "results.json").is_file()
    noise_sw, noise_gap = out["baselines"]["N(0, I) noise"]
    for name, res in out["results"].items():
        m = res["seeds"][0]["metrics"]
        if "MeanFlow" in name:  # the one-step head learns less in 400 steps and not with more steps
            assert min(v[0] for v in m.values()) < 0.9 * noise_sw, name
            continue
        assert m["10"][0] < 0.5 * noise_sw, name
        assert m["10"][1] < 0.5 * noise_gap, name
        assert m["10"][0] < m["1"][0], name
    assert "linear RF, grid fitted to NFE" in out["results"]
