"""The one finite-value check and its message: key, NaN and inf counts, shape (and an optional context)."""

import numpy as np
import pytest
import torch

from lerobot_curveflow.validation import NonFiniteError, check_finite


def test_message_names_key_counts_and_shape():
    x = torch.zeros(2, 3, 4)
    x[0, 1, 2] = float("nan")
    x[1, 0, 0] = float("inf")
    x[1, 2, 3] = float("-inf")
    with pytest.raises(NonFiniteError) as err:
        check_finite(x, "observation.points")
    assert str(err.value) == "'observation.points' contains 1 NaN and 2 inf values (shape (2, 3, 4))"
    assert isinstance(err.value, ValueError)  # callers that catch ValueError keep working


def test_context_is_appended_and_numpy_is_accepted():
    with pytest.raises(
        NonFiniteError, match=r"^'depth' contains 2 NaN and 0 inf values \(shape \(3,\)\); episode 4$"
    ):
        check_finite(np.array([np.nan, 1.0, np.nan]), "depth", context="episode 4")


@pytest.mark.parametrize(
    "x",
    [torch.randn(5, 3), torch.arange(6), torch.ones(2, dtype=torch.bool), np.zeros((2, 2)), torch.zeros(0)],
)
def test_finite_and_integer_inputs_pass(x):
    check_finite(x, "key")


def test_check_all_finite_names_the_first_bad_key_and_passes_finite_batches():
    from lerobot_curveflow.validation import check_all_finite

    good = {"a": torch.zeros(2, 3), "b": torch.ones(4), "i": torch.arange(3)}
    check_all_finite(good)
    bad = {**good, "b": torch.tensor([1.0, float("inf"), float("nan"), 0.0])}
    with pytest.raises(NonFiniteError, match=r"^'b' contains 1 NaN and 1 inf values \(shape \(4,\)\)$"):
        check_all_finite(bad)
