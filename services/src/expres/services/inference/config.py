"""Settings of the inference service (`EXPRES_*` environment variables)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from expres.schemas import defaults
from expres.schemas.jobs import AdaptationMethod, CanaryRule
from expres.services.common.settings import MemoryCallerSettings

INFERENCE_PORT = defaults.INFERENCE_PORT


class InferenceSettings(MemoryCallerSettings):
    port: int = Field(INFERENCE_PORT, ge=1, le=65535, description="Port `expres serve inference` listens on.")
    traced_forward: bool = Field(
        True,
        description="Serve from TorchScript traces of the encoder and trunk: bitwise the same outputs, "
        "faster, and one GIL round trip per graph instead of one per op. false: the eager modules.",
    )
    batch_workers: int = Field(
        2,
        ge=1,
        le=64,
        description="Threads that run batches: one gathers the next batch while the others compute "
        "theirs (torch releases the GIL), so batches overlap and the event loop's work between them "
        "does not idle the model. Adapter swaps still land between batches.",
    )
    max_batch_size: int = Field(8, ge=1, le=256, description="Most requests sharing one forward pass.")
    max_batch_wait_ms: float = Field(
        5.0,
        ge=0,
        le=1000,
        description="Longest a request waits for others to join its batch (only while more are on their way).",
    )
    image_size: int = Field(
        224, ge=8, le=4096, description="Frames of another size are resized to this square."
    )
    max_image_pixels: int = Field(
        4096 * 4096, ge=64, description="Frames with more pixels are refused (decompression bombs)."
    )

    episode_cache_bytes: int = Field(
        256 * 1024 * 1024,
        ge=1024,
        description="Memory bound of the cache of running episodes' steps (each a 4 kB embedding, and "
        "with `keep_frames` all its 19.2 kB frame: about 11,000 steps in the default).",
    )
    keep_frames: Literal["all", "demonstrations", "none"] = Field(
        "all",
        description="Whose frames the memory keeps beside their embeddings (as the encoder took them, "
        "e.g. 80x80x3 = 19.2 kB each): what an adaptation that trains the encoder (`encoder_lr`) learns "
        "from. `demonstrations`: the experts' only; `none`: embeddings only, as the paper's memory.",
    )
    episode_ttl_s: float = Field(
        3600.0, gt=0, description="An episode idle for longer is forgotten (its outcome then answers 404)."
    )
    default_domain: str = Field(
        defaults.DEFAULT_SITE, min_length=1, description="Domain (site) of experiences that name none."
    )

    routing: bool = Field(
        True,
        description="Route a request that names no site by the memory: its episode's first frame's "
        "nearest experiences vote for a site, whose adapter serves. false: such requests get the default "
        "site's adapter.",
    )
    routing_k: int = Field(10, ge=1, le=1000, description="Neighbours (both buffers together) that vote.")
    routing_min_similarity: float = Field(
        0.5,
        ge=-1,
        le=1,
        description="Below this best-neighbour cosine similarity the base serves (a place the memory has "
        "never seen gets the generalist).",
    )
    routed_episodes: int = Field(
        100_000, ge=1, description="Running episodes whose route is remembered (least recently used go)."
    )
    canary: bool = Field(
        True,
        description="A new adapter that passed its gate serves a share of its site's episodes until their "
        "outcomes promote it or roll it back. false: it replaces its site's adapter at once.",
    )
    canary_share: float = Field(
        0.5, gt=0, lt=1, description="Share of the site's episodes the candidate serves."
    )
    canary_min_episodes: int = Field(20, ge=1, description="Outcomes per arm before the rule may decide.")
    canary_max_episodes: int = Field(
        60, ge=1, description="Outcomes per arm after which the canary ends undecided (see canary_at_cap)."
    )
    canary_at_cap: Literal["incumbent", "leader"] = Field(
        "incumbent",
        description="What serves after an undecided canary: the incumbent, or the arm ahead (`leader`).",
    )

    steering: Literal["off", "on", "auto"] = Field(
        "auto",
        description="Steer each chunk with the site's nearest stored successes of the same command: `on` "
        "at every site, `auto` where the base serves a site whose last `steering_window` reported outcomes "
        "succeeded less often than `steering_threshold` (a site the policy already masters, and one its "
        "own adapter serves, are left alone), `off` never. A request's `steer` overrides it.",
    )
    steering_window: int = Field(
        10, ge=1, le=10_000, description="`auto`: outcomes per site it decides by (a full window)."
    )
    steering_threshold: float = Field(
        0.8, ge=0, le=1, description="`auto`: steer a site whose window's success rate is below this."
    )
    steering_sites: list[str] = Field(
        default_factory=list, description="Sites steered under `on`/`auto`; empty: every site."
    )
    steering_k: int = Field(5, ge=1, le=100, description="Nearest successes retrieved per query.")
    steering_min_similarity: float = Field(
        0.97, ge=-1, le=1, description="A success steers only if its frame is at least this similar."
    )
    steering_weight: float = Field(
        3.0,
        ge=0,
        le=100,
        description="Weight of the neighbours' log-prior beside the policy's log-probabilities.",
    )
    steering_sigma_bins: float = Field(
        4.0, gt=0, le=256, description="Width, in action bins, of each neighbour's bump in the prior."
    )
    steering_timeout_s: float = Field(
        0.25,
        gt=0,
        le=10,
        description="Longest a query waits for the memory's neighbours; past it the chunk is not steered "
        "(and the memory is not asked again for EXPRES_MEMORY_RETRY_AFTER_S).",
    )
    steering_agreement: float | None = Field(
        None,
        gt=0,
        le=2,
        description="Drop neighbours whose normalised chunk is further than this (mean absolute "
        "difference) from the neighbours' median; unset: every neighbour above the gate votes.",
    )

    auto_adapt: bool = Field(True, description="Queue adaptations automatically (paper 4.5 trigger).")
    adapt_window: int = Field(
        10, ge=1, le=10_000, description="N_w, outcomes in the rolling window (paper: 10)."
    )
    adapt_threshold: float = Field(
        0.8,
        ge=0,
        le=1,
        description="theta_adapt: adapt when the window's success rate is below it (paper: 0.8).",
    )
    auto_adapt_method: AdaptationMethod = Field("full", description="Method of automatically queued jobs.")
    auto_adapt_overrides: dict[str, Any] = Field(
        default_factory=dict, description="Hyper-parameter overrides of automatically queued jobs (JSON)."
    )

    max_loaded_adapters: int = Field(
        8,
        ge=2,
        le=1000,
        description="Adapters kept loaded in the policy (every site's adapter and canary, while they fit); "
        "the least recently used beyond it are unloaded and reload from disk when a request needs them.",
    )
    adapter_poll_s: float = Field(
        2.0, gt=0, description="How often the registry is checked for new or re-activated adapters."
    )
    memory_retry_after_s: int = Field(5, ge=1, description="Retry-After of 503 answers while memory is down.")

    @property
    def canary_rule(self) -> CanaryRule | None:
        if not self.canary:
            return None
        return CanaryRule(
            share=self.canary_share,
            min_episodes=self.canary_min_episodes,
            max_episodes=max(self.canary_max_episodes, self.canary_min_episodes),
            at_cap=self.canary_at_cap,
        )

    @property
    def inference_dir(self) -> Path:
        return self.data_dir / "inference"
