"""Noise / 30% drop in ONE frame: c moves less with the temporal branch than without (paper Table III).

Sensitivity is measured in units of the inter-scene spread of c (lerobot_curveflow.geometry.robustness),
averaged over 3 weight initialisations on fixed synthetic tabletop windows. Asserted margin: the temporal
encoder's sensitivity is at most 0.95 of the per-frame encoder's. Not asserted (and reported instead): a
perturbed LATEST frame with the canonical frame on, where the change of R dominates both variants.
"""

import pytest
import torch

from lerobot_curveflow.geometry.encoder import CurveFlowEncoder
from lerobot_curveflow.geometry.robustness import perturb_frame, sensitivity
from lerobot_curveflow.geometry.synthetic import tabletop_window

MARGIN = 0.95
FETCH = ["position:3", "position:3", "scalar:2"]


def _mean_sensitivity(points, perturbed, state, *, use_temporal, use_canonical):
    vals = []
    for seed in range(3):
        torch.manual_seed(seed)
        enc = CurveFlowEncoder(
            n_obs_steps=2,
            state_dim=8,
            state_layout=FETCH,
            use_temporal=use_temporal,
            use_canonical=use_canonical,
            canonical_origin="state",  # the gripper: a perturbed cloud does not move the origin
            position_scale=0.1,
        ).double()
        vals.append(sensitivity(enc, points, perturbed, state))
    return sum(vals) / len(vals)


@pytest.mark.parametrize("kind", ["noise", "drop"])
@pytest.mark.parametrize("use_canonical,frame", [(True, 0), (False, 0), (False, 1)])
def test_temporal_branch_reduces_sensitivity_to_one_bad_frame(kind, use_canonical, frame):
    gen = torch.Generator().manual_seed(0)
    points = tabletop_window(batch=8, frames=2, points=128, generator=gen)
    state = 0.1 * torch.randn(8, 2, 8, generator=gen, dtype=torch.float64)
    perturbed = perturb_frame(points, frame=frame, kind=kind, generator=gen)
    on = _mean_sensitivity(points, perturbed, state, use_temporal=True, use_canonical=use_canonical)
    off = _mean_sensitivity(points, perturbed, state, use_temporal=False, use_canonical=use_canonical)
    assert on > 0 and off > 0
    assert on <= MARGIN * off, f"temporal {on:.4f} vs per-frame {off:.4f} (ratio {on / off:.3f} > {MARGIN})"


def test_perturb_frame_touches_only_that_frame():
    gen = torch.Generator().manual_seed(1)
    x = tabletop_window(batch=2, frames=3, points=50, generator=gen)
    for kind in ("noise", "drop"):
        y = perturb_frame(x, frame=1, kind=kind, generator=gen)
        torch.testing.assert_close(y[:, [0, 2]], x[:, [0, 2]])
        assert not torch.equal(y[:, 1], x[:, 1])
    y = perturb_frame(x, frame=1, kind="drop", generator=gen)
    for b in range(2):  # every point of a dropped frame is one of the original points
        assert torch.cdist(y[b, 1], x[b, 1]).min(dim=1).values.max() < 1e-7
        assert len(torch.unique(y[b, 1], dim=0)) == 35
    with pytest.raises(ValueError, match="kind"):
        perturb_frame(x, frame=0, kind="blur", generator=gen)
