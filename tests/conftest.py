import dataclasses

import pytest

import ehra
from ehra.params import Effects


@pytest.fixture(scope="session")
def rig():
    return ehra.get_preset("ehra-rig-v1")


@pytest.fixture(scope="session")
def ideal_rig():
    """ehra-rig-v1 with ideal sensors (no quantisation, no noise) and all effects on."""
    r = ehra.get_preset("ehra-rig-v1")
    return dataclasses.replace(r, sensors=dataclasses.replace(r.sensors, quantise=False, noise=False))


@pytest.fixture(scope="session")
def design_rig():
    return ehra.get_preset("ehra-rig-v1-design")


def replace(obj, **kw):
    return dataclasses.replace(obj, **kw)


def no_effects(rig):
    return dataclasses.replace(rig, effects=Effects.none())
