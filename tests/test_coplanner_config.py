"""CoPlanner knobs and aggregators (no model needed)."""

import numpy as np
import pytest

from core.coplanner import CoPlannerConfig, aggregate, make_coplanner
from core.errors import ConfigError


@pytest.mark.parametrize(
    "knob,value,text",
    [
        ("K", 0, "K: 0 is outside its valid range 1..16"),
        ("N", 17, "N: 17 is outside its valid range 1..16"),
        ("tb", 9.0, "tb: 9.0 is outside its valid range 1..6 s"),
        ("steps", 0, "steps: 0 is outside its valid range 1..100"),
        ("strategy", "bogus", "strategy: 'bogus' is outside its valid range pivot | direct | regular"),
        ("aggregator", "max", "aggregator: 'max' is outside its valid range mean | min | cvar"),
        ("cvar_alpha", 0.0, "cvar_alpha: 0.0 is outside its valid range (0, 1]"),
        ("guidance", -0.5, "guidance: -0.5 is outside its valid range 0..10"),
        ("refine_observed_weight", 1.5, "refine_observed_weight: 1.5 is outside its valid range 0..1"),
    ],
)
def test_knobs_out_of_range_name_the_knob(knob, value, text):
    with pytest.raises(ConfigError) as err:
        CoPlannerConfig(**{knob: value})
    assert text in str(err.value)


def test_unknown_knob_is_rejected():
    with pytest.raises(ConfigError, match="unknown knob"):
        make_coplanner("coplanner", temperature=3)


def test_aggregators_order_candidates_as_defined():
    # candidate 0: steady 0.8; candidate 1: great on two futures, terrible on one
    scores = np.array([[0.8, 0.8, 0.8], [1.0, 1.0, 0.0]])
    assert np.allclose(aggregate(scores, "mean"), [0.8, 2 / 3])
    assert np.allclose(aggregate(scores, "min"), [0.8, 0.0])
    assert np.allclose(aggregate(scores, "cvar", 0.5), [0.8, 0.5])  # mean of the worst ceil(1.5) = 2
    assert np.allclose(aggregate(scores, "cvar", 1.0), aggregate(scores, "mean"))
    assert (
        np.argmax(aggregate(scores, "mean")) == 0
        and np.argmax(aggregate(np.array([[0.5, 0.5], [1.0, 0.2]]), "mean")) == 1
    )
