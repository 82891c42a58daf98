import dataclasses
import os

# An unexpected exception in `ehra.cli.main` (a bug) propagates with its traceback in the
# tests, here and in the `ehra` subprocesses they start, instead of the one-paragraph
# report and exit code 70 a user gets (tests/test_errors.py checks that report).
os.environ.setdefault("EHRA_DEBUG", "1")

import pytest

import ehra

# The tests compile ehra's loops as the `ehra` command does (docs/performance.md): before
# any JAX computation of the session.
ehra.configure_xla_cpu()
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


@pytest.fixture(scope="module", autouse=True)
def _controller_registry_per_module():
    """A controller a test module registers (docs examples, custom-controller tests) is
    gone after the module: the generated CLI docs and registry listings of later modules
    see the built-in controllers only."""
    from ehra.controllers import base

    base.list_controllers()  # the built-ins register when their modules are first imported
    saved = dict(base._REGISTRY)
    yield
    base._REGISTRY.clear()
    base._REGISTRY.update(saved)
