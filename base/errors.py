"""Error types the CLI maps to exit codes.

`UserError` is anything a user can cause and fix (a spec, a flag, a corrupt artifact,
bad data): exit 2 with one line.  `RunError` is a failure at run time: exit 1.
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input. The message is one line naming what and where."""

    exit_code = 2


class FieldError(UserError):
    """A value a config field cannot take: `key`, its dotted path below the config named
    `root`, and the `problem`.  The message is `root.key: problem`; a caller that knows the
    field by another name (a stage param) reads `key` and `problem`."""

    def __init__(self, root: str, key: str, problem: str) -> None:
        super().__init__(f"{root}.{key}: {problem}")
        self.root, self.key, self.problem = root, key, problem


class SpecError(UserError):
    """A pipeline spec that cannot be run as written."""


class CorruptArtifactError(UserError):
    """An artifact whose files no longer match its manifest."""


class RunError(Exception):
    """A stage or command failed while running."""

    exit_code = 1


class DiskFullError(RunError):
    """A write that found its filesystem full (ENOSPC) or its quota spent (EDQUOT).  The
    message is one line naming the path written and the free space where it lives."""
