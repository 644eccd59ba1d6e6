"""The one error type users see: a bad value, with what is allowed."""


class QbinsError(ValueError):
    """Bad input: the message names the bad value and what is allowed (CLI exit code 2)."""
