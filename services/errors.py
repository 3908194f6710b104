"""The errors a user can fix: `skelcomp` prints them as one line and exits 2, never a traceback."""

from __future__ import annotations


class UserError(Exception):
    """A problem the user can fix (bad path, bad argument); printed as one line, no traceback."""


class ServiceError(ValueError):
    """A service cannot start (bad flag value, router port taken, capture unreadable): one line, exit 2."""


class AssetError(Exception):
    """A data asset is missing and cannot be fetched."""
