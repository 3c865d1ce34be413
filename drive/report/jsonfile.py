"""Reading a report's JSON files: a missing or unparsable file is one line naming it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from base.errors import UserError


def read_json(file: Path, where: str, missing: str) -> Any:
    """The parsed contents of `file`.  A UserError `where: missing` when there is no such
    file, `where: not valid JSON (first line of the parser's message)` when it does not parse."""
    try:
        return json.loads(file.read_text())
    except FileNotFoundError:
        raise UserError(f"{where}: {missing}") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise UserError(f"{where}: not valid JSON ({str(e).splitlines()[0]})") from None
