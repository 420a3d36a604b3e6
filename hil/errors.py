"""Exceptions that reach the user. Each CLI prints ``error: <message>`` for a
:class:`UserError` and exits 2, without a traceback."""


class UserError(Exception):
    """A mistake in what the user asked for: a bad option, file or value."""
