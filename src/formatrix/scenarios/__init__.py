"""Scenarios as data: the built-in catalogue (``*.toml`` in this folder) and the loader."""

from .loader import SCHEMA, Scenario, list_scenarios, load_scenario, scenario_from_dict

__all__ = ["Scenario", "load_scenario", "list_scenarios", "scenario_from_dict", "SCHEMA"]
