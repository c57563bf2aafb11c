"""Configuration: load, schema, cross-field rules; the single source of every default; imports
``maglev_rt.control`` (plant parameters) only.
"""

from maglev_rt.config.load import (
    BACKENDS,
    Config,
    ConfigError,
    ConfigProblem,
    ConfigWarning,
    config_to_dict,
    config_to_toml,
    format_effective,
    load_config,
    parse_config,
    with_overrides,
)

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
