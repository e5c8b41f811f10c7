"""`two_stage.SecondStageConfig` rejects bad second-stage settings by name (NaN included)."""

import math
import re

import pytest

from nerfrpn_jax.models.two_stage import SecondStageConfig


def test_defaults_and_the_shipped_options_are_accepted():
    c = SecondStageConfig(grid_width=16, jitter_gt=2, yaw_weight=4.0, refine_steps=4,
                          categories=("bed", "sofa"))
    assert c.num_categories == 2 and c.grid_pool_size == 8


@pytest.mark.parametrize("field, value, rule", [
    ("grid_width", -1, ">= 0"), ("grid_pool_size", 1, ">= 2"), ("grid_enlarge", 0.0, "> 0"),
    ("grid_enlarge", math.nan, "> 0"), ("jitter_gt", -2, ">= 0"), ("jitter_yaw_deg", 120.0, "in [0, 90]"),
    ("jitter_yaw_deg", math.nan, "in [0, 90]"), ("yaw_weight", -1.0, ">= 0"), ("yaw_weight", math.nan, ">= 0"),
    ("refine_steps", 0, ">= 1"), ("refine_top_k", 0, "an int >= 1 or None"),
    ("refine_top_k", 1.5, "an int >= 1 or None"),
])
def test_bad_values_are_named_with_their_rule(field, value, rule):
    with pytest.raises(ValueError, match=re.escape(f"SecondStageConfig: need {field} {rule}, found {value!r}")):
        SecondStageConfig(**{field: value})


def test_several_bad_values_are_all_named():
    with pytest.raises(ValueError, match=r"grid_width >= 0, found -1; yaw_weight >= 0, found -3.0"):
        SecondStageConfig(grid_width=-1, yaw_weight=-3.0)
