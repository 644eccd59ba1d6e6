"""The one error type users see: a bad value, with what is allowed."""


class QbinsError(ValueError):
    """Bad input: the message names the bad value and what is allowed (CLI exit code 2)."""


class QbinsWarning(UserWarning):
    """Something qbins accepts but a user should know (e.g. a setting this agent ignores); the CLI
    prints it as one line, ``qbins: warning: ...``."""
