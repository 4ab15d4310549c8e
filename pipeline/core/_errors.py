"""User errors: what the command line prints as one line with exit code 2."""


class UserError(Exception):
    """A problem with what the user gave us (a file, a field, an argument)."""
