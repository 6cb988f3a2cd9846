"""A second policy backend, as small as one can be: proof that the services and the trainer run on the
`Policy` / `AdaptablePolicy` seams (services/src/expres/services/policy/protocol.py), not on the embedded VLA.

Embedding: the frame average-pooled to a 4x4 grid, projected by a fixed random matrix, unit length.
Trunk: two linear layers (`fc_in`, `fc_hidden`: what LoRA targets) and a head of binned actions; h is
the hidden layer. Instructions enter as a hashed bag of words. Nothing here is imported by the code.
"""

from __future__ import annotations

import copy
import hashlib
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from expres.services.policy.lora import AdapterSet
from expres.services.policy.steering import SteeringPrior, fit_horizon, log_prior, steer_logits

GRID = 4
INSTRUCTION_DIM = 16
N_BINS = 32


class PooledTrunk(nn.Module):
    def __init__(self, embed_dim: int, state_dim: int, hidden: int, chunk: int, action_dim: int) -> None:
        super().__init__()
        self.chunk, self.action_dim = chunk, action_dim
        self.fc_in = nn.Linear(embed_dim + INSTRUCTION_DIM + state_dim, hidden)
        self.fc_hidden = nn.Linear(hidden, hidden)
        self.head = nn.Linear(hidden, chunk * action_dim * N_BINS)

    def forward(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = torch.tanh(self.fc_hidden(torch.relu(self.fc_in(inputs))))  # (B, hidden)
        logits = self.head(h).view(-1, self.chunk, self.action_dim, N_BINS)  # (B, H, A, bins)
        return logits, h


class PooledPolicy:
    encoder_id = "pooled-grid4-v1"
    execute_steps = 2

    def __init__(self, embed_dim: int, chunk_size: int, state_dim: int, seed: int = 0) -> None:
        self.embed_dim, self.chunk_size, self.action_dim, self.state_dim = embed_dim, chunk_size, 7, state_dim
        self.checkpoint_id = f"pooled-{embed_dim}-{chunk_size}-{state_dim}-{seed}"
        generator = torch.Generator().manual_seed(seed)
        self._projection = torch.randn(GRID * GRID * 3, embed_dim, generator=generator)
        torch.manual_seed(seed)
        self._trunk = PooledTrunk(embed_dim, state_dim, 32, chunk_size, 7).eval()
        self._base_state = copy.deepcopy(self._trunk.state_dict())
        self._adapters = AdapterSet(self._trunk, self.checkpoint_id, self.encoder_id)
        self._switching = threading.RLock()

    # --- Policy ------------------------------------------------------------------------------------------
    def embed(self, images: np.ndarray) -> np.ndarray:
        pixels = torch.from_numpy(np.asarray(images, np.float32) / 255.0).permute(0, 3, 1, 2)
        pooled = nn.functional.adaptive_avg_pool2d(pixels, GRID).flatten(1) - 0.5  # (B, 48)
        embeddings = pooled @ self._projection + 1e-6
        return (embeddings / embeddings.norm(dim=1, keepdim=True)).numpy().astype(np.float32)

    def encoder_frames(self, images: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(images, dtype=np.uint8)  # it pools frames of any size

    def embed_for(self, adapter: str | None, images: np.ndarray) -> np.ndarray:
        return self.embed(images)  # its adapters are the trunk's only

    def adapts_encoder(self, adapter: str) -> bool:
        if adapter not in self._adapters.names:
            raise KeyError(f"unknown adapter {adapter!r}")
        return False

    def act_from_embedding(
        self,
        embeddings: np.ndarray,
        instructions: list[str],
        states: np.ndarray | None,
        priors: Sequence[SteeringPrior | None] | None = None,
    ) -> np.ndarray:
        with torch.inference_mode():
            logits, _ = self.trunk_forward(self._trunk, embeddings, instructions, states)
        scores = torch.log_softmax(logits, dim=-1).numpy()
        if priors is not None:  # actions are already in [-1, 1]: bins are the values' own
            tilt = np.zeros_like(scores)
            weights = np.zeros(len(priors), np.float32)
            for row, prior in enumerate(priors):
                if prior is not None:
                    chunks = fit_horizon(prior.chunks, scores.shape[1])
                    bins = np.clip(((chunks + 1) / 2 * N_BINS).astype(np.int64), 0, N_BINS - 1)
                    tilt[row] = log_prior(bins, N_BINS, prior.sigma_bins)
                    weights[row] = prior.weight
            scores = steer_logits(scores, tilt, weights)
        return (scores.argmax(-1).astype(np.float32) + 0.5) / N_BINS * 2 - 1  # bin centres

    def act_with_adapter(
        self,
        adapter: str | None,
        embeddings: np.ndarray,
        instructions: list[str],
        states: np.ndarray | None,
        priors: Sequence[SteeringPrior | None] | None = None,
    ) -> np.ndarray:
        # Eager PEFT computes the active adapter: switch, act, switch back, all under one lock.
        with self._switching:
            previous = self._adapters.active
            self._adapters.set(adapter)
            try:
                return self.act_from_embedding(embeddings, instructions, states, priors)
            finally:
                self._adapters.set(previous)

    def infer(self, observation: Mapping[str, Any]) -> np.ndarray:
        embedding = self.embed(np.asarray(observation["image"])[None])
        state = observation.get("state")
        states = None if state is None else np.asarray(state, np.float32)[None]
        return self.act_from_embedding(embedding, [str(observation["instruction"])], states)[0]

    def tokenize(self, instruction: str) -> list[int]:
        return [_word_slot(word) for word in instruction.lower().split()]

    @property
    def adaptation_defaults(self) -> dict[str, Any]:
        return {"target_modules": ["fc_in", "fc_hidden"], "steps": 30, "learning_rate": 1e-2}

    def reset(self) -> None:
        pass

    @property
    def adapter_names(self) -> list[str]:
        return self._adapters.names

    @property
    def active_adapter(self) -> str | None:
        return self._adapters.active

    def load_adapter(self, name: str, directory: Path) -> None:
        self._adapters.load(name, directory)

    def set_adapter(self, name: str | None) -> None:
        self._adapters.set(name)

    def delete_adapter(self, name: str) -> None:
        self._adapters.delete(name)

    # --- AdaptablePolicy ---------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return torch.device("cpu")

    def fresh_base_trunk(self) -> torch.nn.Module:
        trunk = PooledTrunk(self.embed_dim, self.state_dim, 32, self.chunk_size, 7)
        trunk.load_state_dict(copy.deepcopy(self._base_state))
        return trunk

    def trunk_forward(
        self,
        trunk: torch.nn.Module,
        embeddings: np.ndarray,
        instructions: Sequence[str],
        states: np.ndarray | None,
        state_present: np.ndarray | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        batch = len(embeddings)
        words = np.zeros((batch, INSTRUCTION_DIM), np.float32)
        for row, instruction in enumerate(instructions):
            for slot in self.tokenize(instruction):
                words[row, slot] += 1.0
        state = np.zeros((batch, self.state_dim), np.float32) if states is None else np.asarray(states)
        if state_present is not None:
            state = state * np.asarray(state_present, np.float32)[:, None]
        inputs = np.concatenate([np.asarray(embeddings, np.float32), words, state.astype(np.float32)], 1)
        return trunk(torch.from_numpy(inputs))

    def target_bins(self, chunks: np.ndarray) -> np.ndarray:
        scaled = (np.clip(np.asarray(chunks, np.float32), -1, 1) + 1) / 2 * N_BINS
        return np.minimum(scaled.astype(np.int64), N_BINS - 1)


def _word_slot(word: str) -> int:
    return int(hashlib.sha256(word.encode()).hexdigest(), 16) % INSTRUCTION_DIM
