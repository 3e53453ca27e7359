"""Scenarios as data: the built-in catalogue (``*.toml`` in this folder), the schema that reads
a document into typed configuration (``schema``), the builder that makes the model from it
(``build``) and the loader (files, ``extends``, :func:`load_scenario`)."""

from .loader import SCHEMA, Scenario, list_scenarios, load_scenario, scenario_from_dict
from .schema import ScenarioConfig, parse

__all__ = ["Scenario", "ScenarioConfig", "load_scenario", "list_scenarios", "parse", "scenario_from_dict", "SCHEMA"]
