"""User errors: what the command line prints as one line with exit code 2.

Every user-facing error class of the project subclasses ``UserError`` (``ConfigError``,
``ArchiveError``, ``StoreError``, ``PluginError``...), most also ``ValueError`` for callers
that catch that; the command line catches this one type.
"""


class UserError(Exception):
    """A problem with what the user gave us (a file, a field, an argument)."""
