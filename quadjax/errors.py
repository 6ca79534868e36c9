"""The errors quadjax reports to its users; this module imports nothing of ours."""

from __future__ import annotations


class ConfigError(ValueError):
    """A config value is wrong; the message names the key and what is allowed."""
