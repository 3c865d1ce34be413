"""What a domain plugs into the pipeline: stage programs, the packages of their code
version, built-in specs, CLI commands.

pipeline/ names none of its own.  A distribution declares them as package entry points
(this project's are in pyproject.toml):

    [project.entry-points."brainwam.programs"]   NAME = "module"          PROGRAM + main()
    [project.entry-points."brainwam.packages"]   NAME = "package"         code versions follow it
    [project.entry-points."brainwam.specs"]      NAME = "package"         holds SPEC.toml files
    [project.entry-points."brainwam.commands"]   NAME = "module:OBJECT"   a `Command`

A site adds programs without installing anything through $BRAINWAM_PROGRAMS
("name=module,..."; see pipeline.program.registered_programs).
"""

from __future__ import annotations

import argparse
import functools
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points

PROGRAMS = "brainwam.programs"
PACKAGES = "brainwam.packages"
SPECS = "brainwam.specs"
COMMANDS = "brainwam.commands"


@dataclass(frozen=True)
class Command:
    """A subcommand of `brainwam`: its one-line help, its flags, and what it does (an exit code)."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser, argparse.ArgumentParser], None]  # (parser, common flags)
    run: Callable[[argparse.Namespace], int]


@functools.cache
def declared(group: str) -> dict[str, str]:
    """NAME -> target of every entry point in `group`, imported lazily by the caller."""
    return {ep.name: ep.value for ep in entry_points(group=group)}


def commands() -> dict[str, Command]:
    out = {}
    for ep in entry_points(group=COMMANDS):
        command = ep.load()
        if not isinstance(command, Command):
            raise TypeError(f"entry point {COMMANDS}:{ep.name} = {ep.value} is not a pipeline.site.Command")
        out[ep.name] = command
    return out
