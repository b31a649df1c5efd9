"""core/task_description.py: the task description a simulator publishes, as a dataclass."""

import json

import pytest

from cst_ros.core.experiment import Setup
from cst_ros.core.task_description import UNSET, TaskDescription

SETUP = Setup.load("mass_spring")


def sent(**changes):
    d = SETUP.target.describe()
    d.update(role="target", subspace=["x1", "v1"], features="quadratic", seed=0)
    d.update(changes)
    return json.loads(json.dumps(d))  # as a node decodes it


def test_it_reads_as_the_json_object_it_came_from():
    d = sent()
    desc = TaskDescription.from_dict(d, "target")
    assert dict(desc) == d and desc == d
    assert desc.state_names == ["x1", "v1", "x2", "v2"] and desc.dt == d["dt"]
    assert desc.extra["reward"] == d["reward"]  # keys the class does not name, as sent
    assert desc.start_states is UNSET and "start_states" not in desc
    assert desc.get("start_states", "box") == "box"


def test_construction_validates():
    d = sent()
    fields = {k: d[k] for k in ("role", "kind", "state_names", "angle_names", "actions", "dt")}
    fields.update(state_low=d["state_low"], state_high=d["state_high"], features="quadratic")
    assert TaskDescription(subspace=["x1"], **fields)["subspace"] == ["x1"]
    with pytest.raises(ValueError, match="'subspace' must be distinct names of state_names"):
        TaskDescription(subspace=["theta"], **fields)
    with pytest.raises(ValueError, match="'substeps' must be an integer in"):
        TaskDescription(subspace=["x1"], substeps=None, **fields)  # a null is a bad value


@pytest.mark.parametrize(
    "changes, reason",
    [
        ({"role": "source"}, "'role' is 'source' on the target topic"),
        ({"substeps": None}, "'substeps' must be an integer"),
        ({"terminal": None}, "'terminal' must be true or false"),
        ({"seed": -1}, "'seed' must be a non-negative integer"),
        ({"kind": "os:system", "allow_modules": ["os:system"]}, "names a module to import"),
    ],
)
def test_from_dict_names_the_field(changes, reason):
    with pytest.raises(ValueError, match=reason):
        TaskDescription.from_dict(sent(**changes), "target")


def test_missing_keys_and_non_objects():
    d = sent()
    del d["dt"], d["features"]
    with pytest.raises(ValueError, match=r"missing keys \['dt', 'features'\]"):
        TaskDescription.from_dict(d)
    with pytest.raises(ValueError, match="expected a JSON object, got list"):
        TaskDescription.from_dict([])
