"""Parameter files (nutruck/datatypes/params.py): one section per component, every entry {value, unit, note}."""
from __future__ import annotations

from dataclasses import dataclass

import pytest

from nutruck.datatypes.params import ParamsError, parse_overrides, section_params
from nutruck.planning.idm import planner_params
from nutruck.planning.pdm import load_params


@dataclass(frozen=True)
class P:
    n: int
    x: float
    q: tuple[float, ...]
    flag: bool
    limit: float | None


FILE = """
demo:
  n: {value: 3, unit: "-", note: a count}
  x: {value: 0.5, unit: m}
  q: {value: [1, 2.5], unit: "1/m^2"}
  flag: {value: false, unit: "-"}
  limit: {value: null, unit: m/s}
"""


def test_a_section_with_overrides_from_the_command_line(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(FILE)
    assert section_params(path, "demo", P) == P(3, 0.5, (1.0, 2.5), False, None)
    over = parse_overrides(["n=4", "q=1,2,3", "flag=true", "limit=9"])
    assert section_params(path, "demo", P, over) == P(4, 0.5, (1.0, 2.0, 3.0), True, 9.0)
    for wrong, message in ((["n=2.5"], "integer"), (["flag=maybe"], "true or false"), (["nope=1"], "unknown parameter")):
        with pytest.raises(ParamsError, match=message):
            section_params(path, "demo", P, parse_overrides(wrong), what="planner")
    with pytest.raises(ParamsError, match="no parameters for planner 'other'"):
        section_params(path, "other", P, what="planner")
    with pytest.raises(ParamsError, match="key=value"):
        parse_overrides(["n"])


def test_an_entry_without_its_value_and_unit_is_refused(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(FILE + "bad:\n  n: 3\n")
    with pytest.raises(ParamsError, match="bad.n must be a mapping"):
        section_params(path, "demo", P)


def test_the_shipped_planner_parameters_load():
    car, truck = planner_params("idm"), planner_params("idm-truck")
    assert (car.target_velocity, car.min_gap_to_lead_agent, car.headway_time) == (10.0, 1.0, 1.5)
    assert (truck.min_gap_to_lead_agent, truck.headway_time) == (2.0, 2.0)
    pdm = load_params()
    assert pdm.num_proposals == 15 and pdm.acceleration_exponent == 10 and pdm.simulate == "bicycle"
    assert load_params(headway_time="2.0").headway_time == 2.0
