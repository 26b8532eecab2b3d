"""Readers: every supported file format → :class:`hpp.data.scenario.Scenario`."""

from hpp.data.readers.api import SCENARIO_SUFFIXES, iter_scenario_files, iter_scenarios, read_scenarios
from hpp.data.readers.scenarionet import read_scenarionet

__all__ = ["SCENARIO_SUFFIXES", "iter_scenario_files", "iter_scenarios", "read_scenarios", "read_scenarionet"]
