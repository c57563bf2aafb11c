"""Configuration: load, schema, cross-field rules; the single source of every default; imports
``maglev_rt.control`` (plant parameters) only.
"""

from maglev_rt.config.load import (
    ConfigError,
    ConfigWarning,
    config_to_toml,
    format_effective,
    load_config,
    parse_config,
    with_overrides,
)
from maglev_rt.config.schema import BACKENDS, Config, ConfigProblem, config_to_dict

__all__ = [
    "BACKENDS",
    "Config",
    "ConfigError",
    "ConfigProblem",
    "ConfigWarning",
    "config_to_dict",
    "config_to_toml",
    "format_effective",
    "load_config",
    "parse_config",
    "with_overrides",
]
