"""Scenario fixtures for tests: the built-in scenarios as mappings, and the TOML writer."""

from __future__ import annotations

import tomllib

from autonomy.scenario import BUILTIN_SCENARIOS_DIR as SCENARIOS
from sitl.scenario_gen import toml_dumps as dumps

__all__ = ["SCENARIOS", "dumps", "scenario_dict"]


def scenario_dict(name: str = "dtu-paper") -> dict:
    return tomllib.loads((SCENARIOS / f"{name}.toml").read_text())
