"""The embedded default policy: a checkpoint plus instruction encoder and LoRA adapters, behind `Policy`.

Forward passes share a readers-writer lock and adapter changes take it alone, so several threads can run
forward passes at once, an adapter swap waits for the ones in flight, and none sees a half-applied
adapter. Tensors are created on the policy's device; inputs and
outputs are numpy.

An adapter that adapts the encoder too (`encoder.safetensors` in its directory) brings its own encoder:
`embed` stays the base encoder's (the memory's space), `embed_for(adapter, ...)` and `infer` with that
adapter active embed with the adapter's, and `act_with_adapter` takes `embed_for`'s embeddings for it.
`act_from_embedding` acts with whichever adapter is active on embeddings its caller made with `embed`,
so it refuses such an adapter rather than run its trunk on the base encoder's features.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from expres.schemas.jobs import ADAPTER_ENCODER_FILE
from expres.services.common.rwlock import ReadWriteLock
from expres.services.policy.checkpoint import Checkpoint, load_checkpoint
from expres.services.policy.encoder import FusedVisionEncoder, resize_images, to_unit_float
from expres.services.policy.language import InstructionEncoder, shared_instruction_encoder
from expres.services.policy.lora import AdapterError, AdapterSet
from expres.services.policy.steering import SteeringPrior
from expres.services.policy.traced import TracedForward
from expres.services.policy.trunk import ActionTrunk

MAX_BATCH = 1024  # a guard against accidental giant batches, far above what serving uses


class EmbeddedPolicy:
    def __init__(
        self,
        checkpoint: Checkpoint,
        instruction_encoder: InstructionEncoder | None = None,
        device: str = "cpu",
        traced: bool = True,
    ) -> None:
        self._checkpoint = checkpoint
        self._device = torch.device(device)
        self._model = checkpoint.model.to(self._device).eval().requires_grad_(False)
        self._language = instruction_encoder or shared_instruction_encoder()
        # The pristine trunk weights, so trainers can build fresh LoRA copies however many adapters are in.
        self._base_trunk_state = {k: v.detach().clone() for k, v in self._model.trunk.state_dict().items()}
        self._base_encoder_state = {
            k: v.detach().clone() for k, v in self._model.encoder.state_dict().items()
        }
        self._adapters = AdapterSet(self._model.trunk, checkpoint.checkpoint_id, checkpoint.encoder_id)
        self._adapter_encoders: dict[str, FusedVisionEncoder] = {}  # adapters that adapt the encoder
        # `embed` and `act_from_embedding` run traced graphs (see services/src/expres/services/policy/traced.py).
        self.serving = TracedForward(self._model.encoder, self._model.trunk, enabled=traced)
        self._lock = ReadWriteLock()
        config = checkpoint.config
        self.encoder_id: str = checkpoint.encoder_id
        self.checkpoint_id: str = checkpoint.checkpoint_id
        self.embed_dim: int = config.encoder.embed_dim
        self.chunk_size: int = config.action.chunk_size
        self.action_dim: int = config.action.action_dim
        self.state_dim: int = config.trunk.state_dim
        self.execute_steps: int = checkpoint.execute_steps  # actions to execute per query (receding horizon)

    # --- Policy protocol -------------------------------------------------------------------------------
    def embed(self, images: np.ndarray) -> np.ndarray:
        images = _check_images(images)
        with self._lock.reading():
            return self._embed(images)

    def act_from_embedding(
        self, embeddings: np.ndarray, instructions: Sequence[str], states: np.ndarray | None = None
    ) -> np.ndarray:
        with self._lock.reading():
            self._refuse_own_encoder(self._adapters.active)
            return self._act(embeddings, instructions, states, self._adapters.active)

    def encoder_frames(self, images: np.ndarray) -> np.ndarray:
        """uint8 (B, H, W, 3) -> uint8 (B, S, S, 3), resized as `embed` resizes: `frame_pixels` of these
        is exactly the encoder input `embed` made of the originals."""
        images = _check_images(images)
        size = self._checkpoint.config.encoder.image_size
        resized = resize_images(torch.from_numpy(images).to(self._device), size)  # (B, 3, S, S), as `_pixels`
        return np.ascontiguousarray(resized.permute(0, 2, 3, 1).cpu().numpy())

    def embed_for(self, adapter: str | None, images: np.ndarray) -> np.ndarray:
        """The embeddings `adapter`'s trunk acts on: its own encoder's when it adapts the encoder, else
        `embed`'s (the base encoder's; None: the base)."""
        images = _check_images(images)
        with self._lock.reading():
            return self._embed(images, adapter)

    def adapts_encoder(self, adapter: str) -> bool:
        """Whether the loaded adapter `adapter` brings its own encoder."""
        if adapter not in self._adapters.names:
            raise AdapterError(f"unknown adapter {adapter!r}; loaded adapters: {self._adapters.names}")
        return adapter in self._adapter_encoders

    def act_with_adapter(
        self,
        adapter: str | None,
        embeddings: np.ndarray,
        instructions: Sequence[str],
        states: np.ndarray | None = None,
        priors: Sequence[SteeringPrior | None] | None = None,
    ) -> np.ndarray:
        """`embeddings`: `embed_for(adapter, ...)`'s, which are `embed`'s unless `adapter` adapts the
        encoder."""
        if self.serving.has_trunk(adapter, states is not None):
            with self._lock.reading():  # the trace computes `adapter`, whichever one is active
                return self._act(embeddings, instructions, states, adapter, priors)
        # No trace yet (or eager serving): the module must compute `adapter` while this forward (and
        # the trace it makes) runs, so alone, and the active adapter is put back after.
        with self._lock.writing():
            previous = self._adapters.active
            self._adapters.set(adapter)
            try:
                return self._act(embeddings, instructions, states, adapter, priors)
            finally:
                self._adapters.set(previous)

    def infer(self, observation: Mapping[str, Any]) -> np.ndarray:
        if not isinstance(observation, Mapping):
            raise ValueError(
                f"observation must be a mapping with 'image' and 'instruction', got {type(observation).__name__}"
            )
        for key in ("image", "instruction"):
            if key not in observation:
                raise ValueError(f"observation is missing field {key!r}")
        image = np.asarray(observation["image"])
        if image.ndim != 3:
            raise ValueError(f"observation['image'] must have shape (H, W, 3), got {image.shape}")
        state = observation.get("state")
        states = None if state is None else np.asarray(state, dtype=np.float32)[None]
        images = _check_images(image[None])
        with self._lock.reading():  # both steps on one adapter
            adapter = self._adapters.active
            return self._act(self._embed(images, adapter), [observation["instruction"]], states, adapter)[0]

    def tokenize(self, instruction: str) -> list[int]:
        return self._language.tokenize(instruction)

    def reset(self) -> None:
        """The embedded policy is stateless between queries; nothing to forget."""

    def _embed(self, images: np.ndarray, adapter: str | None = None) -> np.ndarray:
        own = self._adapter_encoders.get(adapter) if adapter is not None else None
        with torch.inference_mode():
            pixels = self._pixels(images)
            encoded = self.serving.encode(pixels) if own is None else own(pixels)
            return encoded.float().cpu().numpy()

    def _pixels(self, images: np.ndarray) -> torch.Tensor:
        size = self._checkpoint.config.encoder.image_size
        return to_unit_float(resize_images(torch.from_numpy(images).to(self._device), size))

    def _refuse_own_encoder(self, adapter: str | None) -> None:
        if adapter is not None and adapter in self._adapter_encoders:
            raise AdapterError(
                f"adapter {adapter!r} adapts the encoder: act on its own embeddings (`embed_for` then "
                "`act_with_adapter`, or `infer`), not on embeddings of the base encoder"
            )

    def _act(
        self,
        embeddings: np.ndarray,
        instructions: Sequence[str],
        states: np.ndarray | None,
        adapter: str | None,
        priors: Sequence[SteeringPrior | None] | None = None,
    ) -> np.ndarray:
        with torch.inference_mode():
            embedding_tensor, instruction_tensor, state_tensor, _ = self._trunk_inputs(
                embeddings, instructions, states, None
            )
            logits, _ = self.serving.trunk(embedding_tensor, instruction_tensor, state_tensor, adapter)
            if priors is not None and any(prior is not None for prior in priors):
                return self._checkpoint.action_space.decode_steered(logits, priors)
            return self._checkpoint.action_space.decode_logits(logits)

    # --- adapters --------------------------------------------------------------------------------------
    @property
    def adapter_names(self) -> list[str]:
        return self._adapters.names

    @property
    def active_adapter(self) -> str | None:
        return self._adapters.active

    def load_adapter(self, name: str, directory: Path) -> None:
        with self._lock.writing():
            self.serving.forget_trunk()  # PEFT rebuilds the trunk's layers on the first load
            self._adapters.load(name, directory)
            if (Path(directory) / ADAPTER_ENCODER_FILE).is_file():
                try:
                    self._adapter_encoders[name] = self._load_encoder(Path(directory) / ADAPTER_ENCODER_FILE)
                except AdapterError:
                    self._adapters.delete(name)  # all of the adapter or none of it
                    raise

    def _load_encoder(self, path: Path) -> FusedVisionEncoder:
        encoder = FusedVisionEncoder(self._checkpoint.config.encoder)
        try:
            tensors = load_file(str(path))
            encoder.load_state_dict({k: v.float() for k, v in tensors.items()})
        except (SafetensorError, RuntimeError, OSError) as exc:
            raise AdapterError(f"{path} is not an encoder of this policy: {exc}") from exc
        return encoder.to(self._device).eval().requires_grad_(False)

    def set_adapter(self, name: str | None) -> None:
        with self._lock.writing():  # traces are per adapter: switching keeps them
            self._adapters.set(name)

    def delete_adapter(self, name: str) -> None:
        with self._lock.writing():
            self.serving.forget_trunk()
            self._adapters.delete(name)
            self._adapter_encoders.pop(name, None)

    # --- what the trainer builds on --------------------------------------------------------------------
    @property
    def checkpoint(self) -> Checkpoint:
        return self._checkpoint

    @property
    def device(self) -> torch.device:
        return self._device

    @property
    def adaptation_defaults(self) -> dict[str, Any]:
        """The adaptation hyper-parameters tuned for this checkpoint (the trainer's `default` preset)."""
        return dict(self._checkpoint.adaptation_defaults)

    def target_bins(self, chunks: np.ndarray) -> np.ndarray:
        return self._checkpoint.action_space.target_bins(chunks)

    def fresh_base_trunk(self) -> ActionTrunk:
        """A private copy of the base trunk (no adapters) for training; the serving trunk is untouched."""
        config = self._checkpoint.config
        trunk = ActionTrunk(config.trunk, config.action, config.encoder.embed_dim)
        trunk.load_state_dict(copy.deepcopy(self._base_trunk_state))
        return trunk.to(self._device)

    def fresh_base_encoder(self) -> FusedVisionEncoder:
        """A private copy of the base encoder for training; the serving one is untouched."""
        encoder = FusedVisionEncoder(self._checkpoint.config.encoder)
        encoder.load_state_dict(copy.deepcopy(self._base_encoder_state))
        return encoder.to(self._device)

    def frame_pixels(self, frames: np.ndarray) -> torch.Tensor:
        """uint8 (B, H, W, 3) -> the encoder's float input (B, 3, S, S), resized as `embed` resizes."""
        return self._pixels(_check_images(frames))

    def trunk_forward(
        self,
        trunk: torch.nn.Module,
        embeddings: np.ndarray | torch.Tensor,
        instructions: Sequence[str],
        states: np.ndarray | None,
        state_present: np.ndarray | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Validate inputs and run `trunk` (serving or a training copy) eagerly -> (logits, h); a tensor
        of embeddings is used as it is, its graph kept (an encoder that learns)."""
        return trunk(*self._trunk_inputs(embeddings, instructions, states, state_present))

    def _trunk_inputs(
        self,
        embeddings: np.ndarray | torch.Tensor,
        instructions: Sequence[str],
        states: np.ndarray | None,
        state_present: np.ndarray | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        if isinstance(embeddings, torch.Tensor):
            if embeddings.dim() != 2 or embeddings.shape[1] != self.embed_dim:
                raise ValueError(
                    f"embeddings must have shape (B, {self.embed_dim}), got {tuple(embeddings.shape)}"
                )
            embedding_tensor = embeddings.to(self._device)
        else:
            embedding_tensor = torch.from_numpy(_check_embeddings(embeddings, self.embed_dim)).to(
                self._device
            )
        batch = embedding_tensor.shape[0]
        if isinstance(instructions, str) or len(instructions) != batch:
            raise ValueError(f"instructions must be a list of {batch} strings (one per embedding)")
        instruction_vectors = self._language.encode(list(instructions))
        normalized = self._checkpoint.action_space.normalized_states(states, batch)
        device = self._device
        state_tensor = None if normalized is None else torch.from_numpy(normalized).to(device)
        present = (
            None if state_present is None else torch.from_numpy(np.asarray(state_present, bool)).to(device)
        )
        return (
            embedding_tensor,
            torch.from_numpy(instruction_vectors).to(device),
            state_tensor,
            present,
        )


def load_policy(
    checkpoint_dir: Path | str | None = None, device: str = "cpu", traced: bool = True
) -> EmbeddedPolicy:
    """Load a checkpoint directory (None: the one shipped in the repository) as a ready policy;
    `traced=False` serves from the eager modules (same outputs, slower under a busy event loop)."""
    checkpoint = load_checkpoint(Path(checkpoint_dir) if checkpoint_dir is not None else None, device=device)
    return EmbeddedPolicy(checkpoint, device=device, traced=traced)


def _check_images(images: Any) -> np.ndarray:
    images = np.asarray(images)
    if images.dtype != np.uint8:
        raise ValueError(f"images must be uint8, got {images.dtype}")
    if images.ndim != 4 or images.shape[-1] != 3 or images.shape[1] < 8 or images.shape[2] < 8:
        raise ValueError(f"images must have shape (B, H >= 8, W >= 8, 3), got {images.shape}")
    if not 1 <= images.shape[0] <= MAX_BATCH:
        raise ValueError(f"image batch size must be in [1, {MAX_BATCH}], got {images.shape[0]}")
    images = np.ascontiguousarray(images)
    # torch.from_numpy needs a writable buffer (decoded frames are often read-only views).
    return images if images.flags.writeable else images.copy()


def _check_embeddings(embeddings: Any, dim: int) -> np.ndarray:
    embeddings = np.asarray(embeddings, dtype=np.float32)
    if embeddings.ndim != 2 or embeddings.shape[1] != dim:
        raise ValueError(f"embeddings must have shape (B, {dim}), got {embeddings.shape}")
    if not 1 <= embeddings.shape[0] <= MAX_BATCH:
        raise ValueError(f"embedding batch size must be in [1, {MAX_BATCH}], got {embeddings.shape[0]}")
    if not np.all(np.isfinite(embeddings)):
        raise ValueError("embeddings contain NaN or infinite values")
    return np.ascontiguousarray(embeddings)
