"""Fixtures shared by the test modules: the two robots, loaded once per module."""

import pytest

from mpskills.robots import Robot


@pytest.fixture(scope="module")
def arm7():
    return Robot.load("arm7")


@pytest.fixture(scope="module")
def planar3():
    return Robot.load("planar3")
