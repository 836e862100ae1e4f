"""benchmarks/ball_in_cup_demo_distance.py: the demonstration's distance from a catch, against its linearity."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import ball_in_cup_demo_distance as distance  # noqa: E402
from mpskills.sim import load_ball_in_cup_demo  # noqa: E402


def test_distances_are_linear_in_the_drift_and_meet_at_the_shipped_demonstration(tmp_path):
    shipped = load_ball_in_cup_demo()["q"]
    rows = distance.distances([0.0, 0.035, 0.07, distance.SHIPPED_DRIFT], starts=4, sigma_q=0.04, shipped=shipped)
    assert [row["drift_m"] for row in rows] == [0.0, 0.035, 0.07, 0.14]
    total = rows[-1]["distance_std"]
    assert rows[0]["distance_std"] == 0.0 and rows[-1]["distance_to_shipped_std"] == 0.0
    assert 1.0 < total < 1e3
    for row in rows[1:]:
        # the imitation is linear in the demonstration and the drift linear in delta: the weights move on a line
        assert row["distance_std"] / row["drift_m"] == pytest.approx(total / 0.14, rel=1e-9)
        assert row["distance_std"] + row["distance_to_shipped_std"] == pytest.approx(total, rel=1e-9)
    # the catching swing catches on all the generator's check starts, its drifted copy (the shipped one) on few
    assert rows[0]["imitation_success"] == 1.0 and 0.0 <= rows[-1]["imitation_success"] < 1.0


def test_a_demonstration_the_generator_does_not_rebuild_is_refused():
    shipped = load_ball_in_cup_demo()["q"]
    with pytest.raises(ValueError, match="differs from the shipped demonstration"):
        distance.distances([0.0, 0.14], starts=2, sigma_q=0.04, shipped=shipped + 1e-3)
    with pytest.raises(ValueError, match="differs from the shipped demonstration"):
        distance.distances([0.0, 0.13], starts=2, sigma_q=0.04, shipped=shipped)


def test_cli_refuses_bad_arguments():
    for argv in (["--step", "0"], ["--starts", "0"], ["--sigma-q", "-1"], ["--step", "0.5"]):
        with pytest.raises(SystemExit):
            distance.main(argv)
