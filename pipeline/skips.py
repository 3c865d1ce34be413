"""Skipped inputs: how a stage reports them, and how many it may skip.

A stage that leaves bad inputs out (a corrupt log, a scene it cannot read) records each
one as `{"item": NAME, "reason": ONE LINE}` and returns the list under the metrics key
`skipped` (`METRICS_KEY`).  `brainwam run` prints every record with its stage, live and
when the stage is cached (from the artifact's manifest), and `--json` carries them as a
`skipped` list per stage.

The budget is the stage param `max_skipped`, a string:

- `"any"` (the default): any number short of all;
- `"N"`: at most N items, e.g. `"0"` or `"2"`;
- `"P%"`: at most P percent of the stage's inputs, rounded down, e.g. `"25%"`.

Whatever the budget, a stage whose every input was skipped fails: an empty artifact is
never committed.  Nothing here knows what the items are.

Parts of inputs a stage kept but could not use whole (a log's missing camera images, the
frames its source lacks) are not skips: they are counted in `left_out` records
(`LEFT_OUT_KEY`, `left_out()`), `{what, count, detail, first, more}`, which `brainwam run`
prints with the count and the first few, live and when the stage is cached, as it
prints skips.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass

from base.errors import UserError

METRICS_KEY = "skipped"
LEFT_OUT_KEY = "left_out"
ANY = "any"
FIRST = 5  # examples a left_out record keeps

_COUNT = re.compile(r"\d+")
_PERCENT = re.compile(r"(\d+(?:\.\d+)?)%")


def record(item: str, reason: str | BaseException) -> dict:
    """One skip record; the reason is cut to its first line."""
    text = str(reason).strip()
    line = text.splitlines()[0].strip() if text else ""
    if not line:
        line = type(reason).__name__ if isinstance(reason, BaseException) else "no reason given"
    return {"item": str(item), "reason": line}


@dataclass(frozen=True)
class Budget:
    """A parsed `max_skipped`: `count` items, or `percent` of the inputs, or any short of all."""

    text: str
    count: int | None = None
    percent: float | None = None

    def limit(self, total: int) -> int:
        """The most items that may be skipped out of `total`."""
        if self.count is not None:
            return self.count
        if self.percent is not None:
            # A tiny epsilon so "10%" of 30 is 3, not 2 from 2.9999999.
            return math.floor(total * self.percent / 100.0 + 1e-9)
        return max(total - 1, 0)


def parse_budget(text: str, where: str) -> Budget:
    """`max_skipped` -> Budget; a UserError naming `where` for anything else."""
    value = str(text).strip()
    if value.lower() == ANY or value == "":
        return Budget(ANY)
    if _COUNT.fullmatch(value):
        return Budget(value, count=int(value))
    match = _PERCENT.fullmatch(value)
    if match and float(match.group(1)) <= 100.0:
        return Budget(value, percent=float(match.group(1)))
    raise UserError(
        f"{where}: {text!r} is not a skip budget: give a count ('0', '2'), a percentage of the inputs ('25%') or 'any'"
    )


def check(records: list[dict], total: int, budget: Budget, *, what: str, where: str) -> None:
    """Fail (UserError, exit 2) when every one of `total` inputs was skipped, or more
    than the budget allows.  `what` names the inputs ("logs"), `where` the stage."""
    n = len(records)
    if n == 0:
        return
    first = f"first: {lines(records[:1])[0]}"
    if n >= total:
        raise UserError(f"{where}: all {total} {what} were skipped, nothing to commit ({first})")
    limit = budget.limit(total)
    if n > limit:
        raise UserError(
            f"{where}: {n} of {total} {what} skipped, over max_skipped = {budget.text!r} (at most {limit}) ({first})"
        )


def from_metrics(metrics: dict | None) -> list[dict] | None:
    """The skip records a stage's metrics carry; None when the stage reports none at all
    (it is not a stage that skips), [] when it skipped nothing."""
    if not isinstance(metrics, dict) or METRICS_KEY not in metrics:
        return None
    value = metrics[METRICS_KEY]
    if not isinstance(value, list):
        return None
    out = []
    for rec in value:
        if isinstance(rec, dict) and "item" in rec:
            out.append(record(rec["item"], rec.get("reason", "")))
    return out


def lines(records: Iterable[dict]) -> list[str]:
    """`item: reason` per record, without repeating the item when the reason starts with it."""
    out = []
    for rec in records:
        item, reason = rec["item"], rec["reason"]
        out.append(reason if reason.startswith(f"{item}:") else f"{item}: {reason}")
    return out


def _one_line(text: object) -> str:
    lines_ = str(text).strip().splitlines()
    return lines_[0].strip() if lines_ else ""


def left_out(what: str, count: int, first: Iterable[str], *, examples: int | None = None, detail: str = "") -> dict:
    """A record of `count` `what` ("camera images") a stage left out of inputs it kept:
    `detail` one phrase (counts by reason), `first` the first few one-line examples (at
    most FIRST kept) out of `examples` in all (default `count`)."""
    first = [line for line in map(_one_line, first) if line][:FIRST]
    total = count if examples is None else examples
    return {
        "what": what,
        "count": int(count),
        "detail": detail,
        "first": first,
        "more": max(int(total) - len(first), 0),
    }


def left_out_of(metrics: dict | None) -> list[dict] | None:
    """The left_out records a stage's metrics carry; None when it reports none."""
    value = metrics.get(LEFT_OUT_KEY) if isinstance(metrics, dict) else None
    if not isinstance(value, list):
        return None
    out = []
    for rec in value:
        if isinstance(rec, dict) and "what" in rec and "count" in rec:
            first = [line for line in map(_one_line, rec.get("first") or []) if line]
            out.append(
                {
                    "what": str(rec["what"]),
                    "count": int(rec["count"]),
                    "detail": _one_line(rec.get("detail", "")),
                    "first": first,
                    "more": int(rec.get("more", 0)),
                }
            )
    return out


def left_out_lines(rec: dict) -> list[str]:
    """The heading (`3 camera images left out (missing blob 3); first 2:`), then one line
    per example and `... and N more` when some were not listed."""
    detail = f" ({rec['detail']})" if rec.get("detail") else ""
    first = rec.get("first") or []
    head = f"{rec['count']} {rec['what']} left out{detail}" + (f"; first {len(first)}:" if first else "")
    more = [f"... and {rec['more']} more"] if first and rec.get("more") else []
    return [head, *first, *more]
