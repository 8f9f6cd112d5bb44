"""Server settings, read from the environment with the prefix ``LEGIBILITY_``."""

from __future__ import annotations

from functools import lru_cache

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from server import DEFAULT_DATABASE_URL


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LEGIBILITY_", extra="ignore")

    database_url: str = DEFAULT_DATABASE_URL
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


    def to_environment(self) -> dict[str, str]:
        """These settings as the ``LEGIBILITY_`` variables that read back into them: how
        ``legibility serve`` hands its flags to the app uvicorn builds in each worker process."""
        prefix = self.model_config.get("env_prefix", "")
        return {f"{prefix}{name}".upper(): str(value) for name, value in self.model_dump().items()}


@lru_cache
def get_settings() -> Settings:
    """The settings of this process, read once from the environment (``LEGIBILITY_*``)."""
    return Settings()
