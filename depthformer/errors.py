"""Errors the library raises for bad user input; the CLI prints them as one line."""

from __future__ import annotations


class DepthFormerError(Exception):
    """Base class of the library's own errors."""


class InputError(DepthFormerError, ValueError):
    """A file, folder, argument or checkpoint given by the user is missing or invalid.

    The message names the path or key at fault.
    """
