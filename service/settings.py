"""Service settings: environment variables `LIDARPLACE_*` or a `.env` file, with safe defaults."""

from __future__ import annotations

import os
from functools import cached_property
from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LIDARPLACE_", env_file=".env", extra="ignore")

    data: Path = Field(Path("var"), description="Data directory: databases, jobs, API keys, demo sequences.")
    max_body_bytes: int = Field(64 * 1024 * 1024, gt=0, description="Largest request body; larger is a 413.")
    max_points: int = Field(2_000_000, gt=0, description="Most points a scan may hold; more is a 413.")
    read_auth: bool = Field(False, description="Require an API key for reads too (writes always need one).")
    api_key_hashes: list[str] = Field([], description="sha256 hex digests of accepted keys, beside api_keys.json.")
    cors_origins: list[str] = Field([], description="Origins allowed by CORS; empty turns CORS off.")
    job_roots: list[Path] = Field([], description="Folders job sequence paths must lie in (default: DATA/sequences).")
    job_workers: int = Field(1, ge=1, description="Jobs that run at the same time, each in its own process.")
    ray_address: str | None = Field(None, description="Ray cluster whose workers encode the scans of build and "
                                    "evaluate jobs: 'auto' or HOST:PORT of a running head, 'local' for one "
                                    "started by each job; none: a job encodes in its own process "
                                    "(docs/scale.md).")
    milvus_uri: str | None = Field(None, description="Milvus server (http://HOST:19530) or milvus-lite file "
                                   "where databases created with index 'milvus' keep their vectors; none: such "
                                   "databases are refused (docs/scale.md).")
    ray_workers: int | None = Field(None, ge=1, description="Encoders a job starts on the Ray cluster, one CPU "
                                    "each (default: the cluster's CPUs).")
    demo: bool = Field(True, description="On first start (no DATA/databases yet), build the `demo` database.")
    search_threads: int = Field(1, ge=1, description="FAISS OpenMP threads; requests run in parallel threads "
                                                   "already, so more OpenMP threads per search only compete "
                                                   "for the same cores (benchmarks/service.py).")
    encode_threads: int = Field(os.cpu_count() or 1, ge=1, description="torch threads of the one thread per "
                                "encoder that encodes every query's scan (one while a job encodes on this "
                                "machine); every other thread runs torch on one, so that OpenMP teams hold no "
                                "more threads than the CPUs.")
    encode_max_batch: int = Field(8, ge=1, description="Most query scans encoded in one forward pass; past 8, "
                                  "bspr gains nothing a scan (docs/encoders.md, \"Speed\"; benchmarks/encode_speed.py "
                                  "--batch).")
    encode_max_queued: int = Field(64, ge=1, description="Query scans that may wait for an encoder; past them a "
                                   "query is answered 503 with Retry-After.")
    encode_wait_ms: float = Field(0.0, ge=0, le=100, description="How long a batch waits for more scans once "
                                  "the first arrived; 0: it takes what queued while the last batch ran.")
    default_top_n: int = Field(5, ge=1)
    max_top_n: int = Field(100, ge=1)

    @field_validator("api_key_hashes")
    @classmethod
    def _hex_digests(cls, hashes: list[str]) -> list[str]:
        for digest in hashes:
            if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
                raise ValueError(f"api_key_hashes: {digest!r} is not a lowercase sha256 hex digest")
        return hashes

    @cached_property
    def databases_dir(self) -> Path:
        return self.data / "databases"

    @cached_property
    def jobs_dir(self) -> Path:
        return self.data / "jobs"

    @cached_property
    def sequences_dir(self) -> Path:
        return self.data / "sequences"

    @cached_property
    def roots(self) -> list[Path]:
        """The resolved folders that job sequence paths are confined to."""
        return [root.resolve() for root in (self.job_roots or [self.sequences_dir])]
