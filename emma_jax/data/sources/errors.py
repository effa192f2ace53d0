"""What a reader does with a bad item: raise, or skip it and count why (`ErrorPolicy`, `SkipReport`)."""

from __future__ import annotations

import collections
import dataclasses
import logging
from typing import Literal

log = logging.getLogger(__name__)

Action = Literal["raise", "skip"]

MISSING_FEATURES = "missing_features"
INVALID = "invalid"


@dataclasses.dataclass(frozen=True)
class ErrorPolicy:
    """`on_missing_features`: an instance whose feature file is absent; `on_invalid`: anything else
    that breaks the schema (corrupt row or file, wrong feature width, box outside the image, empty text)."""

    on_missing_features: Action = "skip"
    on_invalid: Action = "raise"

    def action(self, reason: str) -> Action:
        return self.on_missing_features if reason == MISSING_FEATURES else self.on_invalid


STRICT = ErrorPolicy(on_missing_features="raise", on_invalid="raise")
LENIENT = ErrorPolicy(on_missing_features="skip", on_invalid="skip")


@dataclasses.dataclass
class SkipReport:
    """Counts of skipped items per reason, and the first few messages of each (for logs and tests)."""

    counts: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    messages: dict[str, list[str]] = dataclasses.field(default_factory=dict)
    max_messages: int = 20

    def skip(self, reason: str, message: str) -> None:
        self.counts[reason] += 1
        kept = self.messages.setdefault(reason, [])
        if len(kept) < self.max_messages:
            kept.append(message)
        log.warning("skipped (%s): %s", reason, message)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def handle(error: Exception, reason: str, policy: ErrorPolicy, report: SkipReport) -> None:
    """Re-raise `error` or record it as a skip, as `policy` says for `reason`."""
    if policy.action(reason) == "raise":
        raise error
    report.skip(reason, str(error))


class MissingFeaturesError(FileNotFoundError):
    """An instance's feature file is absent (counted under `MISSING_FEATURES`)."""
