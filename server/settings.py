"""Service settings: environment variables with the ATIG_ prefix (or a .env file)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="ATIG_", env_file=".env", extra="ignore")

    #: any SQLAlchemy URL; default a SQLite file under ``data_dir``
    database_url: str | None = None
    data_dir: Path = Path("atig-data")
    #: taken as the admin token when set; otherwise one is generated at first start and stored
    admin_token: str | None = None
    lease_ttl_seconds: float = Field(300.0, gt=0)
    max_long_poll_seconds: float = Field(60.0, ge=0)
    max_body_bytes: int = Field(1 << 20, gt=0)
    cors_origins: list[str] = Field(default_factory=list)
    #: run the background job runner in this process
    run_jobs: bool = True
    torch_threads: int = Field(1, ge=1)

    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        self.data_dir.mkdir(parents=True, exist_ok=True)
        return f"sqlite:///{(self.data_dir / 'atig.db').resolve()}"


@lru_cache
def get_settings() -> Settings:
    return Settings()
