"""The driver seam: entry-point lookup and the Protocol."""

import pytest

from piezo_hil.edges.driver import Driver
from piezo_hil.edges.driver import available_drivers
from piezo_hil.edges.driver import load_driver
from piezo_hil.errors import ConfigError


def test_the_three_drivers_are_registered():
    assert {"sim", "dspace", "remote"} <= set(available_drivers())


def test_unknown_driver_names_the_registered_ones():
    with pytest.raises(ConfigError, match=r"driver.name: unknown driver 'nidaq'; registered drivers are \[.*'sim'"):
        load_driver("nidaq")


@pytest.mark.parametrize("name, options", [("sim", {}), ("dspace", {"board": "sim"})])
def test_loaded_drivers_implement_the_protocol(name, options):
    drv = load_driver(name, options)
    assert isinstance(drv, Driver) and drv.name == name


def test_driver_options_are_validated_by_the_driver():
    with pytest.raises(ConfigError, match="seed"):
        load_driver("sim", {"seed": -3})
