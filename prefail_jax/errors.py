"""Errors every layer may raise or catch (utilities: imports nothing of the project)."""


class DatasetError(ValueError):
    """A dataset directory is missing, truncated, corrupted or does not match its manifest, or lacks
    what a stage needs from it; the message names the directory and what to do."""
