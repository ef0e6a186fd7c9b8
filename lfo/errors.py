"""The one base class for bad input (a missing or malformed file, an impossible setting).

The command-line entry points print these as a plain message, without a traceback: the message
itself names the file, the key and what was expected."""


class LfoInputError(ValueError):
    """Bad input that the user can fix; the message says how."""
