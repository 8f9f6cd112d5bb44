"""Rate limits on joins and consent refusals, per client address and per study.

A join is cheap to send and costly to receive (a participant row, a quota slot, a token), and
a refusal wrote a row each: from one address, invented platform ids filled a study and made-up
refusals filled its dashboard. Each join is counted against the limit of its client address
and of its study, and so is each refusal (against limits of their own); a request over one is
answered ``429 rate_limited`` with ``Retry-After`` and changes nothing.

The defaults (``server.settings``) are what a platform's launch never reaches: Prolific can
send hundreds of people to a study in its first minutes, each from an address of their own,
so a study takes 600 joins a minute, an address 10.

Counted by ``limits``' moving window, in the storage ``rate_limit_storage`` names: the default
``memory://`` keeps the counts in each worker process, so with ``--workers N`` an address or
a study gets up to N times each limit (uvicorn spreads connections over the workers); a
``redis://`` storage (the ``redis`` package installed) shares them. The client address is the
ASGI one (``scope["client"]``): behind a proxy, the one uvicorn's proxy headers give it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from limits import RateLimitItem, parse
from limits.storage import storage_from_string
from limits.strategies import MovingWindowRateLimiter

from server.errors import ApiError
from server.settings import Settings


@dataclass(frozen=True)
class Limit:
    item: RateLimitItem
    text: str
    """As the setting gives it (``10/minute``), for the refusal's message."""


class JoinRates:
    """The join and refusal limits of one app, and their counts."""

    def __init__(self, settings: Settings) -> None:
        self.limiter = MovingWindowRateLimiter(storage_from_string(settings.rate_limit_storage))
        self.limits: dict[tuple[bool, str], Limit] = {
            (True, "address"): _limit(settings.join_rate_per_address),
            (True, "study"): _limit(settings.join_rate_per_study),
            (False, "address"): _limit(settings.refusal_rate_per_address),
            (False, "study"): _limit(settings.refusal_rate_per_study),
        }

    def count(self, *, consent: bool, address: str | None, slug: str) -> None:
        """Count a join (``consent``) or a refusal from ``address`` to the study ``slug``;
        429 if it is one too many (the address's limit first: a refused one counts nothing
        against the study)."""
        kind = "join" if consent else "refusal"
        for scope, key in (("address", address), ("study", slug)):
            if key is None:  # no client address (an in-process call): the study's limit alone
                continue
            limit = self.limits[(consent, scope)]
            if not self.limiter.hit(limit.item, kind, scope, key):
                reset = self.limiter.get_window_stats(limit.item, kind, scope, key).reset_time
                retry = max(1, math.ceil(reset - time.time()))
                raise ApiError(
                    429, "rate_limited",
                    f"too many {kind}s per {scope} (at most {limit.text}); please retry in {retry} s",
                    headers={"Retry-After": str(retry)},
                )  # fmt: skip


def _limit(text: str) -> Limit:
    return Limit(parse(text), text)

