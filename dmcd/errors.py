"""The one error hierarchy of dmcd: every error carries a message a user can act on."""


class DmcdError(Exception):
    """Base of every error dmcd raises on purpose."""


class ConfigError(DmcdError, ValueError):
    """A configuration value or a command-line argument is invalid (names the field)."""


class PlanningError(DmcdError, ValueError):
    """A trajectory cannot be planned from the given input (names the field)."""
