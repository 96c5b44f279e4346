"""Scenarios: the TOML schema (``schema``), the SI settings it loads (``settings``) and the
embedded default (``default.toml``)."""

from .schema import (
           SCHEMA_VERSION,
           Scenario,
           Setup,
           default_scenario_text,
           initial_configuration,
           load_scenario,
)
from .settings import ScenarioSettings

__all__ = ["SCHEMA_VERSION", "Scenario", "ScenarioSettings", "Setup", "default_scenario_text",
           "initial_configuration", "load_scenario"]
