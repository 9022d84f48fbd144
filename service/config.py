"""Service configuration from ``COEXIST_*`` variables, validated once at start-up."""

from __future__ import annotations

from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class ServiceSettings(BaseSettings):
    """How the online service runs. Store location: ``policy_store.config.StoreSettings``."""

    model_config = SettingsConfigDict(env_prefix="COEXIST_", extra="ignore")

    default_alias: str = Field(default="production", description="Alias served when a request names none.")
    cache_bytes: int = Field(default=512 * 1024 * 1024, ge=1024,
                             description="Byte budget of loaded policies (LRU beyond it).")
    reload_interval_s: float = Field(default=0.5, gt=0, le=60,
                                     description="How often aliases are re-read (hot reload).")
    max_others: int = Field(default=16, ge=0, le=1024, description="Most other agents in one request.")
    max_batch: int = Field(default=256, ge=1, le=65536, description="Most requests in one batch.")
    max_body_bytes: int = Field(default=4 * 1024 * 1024, ge=1024, description="Largest request body.")
    torch_threads: int = Field(default=1, ge=1, le=64,
                               description="Intra-op threads; 1 is fastest for small nets under load.")
    backend: Literal["auto", "torch", "onnxruntime"] = Field(
        default="auto", description="What runs the stacked forwards: torch, or onnxruntime (ONNX "
                                    "graphs built in memory from the stored weights; the 'compiled' "
                                    "extra); auto is onnxruntime when it is installed, else torch.")
    require_infer_token: bool | None = Field(
        default=None, description="Whether /v1/act needs a token with the infer scope; default: "
                                  "yes when binding to a non-loopback address.")
    token_cache_s: float = Field(default=1.0, ge=0, le=60,
                                 description="How long the per-step path trusts a checked token.")
    body_read_s: float = Field(default=10.0, gt=0, le=600,
                               description="Longest a request body may take to arrive (408 beyond).")
    max_connections: int = Field(default=1024, ge=1, le=1_000_000,
                                 description="Connections and requests the REST server holds at once; "
                                             "503 beyond (uvicorn's limit_concurrency).")
    keep_alive_s: float = Field(default=5.0, gt=0, le=600,
                                description="How long an idle keep-alive connection stays open.")
    store_wait_s: float = Field(default=5.0, gt=0, le=300,
                                description="Longest a step waits for the store (a lookup or a load) "
                                            "before it is a 503; the event loop never waits on it.")
    token_outage_s: float = Field(default=600.0, ge=0, le=86400,
                                  description="While the store is unreachable, how long after its last "
                                              "check a known token keeps working on the per-step path.")
    max_upload_bytes: int = Field(default=256 * 1024 * 1024, ge=1024,
                                  description="Largest policy upload.")
    batching: bool = Field(default=True,
                           description="Dynamic batching: single steps that arrive together (REST "
                                       "/v1/act, gRPC Act and ActStream) run as one stacked forward.")
    batch_max: int = Field(default=64, ge=1, le=4096,
                           description="Most single steps run together by dynamic batching.")
    batch_delay_s: float = Field(default=0.0, ge=0, le=0.1,
                                 description="How long a batch of two or more queued steps waits for "
                                             "more; a lone step never waits.")
