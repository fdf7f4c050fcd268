"""Regression of the per-tick path: ``Autopilot.update`` over recorded ticks gives the
outputs main's code gave (commit fd50fda, before the per-tick path was made cheaper).

The inputs and the reference outputs are in ``tests/data/autopilot_ticks.npz``
(written by ``tests/autopilot_ticks.py``): a trajectory with a 90 degree turn
while a neighbour crosses (safety filter active), the robust controller on a
saturating step, and a stack whose centre of mass is off its origin, all with
the paper's sensor noise through the estimator. The faster code computes the
same float operations in places in another order (plain floats instead of
numpy's BLAS products), so values may differ in the last bits: 1e-12 relative
and absolute, a thousand times below anything physical, and far below what
one different branch of the safety filter or allocator would change. The
discrete outputs (goal state, sequence, safety active) must match exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
from autopilot_ticks import OUTPUT_FIELDS, SCENARIOS, inputs_of, load, outputs_array, replay

from cobot.scenario import ModuleBox

# one worker runs this module: its module-scoped fixture is built once (pytest-xdist)
pytestmark = pytest.mark.xdist_group("test_autopilot_ticks")

TOL = 1e-12


@pytest.fixture(scope="module")
def data() -> dict[str, np.ndarray]:
    return load()


@pytest.mark.parametrize("scenario", SCENARIOS, ids=lambda s: s.name)
def test_update_reproduces_the_recorded_outputs(scenario, data) -> None:
    got = outputs_array(replay(scenario, inputs_of(data, scenario.name), ModuleBox()))
    for name in OUTPUT_FIELDS:
        want = data[f"{scenario.name}/out/{name}"]
        assert got[name].shape == want.shape, name
        if name == "flags":  # goal state, goal number, safety active: exactly
            np.testing.assert_array_equal(got[name][:, :3], want[:, :3], err_msg=name)
            np.testing.assert_allclose(got[name][:, 3], want[:, 3], rtol=TOL, atol=TOL)
            continue
        if name == "errors":
            # The attitude error is acos of a trace: near 0 its slope is 1/sin(angle),
            # so compare its cosine (what the trace gives) at the tolerance.
            np.testing.assert_allclose(
                np.cos(got[name][:, 1]), np.cos(want[:, 1]), rtol=TOL, atol=TOL, err_msg=name
            )
            got[name][:, 1] = want[:, 1]
        np.testing.assert_allclose(got[name], want, rtol=TOL, atol=TOL, err_msg=name)


def test_the_recording_exercises_what_it_should(data) -> None:
    """The scenarios cover a binding safety filter, saturation and a neighbour."""
    turn = data["turn/out/flags"]
    sat = data["saturate/out/flags"]
    assert turn[:, 2].sum() > 50  # the filter binds on many ticks of the crossing
    assert (sat[:, 3] >= 1.0 - 1e-9).sum() > 20  # rotors at their limit
    assert np.isfinite(data["turn/out/errors"][:, 2]).all()  # a neighbour every tick
    assert np.isfinite(data["stack/out/errors"][:, 2]).all()
