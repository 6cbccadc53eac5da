"""Reading user YAML files (cell files, pipeline configs, synthesis configs, parameters).

Always ``yaml.safe_load``: these files come from users and other machines. A missing file,
text that is not YAML (or not UTF-8) and, where a mapping is expected, any other top-level
value are one typed error each, naming the file and what it was meant to be.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError


def read_yaml(path: str | Path, what: str, missing: type[Exception] = ConfigError) -> Any:
    """The parsed content of the YAML file ``path`` (None for an empty file).

    ``what`` names the file in messages ("cell file", "synth config"); ``missing`` is the
    error type for a path that is not a file. Text that is not YAML is a ConfigError.
    """
    p = Path(path)
    if not p.is_file():
        raise missing(f"{what} {p} does not exist")
    try:
        return yaml.safe_load(p.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise ConfigError(f"{what} {p} is not valid YAML: {e}") from e


def read_yaml_mapping(path: str | Path, what: str, missing: type[Exception] = ConfigError) -> dict[str, Any]:
    """:func:`read_yaml` for files whose top level must be a mapping; an empty file is ``{}``."""
    data = read_yaml(path, what, missing)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{what} {path}: expected a mapping at top level, got {type(data).__name__}")
    return data
