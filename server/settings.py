"""Server settings, read from the environment with the prefix ``LEGIBILITY_``."""

from __future__ import annotations

import ipaddress
from functools import lru_cache

from limits import parse
from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from server import DEFAULT_DATABASE_URL
from server.limits import DEFAULT_JOIN_HOLD_SECONDS


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LEGIBILITY_", extra="ignore")

    database_url: str = Field(default=DEFAULT_DATABASE_URL, repr=False)  # it may carry a password
    """Any SQLAlchemy URL; SQLite (the default) or PostgreSQL (postgresql+psycopg://...)."""
    admin_token: str = Field(default="", repr=False)
    """Bearer token of the experimenter; admin routes refuse every request while it is empty."""
    worker_interval: float = 0.5
    """Seconds between background passes (simulated runs, snippet deadlines)."""
    background_worker: bool = True
    """Run simulated conditions and deadlines in the background of this process."""
    public_url: str = "http://127.0.0.1:8000"
    """Base URL printed in participant links."""
    lock_timeout_ms: int = 15_000
    """PostgreSQL: a request waiting longer for a lock gives up with 503 busy (never hangs)."""
    trusted_proxies: str = ""
    """Comma-separated IPs or CIDRs of the reverse proxies whose X-Forwarded-For and
    X-Forwarded-Proto are believed (e.g. ``127.0.0.1`` for a Caddy on the same machine).
    Empty: nobody's, and the client's address is the connection's."""
    # Rate limits (server.participants.rates), as ``limits`` reads them: "10/minute", "600 per minute".
    # Per worker process with the default memory:// storage (N workers: up to N x each).
    join_rate_per_address: str = "10/minute"
    """Joins from one client address (each real participant has their own)."""
    join_rate_per_study: str = "600/minute"
    """Joins of one study, from every address (a platform's launch sends a few hundred a minute)."""
    refusal_rate_per_address: str = "10/minute"
    """Consent refusals from one client address."""
    refusal_rate_per_study: str = "300/minute"
    """Consent refusals of one study."""
    rate_limit_storage: str = "memory://"
    """Where the counts are kept (a ``limits`` storage URI; ``redis://host`` shares them between workers)."""
    join_hold_seconds: float = Field(DEFAULT_JOIN_HOLD_SECONDS, gt=0)
    """A join that has answered nothing holds its quota slot this long at most (never longer
    than a task's lease); one that answered keeps it."""

    @field_validator("join_rate_per_address", "join_rate_per_study", "refusal_rate_per_address",
                     "refusal_rate_per_study")  # fmt: skip
    @classmethod
    def _rate(cls, value: str) -> str:
        try:
            parse(value)
        except ValueError:
            raise ValueError(f"expected a rate such as '10/minute', got {value!r}") from None
        return value

    @field_validator("trusted_proxies")
    @classmethod
    def _ips_or_networks(cls, value: str) -> str:
        return ",".join(trusted_proxies(value))

    def to_environment(self) -> dict[str, str]:
        """These settings as the ``LEGIBILITY_`` variables that read back into them: how
        ``legibility serve`` hands its flags to the app uvicorn builds in each worker process."""
        prefix = self.model_config.get("env_prefix", "")
        return {f"{prefix}{name}".upper(): str(value) for name, value in self.model_dump().items()}


def trusted_proxies(value: str) -> list[str]:
    """The IPs and networks of a comma-separated list, each written as Python's ``ipaddress``
    writes it: uvicorn would take a malformed one (``10.0.0.1/8``) for a host name, silently."""
    items = []
    for item in (part.strip() for part in value.split(",")):
        if not item:
            continue
        try:
            items.append(str(ipaddress.ip_network(item, strict=False) if "/" in item else ipaddress.ip_address(item)))
        except ValueError:
            raise ValueError(f"{item!r} is not an IP address or a CIDR network") from None
    return items


@lru_cache
def get_settings() -> Settings:
    """The settings of this process, read once from the environment (``LEGIBILITY_*``)."""
    return Settings()
